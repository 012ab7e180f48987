//! The provenance document of a job (`GET /jobs/{id}/provenance`, and inline in its results):
//! the run's own provenance from the outputs step ([`outputs::Provenance`]: software, timings,
//! PSF grid, motion, fallbacks, solver, warnings) with what only the service knows: the job,
//! its attempt, its validated parameters, the stored inputs it read (capture, blob hashes,
//! calibration), the fields of those inputs this program does not use, and the hashes of the
//! outputs it stored. Typed here, so every field is written
//! from one definition; the store keeps the document as written.

use std::collections::BTreeMap;

use serde::Serialize;

use super::processes::{JobInputs, ProcessId};
use super::store::{CalibrationRow, CaptureRow, JobRow, ResultRow};
use serde_json::{Map, Value};

use crate::io::formats::Capture;
use crate::pipeline::{outputs, Measurements};

/// The provenance of one successful job.
#[derive(Debug, Clone, Serialize)]
pub struct JobProvenance {
    pub job: String,
    #[serde(serialize_with = "process_id")]
    pub process: ProcessId,
    /// The validated inputs the job ran with (the preset applied).
    pub parameters: JobInputs,
    pub attempt: i64,
    pub inputs: InputRecord,
    /// Fields of the capture metadata and the calibration this program does not use.
    pub extra: Extra,
    #[serde(flatten)]
    pub run: outputs::Provenance,
    /// Output name -> hash and size of the stored file.
    pub outputs: BTreeMap<String, OutputRecord>,
}

fn process_id<S: serde::Serializer>(p: &ProcessId, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(p.id())
}

/// The stored inputs a job read.
#[derive(Debug, Clone, Serialize)]
pub struct InputRecord {
    pub capture: String,
    pub image: ImageRecord,
    pub psd: PsdRecord,
    pub calibration: CalibrationRecord,
    /// The exposure window used.
    pub exposure: Capture,
    /// Where each input came from when the execute request gave the capture (`image`, `psd`,
    /// `calibration`, `meta` -> the href fetched, or `inline`); absent for an uploaded capture.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub origins: BTreeMap<String, String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ImageRecord {
    pub sha256: String,
    pub name: String,
    pub width: i64,
    pub height: i64,
}

#[derive(Debug, Clone, Serialize)]
pub struct PsdRecord {
    pub sha256: String,
    pub samples: i64,
}

#[derive(Debug, Clone, Serialize)]
pub struct CalibrationRecord {
    pub id: String,
    pub sha256: String,
}

/// The fields of a job's inputs this program does not use, as they were given.
#[derive(Debug, Clone, Serialize)]
pub struct Extra {
    pub capture: Map<String, Value>,
    /// The calibration's top level's, and per PSD id (`psds`) those of its entry.
    pub calibration: Map<String, Value>,
}

impl Extra {
    /// The unused fields of `measurements`' capture and calibration.
    pub fn new(measurements: &Measurements) -> Self {
        let calibration = &measurements.calibration;
        let mut out = calibration.extra.clone();
        let psds: Map<String, Value> = calibration
            .psds
            .iter()
            .filter(|p| !p.extra.is_empty())
            .map(|p| (p.id.clone(), Value::Object(p.extra.clone())))
            .collect();
        if !psds.is_empty() {
            out.insert("psds".into(), Value::Object(psds));
        }
        Extra {
            capture: measurements.capture.extra.clone(),
            calibration: out,
        }
    }
}

/// A stored output file.
#[derive(Debug, Clone, Serialize)]
pub struct OutputRecord {
    pub sha256: String,
    pub size: i64,
}

impl InputRecord {
    /// What a job read: its capture, the capture's calibration, the exposure window.
    pub fn new(capture: &CaptureRow, calibration: &CalibrationRow) -> Self {
        InputRecord {
            capture: capture.id.clone(),
            image: ImageRecord {
                sha256: capture.image_sha256.clone(),
                name: capture.image_name.clone(),
                width: capture.width,
                height: capture.height,
            },
            psd: PsdRecord {
                sha256: capture.psd_sha256.clone(),
                samples: capture.samples,
            },
            calibration: CalibrationRecord {
                id: calibration.id.clone(),
                sha256: calibration.sha256.clone(),
            },
            exposure: capture.meta.capture.clone(),
            origins: capture.meta.origins.clone(),
        }
    }
}

impl JobProvenance {
    /// The provenance of `job`'s run, which read `inputs` and stored `results`.
    pub fn new(
        job: &JobRow,
        inputs: InputRecord,
        extra: Extra,
        run: outputs::Provenance,
        results: &[ResultRow],
    ) -> Self {
        JobProvenance {
            job: job.id.clone(),
            process: job.process,
            parameters: job.inputs.clone(),
            attempt: job.attempts,
            inputs,
            extra,
            run,
            outputs: results
                .iter()
                .map(|r| {
                    (
                        r.name.clone(),
                        OutputRecord {
                            sha256: r.sha256.clone(),
                            size: r.size,
                        },
                    )
                })
                .collect(),
        }
    }

    /// The document the store keeps.
    pub fn to_document(&self) -> serde_json::Value {
        serde_json::to_value(self).expect("provenance serialises")
    }
}
