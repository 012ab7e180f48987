//! A PSD sample stream: timestamps and, per PSD, position voltages (and optionally the sum
//! output), with the validity of every sample. Raw electrode currents are converted to module
//! voltages when the stream is read (`io::formats`), so everything downstream sees volts.

use std::collections::BTreeMap;

use serde::Serialize;

use super::calibration::Calibration;
use super::psd::{classify, InvalidReason};

/// One PSD's samples, aligned with [`PsdStream::t`].
#[derive(Debug, Clone, PartialEq)]
pub struct PsdChannel {
    pub id: String,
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

/// Per-sample validity of every channel, and counts of each rejection reason.
#[derive(Debug, Clone)]
pub struct Validity {
    /// `valid[c][j]`: sample `j` of channel `c` is usable.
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

    /// Classifies every sample with its PSD's calibration limits (section 2). Channels whose id is
    /// not in the calibration are rejected by the reader, so every channel has limits here.
    pub fn validity(&self, calibration: &Calibration) -> Validity {
        let mut report = ValidityReport {
            samples: self.len(),
            ..Default::default()
        };
        let valid = self
            .channels
            .iter()
            .map(|ch| {
                let cal = calibration
                    .psd(&ch.id)
                    .expect("stream channels are checked against the calibration when read");
                let counts = report.invalid.entry(ch.id.clone()).or_default();
                (0..self.len())
                    .map(|j| {
                        let sum = ch.sum.as_ref().map(|s| s[j]);
                        match classify(ch.x[j], ch.y[j], sum, cal.range_v, cal.sum_valid_v) {
                            None => true,
                            Some(reason) => {
                                *counts.entry(reason).or_default() += 1;
                                false
                            }
                        }
                    })
                    .collect()
            })
            .collect();
        Validity { valid, report }
    }
}
