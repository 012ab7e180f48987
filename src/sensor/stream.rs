//! A PSD sample stream: timestamps and, per PSD (per tile for a PSD array), position voltages
//! (and optionally the sum output), with the validity of every sample. Raw electrode currents
//! are converted to module voltages when the stream is read (`io::formats`), so everything
//! downstream sees volts; `readings` turns the channels into one track per sensor.

use std::collections::BTreeMap;

use serde::Serialize;

use super::calibration::Calibration;
use super::psd::InvalidReason;
use super::readings::Readings;

/// One PSD's samples (or one tile's, for a PSD array), aligned with [`PsdStream::t`].
#[derive(Debug, Clone, PartialEq)]
pub struct PsdChannel {
    pub id: String,
    /// The tile `[u, v]` (from 1) of array `id`; `None` for a single PSD.
    pub tile: Option<[usize; 2]>,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub sum: Option<Vec<f64>>,
}

/// The stream of one exposure (or more): strictly increasing times in seconds.
#[derive(Debug, Clone, PartialEq)]
pub struct PsdStream {
    pub t: Vec<f64>,
    pub channels: Vec<PsdChannel>,
}

/// Per-sample validity of every sensor (in the order of [`Readings::aggregate`]), and counts of
/// each rejection reason.
#[derive(Debug, Clone)]
pub struct Validity {
    /// `valid[c][j]`: sample `j` of sensor `c` is usable.
    pub valid: Vec<Vec<bool>>,
    pub report: ValidityReport,
}

/// Counts of rejected samples per PSD and reason, for reports and provenance.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ValidityReport {
    pub samples: usize,
    /// PSD id -> reason -> count.
    pub invalid: BTreeMap<String, BTreeMap<InvalidReason, usize>>,
}

impl ValidityReport {
    /// Invalid samples over all PSDs.
    pub fn total_invalid(&self) -> usize {
        self.invalid.values().flat_map(|m| m.values()).sum()
    }
}

impl PsdStream {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.t.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// Classifies every sample with its PSD's calibration limits (section 2; arrays by Eq. 21's
    /// rules, see [`Readings::aggregate`]).
    pub fn validity(&self, calibration: &Calibration) -> Validity {
        let r = Readings::aggregate(self, calibration);
        Validity {
            valid: r.tracks.into_iter().map(|t| t.valid).collect(),
            report: r.validity,
        }
    }
}
