//! The outputs step: what a run leaves behind, written the same way whoever asked for it. The
//! CLI (`psf`, `restore`), the service's jobs and the accuracy benchmark all end here, so the
//! PSF grid files, the overlay, the restored image, `report.json` and the provenance of a run do
//! not depend on the front end: the same capture gives the same bytes (the service's test
//! `tests/api/same_outputs.rs` runs one capture through both).
//!
//! [`write`] writes what a [`Destination`] asks for: `psf_grid.npy` and `psf_grid.json` (the
//! one writer of `io::formats`) and, over the blurred image, `psf_overlay.png`; for a
//! restoration the restored image at the chosen depth, then `report.json` ([`Report`]: the
//! solver's report with the write's timing and clipping, the PSF grid's summary and the motion
//! report). It returns the files it wrote and the run's typed [`Provenance`], to which the
//! service adds the job and its input hashes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use super::{Measurements, PsfStage, Restoration, RestoreReport, StageTiming};
use crate::io::formats;
use crate::io::image::{self, Image, ImageLimits, SampleDepth};
use crate::motion::{FitKind, MotionReport};
use crate::progress::Progress;
use crate::psf::grid::GridSummary;
use crate::{Error, Result};

/// One output file: its name in a job's results, media type and what it holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OutputFile {
    pub name: &'static str,
    pub media_type: &'static str,
    pub title: &'static str,
}

/// The PSF kernels.
pub const PSF_GRID_NPY: OutputFile = OutputFile {
    name: "psf_grid.npy",
    media_type: "application/x-npy",
    title: "PSF kernels, float32 (Gy, Gx, k, k)",
};
/// The grid's geometry, motion report and calibration.
pub const PSF_GRID_JSON: OutputFile = OutputFile {
    name: "psf_grid.json",
    media_type: "application/json",
    title: "grid geometry, motion report and calibration",
};
/// The grid's PSFs drawn over the blurred image.
pub const PSF_OVERLAY: OutputFile = OutputFile {
    name: "psf_overlay.png",
    media_type: "image/png",
    title: "the grid PSFs drawn over the blurred image",
};
/// The restored image (the service's name; the CLI writes where `--out` says).
pub const RESTORED: OutputFile = OutputFile {
    name: "restored.tiff",
    media_type: "image/tiff",
    title: "the restored image",
};
/// The restoration's [`Report`].
pub const REPORT: OutputFile = OutputFile {
    name: "report.json",
    media_type: "application/json",
    title: "solver report: iterations, residuals, timings",
};

/// Where a run's files go; `None` leaves a file out.
#[derive(Debug, Clone, Default)]
pub struct Destination {
    /// Directory of `psf_grid.npy`, `psf_grid.json` and, when the blurred image is given,
    /// `psf_overlay.png`.
    pub psf_dir: Option<PathBuf>,
    /// The restored image (PNG or TIFF by its extension).
    pub restored: Option<PathBuf>,
    /// `report.json`.
    pub report: Option<PathBuf>,
}

impl Destination {
    /// Every file in `dir` under its [`OutputFile`] name (the service's layout).
    pub fn in_dir(dir: &Path) -> Self {
        Destination {
            psf_dir: Some(dir.to_path_buf()),
            restored: Some(dir.join(RESTORED.name)),
            report: Some(dir.join(REPORT.name)),
        }
    }
}

/// The run whose outputs are written.
pub struct Run<'a> {
    pub measurements: &'a Measurements,
    /// The blurred image (the overlay's background); `None`: no overlay.
    pub image: Option<&'a Image>,
    pub stage: &'a PsfStage,
    /// The restoration, for the restoration outputs.
    pub restoration: Option<Restoration>,
    /// Depth of the restored image; `None`: the input's.
    pub depth: Option<SampleDepth>,
}

/// `report.json`: what the restoration did (stage timings including the write, memory,
/// iterations, residuals, clipping, warnings), with the PSF grid's summary and the motion
/// report it rests on.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    #[serde(flatten)]
    pub restore: RestoreReport,
    pub psf: GridSummary,
    pub motion: MotionReport,
}

