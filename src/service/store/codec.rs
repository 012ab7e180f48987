//! The stored text of the typed row fields, both ways, for every backend: a backend reads its
//! columns into a [`RawJob`] (plain strings and numbers) and calls [`decode_job`], and writes
//! what the `encode_*` functions give. No other file of the service turns a row field into
//! JSON or back, so the stored forms are defined here once.
//!
//! Decoding accepts every form an earlier version wrote: job inputs whose restoration options
//! were a partial map (`{"iterations": 30}`), or no fields at all, read with the defaults and
//! the process's method. A subscriber that cannot be read is logged and dropped (a bad row must
//! not fail its job); any other unreadable field is a [`StoreError::Other`] naming the job.

use serde::Deserialize;

use super::{CaptureMeta, JobRow, JobStatus, StoreError};
use crate::io::image::SampleDepth;
use crate::operator::Boundary;
use crate::pipeline::{Prior, PsfOptions, RestoreOptions};
use crate::presets::Quality;
use crate::service::callbacks::Subscriber;
use crate::service::processes::{JobInputs, ProcessId};

/// A job row as a backend reads it, before its fields are decoded.
#[derive(Debug, Clone)]
pub struct RawJob {
    pub id: String,
    pub station: String,
    pub process: String,
    pub inputs: String,
    pub capture_id: Option<String>,
    pub priority: i64,
    pub status: String,
    pub progress: f64,
    pub stage: Option<String>,
    pub message: Option<String>,
    pub attempts: i64,
    pub provenance: Option<String>,
    pub subscriber: Option<String>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    pub updated_at: String,
}

fn unreadable(job: &str, field: &str, e: impl std::fmt::Display) -> StoreError {
    StoreError::Other(format!("job '{job}': stored {field} unreadable: {e}"))
}

/// The typed row of `raw`.
pub fn decode_job(raw: RawJob) -> Result<JobRow, StoreError> {
    let id = raw.id;
    let process = ProcessId::parse(&raw.process)
        .ok_or_else(|| unreadable(&id, "process", format!("unknown process '{}'", raw.process)))?;
    let status = raw
        .status
        .parse::<JobStatus>()
        .map_err(|e| unreadable(&id, "status", e))?;
    let inputs = decode_inputs(process, &raw.inputs).map_err(|e| unreadable(&id, "inputs", e))?;
    let provenance = raw
        .provenance
        .as_deref()
        .map(serde_json::from_str)
        .transpose()
        .map_err(|e| unreadable(&id, "provenance", e))?;
    let subscriber = raw.subscriber.as_deref().and_then(|text| {
        serde_json::from_str::<Subscriber>(text)
            .inspect_err(|e| tracing::error!(job = %id, "stored subscriber unreadable: {e}"))
            .ok()
    });
    Ok(JobRow {
        id,
        station: raw.station,
        process,
        inputs,
        capture_id: raw.capture_id,
        priority: raw.priority,
        status,
        progress: raw.progress,
        stage: raw.stage,
        message: raw.message,
        attempts: raw.attempts,
        provenance,
        subscriber,
        created_at: raw.created_at,
        started_at: raw.started_at,
        finished_at: raw.finished_at,
        updated_at: raw.updated_at,
    })
}

/// The stored form of a process id.
pub fn encode_process(process: ProcessId) -> &'static str {
    process.id()
}

/// The stored form of a job's inputs.
pub fn encode_inputs(inputs: &JobInputs) -> String {
    serde_json::to_string(inputs).expect("job inputs serialise")
}

/// The stored form of a subscriber.
pub fn encode_subscriber(subscriber: &Subscriber) -> String {
    serde_json::to_string(subscriber).expect("a subscriber serialises")
}

/// The stored form of a provenance document.
pub fn encode_provenance(provenance: &serde_json::Value) -> String {
    provenance.to_string()
}

/// The stored form of a capture's metadata.
pub fn encode_meta(meta: &CaptureMeta) -> String {
    serde_json::to_string(meta).expect("capture metadata serialises")
}

/// A capture's metadata from its stored form.
pub fn decode_meta(capture: &str, text: &str) -> Result<CaptureMeta, StoreError> {
    serde_json::from_str(text).map_err(|e| {
        StoreError::Other(format!(
            "capture '{capture}': stored metadata unreadable: {e}"
        ))
    })
}

/// Job inputs in any stored form (see the module documentation).
#[derive(Deserialize)]
struct StoredInputs {
    #[serde(default)]
    capture: String,
    #[serde(default)]
    psf: PsfOptions,
    #[serde(default)]
    restore: Option<StoredRestore>,
    #[serde(default)]
    depth: Option<SampleDepth>,
    #[serde(default)]
    quality: Option<Quality>,
    #[serde(default)]
    expected_seconds: Option<f64>,
}

