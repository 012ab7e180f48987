//! Progress reporting and cancellation for long computations, and the progress types every
//! front end uses: the CLI, the client and the demo show a [`BarProgress`], the service's
//! workers keep a job's [`LatestProgress`] for its row and stop a job whose [`CancelFlag`] is
//! set; solvers check the flag at least once per iteration.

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

/// A progress bar on stderr when it is a terminal, nothing otherwise (the CLI, the client, the
/// demo).
pub struct BarProgress(indicatif::ProgressBar);

impl BarProgress {
    pub fn new() -> Self {
        let bar = indicatif::ProgressBar::with_draw_target(
            Some(1000),
            indicatif::ProgressDrawTarget::stderr(),
        );
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} {msg:12} [{bar:40}] {percent:>3}% {elapsed}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        BarProgress(bar)
    }

    pub fn finish(&self) {
        self.0.finish_and_clear();
    }
}

impl Default for BarProgress {
    fn default() -> Self {
        Self::new()
    }
}

impl Progress for BarProgress {
    fn update(&self, fraction: f64, stage: &str) {
        self.0
            .set_position((fraction.clamp(0.0, 1.0) * 1000.0) as u64);
        self.0.set_message(stage.to_string());
    }
}

/// Keeps the latest update, for another thread to read (a service worker's heartbeat copies a
/// running job's progress into its row).
#[derive(Debug, Default)]
pub struct LatestProgress(std::sync::Mutex<(f64, String)>);

impl LatestProgress {
    /// The latest `(fraction, stage)`; the stage is empty before the first update.
    pub fn get(&self) -> (f64, String) {
        self.0.lock().expect("progress").clone()
    }
}

impl Progress for LatestProgress {
    fn update(&self, fraction: f64, stage: &str) {
        let mut p = self.0.lock().expect("progress");
        p.0 = fraction.clamp(0.0, 1.0);
        p.1.clear();
        p.1.push_str(stage);
    }
}