impl Report {
    /// The report of `restoration`, restored with the PSFs of `stage`.
    pub fn new(stage: &PsfStage, restoration: &RestoreReport) -> Self {
        Report {
            restore: restoration.clone(),
            psf: stage.summary(),
            motion: stage.trajectory.report.clone(),
        }
    }

    /// Wall time of the restoration's own stages (every stage after the PSF grid).
    pub fn restore_seconds(&self) -> f64 {
        self.restore
            .timings
            .iter()
            .filter(|t| t.stage != "psf" && t.is_own())
            .map(|t| t.seconds)
            .sum()
    }
}

/// The software that made a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Software {
    pub name: &'static str,
    pub version: &'static str,
    pub git_commit: &'static str,
}

/// This build.
pub const SOFTWARE: Software = Software {
    name: env!("CARGO_PKG_NAME"),
    version: env!("CARGO_PKG_VERSION"),
    git_commit: env!("SVDEBLUR_GIT_COMMIT"),
};

/// The instants of a motion estimate that did not get the model asked for.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Fallbacks {
    /// Instants fitted with each model.
    pub fits: BTreeMap<FitKind, usize>,
    pub ill_conditioned: usize,
    pub interpolated: usize,
}

/// How a run's results came about, for anyone who must trust or repeat them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Provenance {
    pub software: Software,
    /// Wall time by step, in seconds: `psf_s`, `write_s` (the PSF files), `restore_write_s`
    /// (the restored image and the report); the service adds `load_s` and `store_s`.
    pub timings_s: BTreeMap<String, f64>,
    pub psf_grid: GridSummary,
    pub motion: MotionReport,
    /// PSD samples not used (out of range, near the edge, non-finite), all PSDs.
    pub invalid_samples: usize,
    pub fallbacks: Fallbacks,
    /// The restoration's report (`null` for the PSF alone).
    pub solver: Option<RestoreReport>,
    /// The motion's warnings, then the restoration's.
    pub warnings: Vec<String>,
}

/// What [`write`] wrote.
#[derive(Debug, Clone)]
pub struct Written {
    /// Each file written, where.
    pub files: Vec<(OutputFile, PathBuf)>,
    /// The restoration's report as written (also when `report.json` was left out).
    pub report: Option<Report>,
    pub provenance: Provenance,
}

impl Written {
    /// Where `file` was written, if it was.
    pub fn path(&self, file: OutputFile) -> Option<&Path> {
        self.files
            .iter()
            .find(|(f, _)| *f == file)
            .map(|(_, p)| p.as_path())
    }
}

/// Whether a file can be created in `dir` (which must exist): a probe file is created and
/// removed again.
fn probe_dir(dir: &Path) -> std::result::Result<(), String> {
    if !dir.is_dir() {
        return Err(format!("the folder {} does not exist", dir.display()));
    }
    let probe = dir.join(format!(".svdeblur-write-probe-{}", std::process::id()));
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
    {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            Ok(())
        }
        Err(e) => Err(format!("the folder {} is not writable: {e}", dir.display())),
    }
}

/// Whether the file `path` can be written: its folder exists and is writable, and the path is
/// not a folder. Checked before a run; the message says why not, for the caller to name its
/// flag.
pub fn check_file(path: &Path) -> std::result::Result<(), String> {
    if path.is_dir() {
        return Err(format!("{} is a folder, not a file", path.display()));
    }
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    probe_dir(parent)
}

/// Whether files can be written into the folder `dir`: it is a writable folder, or the nearest
/// folder that exists above it is writable, so the run can create it. Checked before a run;
/// nothing is left behind (a run refused later has written nothing, not even its folder).
pub fn check_dir(dir: &Path) -> std::result::Result<(), String> {
    if dir.exists() && !dir.is_dir() {
        return Err(format!("{} is a file, not a folder", dir.display()));
    }
    let mut existing = dir;
    while !existing.exists() {
        existing = match existing.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
    }
    if !existing.is_dir() {
        return Err(format!(
            "cannot create the folder {}: {} is a file",
            dir.display(),
            existing.display()
        ));
    }
    probe_dir(existing)
}

