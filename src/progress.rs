//! Progress reporting and cancellation for long computations. The CLI shows a progress bar, the
//! service stores progress in the job row and stops a job whose flag is set; solvers check the
//! flag at least once per iteration.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Receives `(fraction done in [0, 1], stage name)` updates.
pub trait Progress: Send + Sync {
    fn update(&self, fraction: f64, stage: &str);
}

/// Ignores every update.
pub struct NoProgress;

impl Progress for NoProgress {
    fn update(&self, _fraction: f64, _stage: &str) {}
}

/// A shared cancellation flag.
#[derive(Debug, Clone, Default)]
pub struct CancelFlag(Arc<AtomicBool>);

impl CancelFlag {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// `Err(Error::Cancelled)` once cancelled, for `?` in solver loops.
    pub fn check(&self) -> crate::Result<()> {
        if self.is_cancelled() {
            Err(crate::Error::Cancelled)
        } else {
            Ok(())
        }
    }
}

/// Maps a sub-task's `[0, 1]` progress onto `[start, start + span]` of the parent's.
pub struct SubProgress<'a> {
    pub parent: &'a dyn Progress,
    pub start: f64,
    pub span: f64,
}

impl Progress for SubProgress<'_> {
    fn update(&self, fraction: f64, stage: &str) {
        self.parent
            .update(self.start + self.span * fraction.clamp(0.0, 1.0), stage);
    }
}
