//! One job's computation, from its row to its outputs: [`load`] fetches what the job reads
//! (its capture and calibration rows), [`execute`] reads the blobs with the shared readers,
//! runs the process through [`dispatch`] — the one place a process id becomes pipeline calls,
//! the same `compute_psf`, `restore` and outputs step the CLI calls — and stages the output
//! files, hashed but not yet in the blob store, with the job's provenance. It knows nothing of
//! workers, leases or HTTP: the worker runs it on the compute pool and commits what it returns.

use std::path::Path;
use std::time::Instant;

use super::blobs::{BlobFiles, PendingBlob};
use super::processes::ProcessId;
use super::provenance::{Extra, InputRecord, JobProvenance};
use super::store::{CalibrationRow, CaptureRow, JobRow, ResultRow, Store, StoreError};
use crate::io::formats;
use crate::io::image::{self, Image, ImageLimits};
use crate::pipeline::outputs::{self, Destination, Written};
use crate::pipeline::{self, Measurements};
use crate::progress::{CancelFlag, Progress, SubProgress};
use crate::{Error, Result};

/// The rows a job reads.
#[derive(Debug, Clone)]
pub struct JobData {
    pub capture: CaptureRow,
    pub calibration: CalibrationRow,
}

/// What [`load`] found.
#[derive(Debug)]
pub enum Loaded {
    Ready(Box<JobData>),
    /// The capture or its calibration is gone: the job cannot run (the message says which).
    Gone(String),
    /// The database failed: the job should wait in the queue.
    Unavailable(StoreError),
}

/// Fetches the capture and calibration rows `job` reads.
pub async fn load(store: &dyn Store, job: &JobRow) -> Loaded {
    let capture_id = job.capture_id.as_deref().unwrap_or_default();
    let loaded = async {
        let Some(capture) = store.capture(&job.station, capture_id).await? else {
            return Ok(None);
        };
        let calibration = store
            .calibration(&job.station, &capture.calibration_id)
            .await?;
        Ok::<_, StoreError>(calibration.map(|calibration| JobData {
            capture,
            calibration,
        }))
    }
    .await;
    match loaded {
        Ok(Some(data)) => Loaded::Ready(Box::new(data)),
        Ok(None) => Loaded::Gone(format!(
            "capture '{capture_id}' or its calibration no longer exists"
        )),
        Err(e) => Loaded::Unavailable(e),
    }
}

/// What one job's computation produced: its output files are hashed but not yet in the store.
pub struct JobOutput {
    pub results: Vec<ResultRow>,
    /// The provenance document ([`JobProvenance`]).
    pub provenance: serde_json::Value,
    pub pending: Vec<PendingBlob>,
}