fn create_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(format!("creating {}", dir.display()), e))
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value).expect("reports serialise");
    std::fs::write(path, text).map_err(|e| Error::io(format!("writing {}", path.display()), e))
}

/// Writes the outputs of `run` that `dest` asks for (see the module documentation); reports
/// the stage `writing` to `progress`.
pub fn write(run: Run<'_>, dest: &Destination, progress: &dyn Progress) -> Result<Written> {
    let stage = run.stage;
    let motion = &stage.trajectory.report;
    let mut files = Vec::new();
    let mut timings_s = BTreeMap::new();
    timings_s.insert("psf_s".to_string(), stage.seconds);
    timings_s.insert("psf_grid_choice_s".to_string(), stage.choice.seconds);
    progress.update(0.0, "writing");

    let started = Instant::now();
    if let Some(dir) = &dest.psf_dir {
        create_dir(dir)?;
        let metadata = stage.metadata(&run.measurements.calibration);
        formats::write_psf_grid(&stage.grid, dir, metadata)?;
        files.push((PSF_GRID_NPY, dir.join(PSF_GRID_NPY.name)));
        files.push((PSF_GRID_JSON, dir.join(PSF_GRID_JSON.name)));
        if let Some(image) = run.image {
            let overlay = crate::psf::overlay::render(&image.luminance(), &stage.grid)?;
            let path = dir.join(PSF_OVERLAY.name);
            image::write_image(&overlay, &path, SampleDepth::U8)?;
            files.push((PSF_OVERLAY, path));
        }
    }
    timings_s.insert("write_s".to_string(), started.elapsed().as_secs_f64());

    let mut warnings = motion.warnings.clone();
    let report = match run.restoration {
        None => None,
        Some(mut restoration) => {
            let started = Instant::now();
            let restore = &mut restoration.report;
            if let Some(path) = &dest.restored {
                let depth = run.depth.unwrap_or(restoration.image.depth);
                let written = image::write_image(&restoration.image, path, depth)?;
                restore.clipped_samples = written.clipped;
                restore.warnings.extend(written.warnings);
                files.push((RESTORED, path.clone()));
            }
            restore.timings.push(StageTiming {
                stage: "write".into(),
                seconds: started.elapsed().as_secs_f64(),
            });
            let report = Report::new(stage, restore);
            if let Some(path) = &dest.report {
                write_json(path, &report)?;
                files.push((REPORT, path.clone()));
            }
            timings_s.insert(
                "restore_write_s".to_string(),
                started.elapsed().as_secs_f64(),
            );
            // The restoration repeats the motion's warnings: each is listed once.
            for w in &restore.warnings {
                if !warnings.contains(w) {
                    warnings.push(w.clone());
                }
            }
            Some(report)
        }
    };
    progress.update(1.0, "writing");
    let provenance = Provenance {
        software: SOFTWARE,
        timings_s,
        psf_grid: stage.summary(),
        motion: motion.clone(),
        invalid_samples: motion.validity.total_invalid(),
        fallbacks: Fallbacks {
            fits: motion.fits.clone(),
            ill_conditioned: motion.ill_conditioned,
            interpolated: motion.interpolated,
        },
        solver: report.as_ref().map(|r| r.restore.clone()),
        warnings,
    };
    Ok(Written {
        files,
        report,
        provenance,
    })
}

/// `image` as a file of `depth` holds it, written and read back by the one image writer and
/// reader (integer depths clip to [0, 1] and quantise): what a user of the outputs sees, for
/// scoring a restoration without writing it.
pub fn as_written(image: &Image, depth: SampleDepth) -> Result<Image> {
    let (_, bytes) = image::encode_image(image, true, depth, "restored image")?;
    image::decode_image(&bytes, "restored image", &ImageLimits::default())
}