/// Restoration options in any stored form; the method is the process's.
#[derive(Deserialize)]
struct StoredRestore {
    #[serde(default)]
    iterations: Option<usize>,
    #[serde(default)]
    lambda: Option<f64>,
    #[serde(default)]
    boundary: Option<Boundary>,
    #[serde(default)]
    tile: Option<usize>,
    #[serde(default)]
    precondition: bool,
    #[serde(default)]
    prior: Option<Prior>,
    #[serde(default)]
    alpha: Option<f64>,
}

fn decode_inputs(process: ProcessId, text: &str) -> Result<JobInputs, serde_json::Error> {
    let stored: StoredInputs = serde_json::from_str(text)?;
    let restore = process.method().map(|method| {
        let defaults = RestoreOptions::default();
        let given = stored.restore.unwrap_or(StoredRestore {
            iterations: None,
            lambda: None,
            boundary: None,
            tile: None,
            precondition: false,
            prior: None,
            alpha: None,
        });
        RestoreOptions {
            method,
            iterations: given.iterations,
            lambda: given.lambda,
            boundary: given.boundary.unwrap_or(defaults.boundary),
            tile: given.tile.unwrap_or(defaults.tile),
            precondition: given.precondition,
            prior: given.prior.unwrap_or(defaults.prior),
            alpha: given.alpha.unwrap_or(defaults.alpha),
        }
    });
    Ok(JobInputs {
        capture: stored.capture,
        psf: stored.psf,
        restore,
        depth: stored.depth,
        quality: stored.quality,
        expected_seconds: stored.expected_seconds,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::Method;

    /// What this version writes reads back as it was.
    #[test]
    fn inputs_round_trip() {
        let inputs = JobInputs {
            capture: "c".into(),
            psf: PsfOptions {
                grid: 7,
                ..Default::default()
            },
            restore: Some(RestoreOptions {
                method: Method::LrPixel,
                iterations: Some(4),
                tile: 8,
                ..Default::default()
            }),
            depth: Some(SampleDepth::F32),
            quality: None,
            expected_seconds: None,
        };
        let back = decode_inputs(ProcessId::RestoreLrPixel, &encode_inputs(&inputs)).unwrap();
        assert_eq!(back, inputs);
    }

    /// Rows an earlier version wrote: restoration options as a partial map, or nothing.
    #[test]
    fn earlier_forms_read_with_the_defaults_and_the_process_method() {
        let old = r#"{"capture":"c","psf":{"grid":64,"model":"affine","composition":"direct"},"restore":{"iterations":30}}"#;
        let inputs = decode_inputs(ProcessId::RestoreLr, old).unwrap();
        let restore = inputs.restore.unwrap();
        assert_eq!(
            (restore.method, restore.iterations, restore.tile),
            (Method::Lr, Some(30), RestoreOptions::default().tile)
        );
        assert_eq!(inputs.psf.grid, 64);
        let bare = decode_inputs(ProcessId::Psf, "{}").unwrap();
        assert_eq!((bare.psf, bare.restore), (PsfOptions::default(), None));
    }

    #[test]
    fn capture_metadata_round_trips_and_reads_an_empty_record() {
        let meta = CaptureMeta {
            capture: serde_json::from_str(
                r#"{"exposure_start_s": 0.1, "camera_serial": "A-17", "gps": {"lat": 47.1}}"#,
            )
            .unwrap(),
            tags: serde_json::json!({"station": "a"})
                .as_object()
                .unwrap()
                .clone(),
            window_tolerance_s: Some(0.002),
            origins: [("image".to_string(), "https://example.org/f.tif".to_string())].into(),
        };
        let back = decode_meta("c", &encode_meta(&meta)).unwrap();
        assert_eq!(back, meta);
        assert_eq!(back.capture.extra["camera_serial"], "A-17");
        // Rows stored before the setting existed, and the form of the rows written then.
        let old = r#"{"capture": {}, "tags": {}, "window_tolerance_s": null}"#;
        assert_eq!(decode_meta("c", old).unwrap().window_tolerance_s, None);
        assert_eq!(decode_meta("c", "{}").unwrap(), CaptureMeta::default());
    }

    #[test]
    fn an_unreadable_row_names_the_job_and_the_field() {
        let raw = RawJob {
            id: "j".into(),
            station: "s".into(),
            process: "sharpen".into(),
            inputs: "{}".into(),
            capture_id: None,
            priority: 0,
            status: "accepted".into(),
            progress: 0.0,
            stage: None,
            message: None,
            attempts: 0,
            provenance: None,
            subscriber: Some("not json".into()),
            created_at: "t".into(),
            started_at: None,
            finished_at: None,
            updated_at: "t".into(),
        };
        let e = decode_job(raw.clone()).unwrap_err().to_string();
        assert!(e.contains("'j'") && e.contains("process"), "{e}");
        // A subscriber that cannot be read is dropped, not an error.
        let row = decode_job(RawJob {
            process: "psf".into(),
            ..raw
        })
        .unwrap();
        assert_eq!(row.subscriber, None);
    }
}