/// Reads `job`'s inputs from the blob files, runs it and stages its outputs (on the compute
/// pool: it blocks).
pub fn execute(
    files: &BlobFiles,
    limits: &ImageLimits,
    job: &JobRow,
    data: &JobData,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<JobOutput> {
    let t_load = Instant::now();
    progress.update(0.0, "loading");
    let capture = &data.capture;
    let calibration = formats::parse_calibration(&data.calibration.document, "calibration")?;
    let psd_path = files.path(&capture.psd_sha256);
    let psd_file = std::fs::File::open(&psd_path).map_err(|e| {
        Error::io(
            format!(
                "opening the capture's PSD stream ({})",
                blob_name(&capture.psd_sha256)
            ),
            e,
        )
    })?;
    let stream = formats::read_psd_csv(std::io::BufReader::new(psd_file), "psd", &calibration)?;
    let image_path = files.path(&capture.image_sha256);
    let bytes = std::fs::read(&image_path).map_err(|e| {
        Error::io(
            format!(
                "reading the capture's image ({})",
                blob_name(&capture.image_sha256)
            ),
            e,
        )
    })?;
    let image = image::decode_image(&bytes, &capture.image_name, limits)?;
    drop(bytes);
    let measurements = Measurements {
        stream,
        calibration,
        capture: capture.meta.capture.clone(),
        window_tolerance_s: capture.meta.window_tolerance_s,
    };
    let load_s = t_load.elapsed().as_secs_f64();
    cancel.check()?;

    let scratch = files
        .scratch_dir()
        .map_err(|e| Error::io("creating a job directory", e))?;
    let written = dispatch(job, &measurements, &image, scratch.path(), progress, cancel)
        .map_err(|e| without_folder(e, scratch.path()))?;
    cancel.check()?;

    let t_store = Instant::now();
    progress.update(1.0, "storing results");
    let mut results = Vec::new();
    let mut pending = Vec::new();
    for file in job.process.outputs() {
        let path = written.path(*file).ok_or_else(|| {
            Error::service(
                "storing the results",
                format!("the run wrote no {}", file.name),
            )
        })?;
        let blob = files
            .stage_file(path)
            .map_err(|e| Error::io(format!("storing output {}", file.name), e))?;
        results.push(ResultRow {
            name: file.name.to_string(),
            sha256: blob.sha256.clone(),
            media_type: file.media_type.to_string(),
            size: blob.size as i64,
        });
        pending.push(blob);
    }
    let mut run = written.provenance;
    run.timings_s.insert("load_s".into(), load_s);
    run.timings_s
        .insert("store_s".into(), t_store.elapsed().as_secs_f64());
    let inputs = InputRecord::new(capture, &data.calibration);
    let extra = Extra::new(&measurements);
    let provenance = JobProvenance::new(job, inputs, extra, run, &results).to_document();
    Ok(JobOutput {
        results,
        provenance,
        pending,
    })
}

/// How a job's message names a blob: by its hash, not by where the server keeps it.
fn blob_name(sha256: &str) -> String {
    format!("blob sha256:{}", &sha256[..sha256.len().min(12)])
}

/// A job's message names its output files, not the server's folders: the job's scratch
/// folder goes from the text of an I/O or service error (`writing /data/tmp/.../x.png` is
/// `writing x.png`).
fn without_folder(e: Error, dir: &Path) -> Error {
    let strip = |text: String| {
        let prefix = format!("{}/", dir.display());
        text.replace(&prefix, "")
            .replace(&dir.display().to_string(), "the job's folder")
    };
    match e {
        Error::Io { context, source } => Error::Io {
            context: strip(context),
            source,
        },
        Error::Service { context, message } => Error::Service {
            context: strip(context),
            message: strip(message),
        },
        other => other,
    }
}

/// THE DISPATCH: runs `job`'s process on loaded inputs and writes its outputs into `dir`:
/// the PSF stage for every process, then, for the restorations, `pipeline::restore` (the same
/// calls the CLI makes), then the outputs step ([`outputs::write`]).
pub fn dispatch(
    job: &JobRow,
    measurements: &Measurements,
    image: &Image,
    dir: &Path,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<Written> {
    let inputs = &job.inputs;
    let psf_share = if job.process.is_restoration() {
        0.2
    } else {
        0.9
    };
    let stage = pipeline::compute_psf_with_image(
        measurements,
        image,
        &inputs.psf,
        &SubProgress {
            parent: progress,
            start: 0.0,
            span: psf_share,
        },
        cancel,
    )?;
    cancel.check()?;
    let (restoration, destination) = match (job.process, &inputs.restore) {
        (ProcessId::Psf, _) | (_, None) => (
            None,
            Destination {
                psf_dir: Some(dir.to_path_buf()),
                ..Default::default()
            },
        ),
        (_, Some(options)) => {
            let restored = pipeline::restore(
                image,
                &stage,
                options,
                &SubProgress {
                    parent: progress,
                    start: psf_share,
                    span: 1.0 - psf_share,
                },
                cancel,
            )?;
            (Some(restored), Destination::in_dir(dir))
        }
    };
    let run = outputs::Run {
        measurements,
        image: Some(image),
        stage: &stage,
        restoration,
        depth: inputs.depth,
    };
    outputs::write(
        run,
        &destination,
        &SubProgress {
            parent: progress,
            start: 1.0,
            span: 0.0,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_jobs_message_names_files_not_the_servers_folders() {
        let dir = Path::new("/srv/data/tmp/job-1234");
        let full = std::io::Error::from_raw_os_error(libc::ENOSPC);
        let e = without_folder(
            Error::io("writing /srv/data/tmp/job-1234/restored.png", full),
            dir,
        );
        assert!(e.is_storage_full());
        let text = e.to_string();
        assert!(text.starts_with("writing restored.png: "), "{text}");
        assert!(!text.contains("/srv"), "{text}");
        let e = without_folder(
            Error::service("creating /srv/data/tmp/job-1234", "exists"),
            dir,
        );
        assert_eq!(e.to_string(), "creating the job's folder: exists");
        assert_eq!(
            blob_name("0123456789abcdef0123"),
            "blob sha256:0123456789ab"
        );
    }
}
