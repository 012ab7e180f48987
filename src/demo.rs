//! `svdeblur demo`: the whole system on one machine, with nothing to prepare. It simulates the
//! example natural-image scene, starts the service in-process on a loopback port, and restores the
//! capture through it exactly as a ground station would (`client`: calibration, upload, job,
//! polling, download); then writes blurred (with the PSF overlay, not dimmed) | restored | truth
//! side by side as `demo.png`, each panel captioned with its RMSE against the truth, and prints
//! the RMSE and the timings. The scene is built into the binary, so
//! the demo runs from any directory.

use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::Parser;

use crate::accuracy::metrics::rmse;
use crate::charts::{self, Canvas};
use crate::client::{Backoff, CaptureFiles, Client, Submission};
use crate::io::formats;
use crate::io::image::{self, Image, ImageLimits, SampleDepth};
use crate::progress::BarProgress;
use crate::service::config::ServeArgs;
use crate::{Error, Result};

/// The scene the demo simulates, under `examples/`.
pub const SCENE: &str = crate::simulate::examples::NATURAL_IMAGE_SCENE.0;
/// The scene and the files it references, built into the binary: paths under `examples/`.
const EXAMPLE: [(&str, &[u8]); 2] = [
    crate::simulate::examples::NATURAL_IMAGE_SCENE,
    crate::simulate::examples::ASTRONAUT_GRAY,
];
/// The process it runs.
pub const PROCESS: &str = "restore-tv";

/// The service's settings: the defaults (and `SVDEBLUR_*` variables) with the demo's data dir.
#[derive(Parser)]
struct DemoServe {
    #[command(flatten)]
    args: ServeArgs,
}

/// Height of the caption band above the panels.
pub const CAPTION_BAND: usize = 58;

/// Panels side by side under a white band that captions each with two lines (what it is, then
/// its RMSE against the truth), as one 8-bit RGB image; gray panels are repeated in each channel.
fn captioned(panels: &[(&Image, [String; 2])]) -> Result<Image> {
    let height = panels.iter().map(|p| p.0.height).max().unwrap_or(0) + CAPTION_BAND;
    let width: usize = panels.iter().map(|p| p.0.width).sum();
    let mut channels = vec![vec![1.0f32; width * height]; 3];
    let mut x0 = 0;
    for (p, _) in panels {
        for (c, plane) in channels.iter_mut().enumerate() {
            let src = &p.channels[c.min(p.channels.len() - 1)];
            for y in 0..p.height {
                let row = (y + CAPTION_BAND) * width + x0;
                plane[row..row + p.width].copy_from_slice(&src[y * p.width..(y + 1) * p.width]);
            }
        }
        x0 += p.width;
    }
    let mut canvas = Canvas::from_image(&Image::new(width, height, channels, SampleDepth::U8));
    {
        let area = canvas.area();
        let mut x0 = 0;
        for (p, [what, score]) in panels {
            charts::text(&area, what, 20.0, &charts::INK, (x0 as i32 + 10, 8))?;
            charts::text(&area, score, 16.0, &charts::INK, (x0 as i32 + 10, 34))?;
            x0 += p.width;
        }
    }
    Ok(canvas.into_image())
}

/// Writes the built-in [`EXAMPLE`] files under `dir`; returns the scene file's path.
fn write_example(dir: &Path) -> Result<PathBuf> {
    crate::simulate::examples::write_files(&EXAMPLE, dir)?;
    Ok(dir.join(SCENE))
}

/// Runs the demo into `out`: `example/` (the built-in scene), `scene/` (the simulation),
/// `data/` (the service's), `results/` (the job's outputs and provenance) and `demo.png`.
pub fn run(out: &Path) -> Result<()> {
    let started = Instant::now();
    let scene_dir = out.join("scene");
    let scene = write_example(&out.join("example"))?;
    let loaded = crate::simulate::LoadedScene::load(&scene)?;
    let sim = crate::simulate::simulate(&loaded)?;
    crate::simulate::write_outputs(&sim, &scene_dir)?;
    let simulated = started.elapsed().as_secs_f64();
    eprintln!(
        "simulated examples/{SCENE}: {} x {} frame, {} PSD samples ({simulated:.1} s)",
        sim.blurred.width,
        sim.blurred.height,
        sim.stream.len()
    );

    let data_dir = out.join("data");
    let serve = DemoServe::try_parse_from([
        "serve".as_ref(),
        "--bind".as_ref(),
        "127.0.0.1:0".as_ref(),
        "--data-dir".as_ref(),
        data_dir.as_os_str(),
    ])
    .map_err(|e| Error::service("the demo's service settings", e))?
    .args;
    let results = out.join("results");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::io("starting the async runtime", e))?;
    let restore_started = Instant::now();
    let job = rt.block_on(async {
        let listener = tokio::net::TcpListener::bind(serve.bind)
            .await
            .map_err(|e| Error::io("binding a loopback port", e))?;
        let addr = listener
            .local_addr()
            .map_err(|e| Error::io("reading the bound address", e))?;
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(crate::service::app::run(serve, listener, async move {
            let _ = stop_rx.await;
        }));
        let client = Client::new(&format!("http://{addr}"), None, Backoff::default())?;
        let files = CaptureFiles {
            image: scene_dir.join("blurred.png"),
            psd: scene_dir.join("psd.csv"),
            capture: Some(scene_dir.join("capture.json")),
        };
        let calibration = scene_dir.join("calibration.json").display().to_string();
        let submission = Submission {
            calibration: &calibration,
            files: &files,
            process: PROCESS,
            inputs: serde_json::Map::new(),
            wait: true,
            out: Some(&results),
        };
        let bar = BarProgress::new();
        let job = client.submit(&submission, &bar).await;
        bar.finish();
        let _ = stop_tx.send(());
        let stopped = server
            .await
            .map_err(|e| Error::service("the in-process service", e))?;
        let job = job?;
        stopped.map_err(|e| Error::service("the in-process service", format!("{e:#}")))?;
        Ok::<_, Error>(job)
    })?;
    let restored_s = restore_started.elapsed().as_secs_f64();

    let limits = ImageLimits::default();
    let restored = image::read_image(&results.join("restored.tiff"), &limits)?;
    let (grid, _) = formats::read_psf_grid(&results)?;
    let blurred_lum = sim.blurred.luminance();
    let truth_lum = sim.truth.luminance();
    let restored_lum = restored.luminance();
    if restored_lum.len() != truth_lum.len() {
        return Err(Error::service(
            "the restored image",
            format!(
                "it is {} x {}, the truth {} x {}",
                restored.width, restored.height, sim.truth.width, sim.truth.height
            ),
        ));
    }
    let overlay = crate::psf::overlay::render(&blurred_lum, &grid)?;
    let gray =
        |plane: Vec<f32>| Image::gray(sim.truth.width, sim.truth.height, plane, SampleDepth::U8);
    let restored_lum: Vec<f32> = restored_lum.iter().map(|v| v.clamp(0.0, 1.0)).collect();
    let blurred_rmse = rmse(&blurred_lum, &truth_lum);
    let restored_rmse = rmse(&restored_lum, &truth_lum);
    let against = |r: f64| format!("RMSE {r:.4} against the truth");
    let picture = captioned(&[
        (
            &overlay,
            [
                "blurred, with PSF traces and insets".into(),
                against(blurred_rmse),
            ],
        ),
        (
            &gray(restored_lum),
            [format!("restored ({PROCESS})"), against(restored_rmse)],
        ),
        (
            &gray(truth_lum),
            [
                "truth (the scene at exposure start)".into(),
                "what the RMSE is measured against".into(),
            ],
        ),
    ])?;
    let png: PathBuf = out.join("demo.png");
    image::write_image(&picture, &png, SampleDepth::U8)?;
    println!("RMSE against the truth: blurred {blurred_rmse:.4}, restored {restored_rmse:.4}");
    println!(
        "timings: simulate {simulated:.1} s, service round trip (upload, {PROCESS} job {job}, download) {restored_s:.1} s, total {:.1} s",
        started.elapsed().as_secs_f64()
    );
    println!(
        "wrote {} (captioned: blurred with PSFs | restored | truth)",
        png.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::charts::tests::dark_pixels;
    use crate::charts::Rect;

    #[test]
    fn each_panel_is_captioned_above_its_unchanged_pixels() {
        let gray = Image::gray(300, 200, vec![0.25; 300 * 200], SampleDepth::U8);
        let texts = || {
            [
                "restored".to_string(),
                "RMSE 0.0123 against the truth".into(),
            ]
        };
        let picture = captioned(&[(&gray, texts()), (&gray, texts())]).unwrap();
        assert_eq!((picture.width, picture.height), (600, 200 + CAPTION_BAND));
        for x0 in [0, 300] {
            let line = |y0, h| Rect::new(x0, y0, 300, h);
            assert!(
                dark_pixels(&picture, &line(0, 30), 0.5) > 100,
                "title at {x0}"
            );
            assert!(
                dark_pixels(&picture, &line(30, 28), 0.5) > 100,
                "RMSE at {x0}"
            );
        }
        let panel = Rect::new(0, CAPTION_BAND as i32, 600, 200);
        assert_eq!(dark_pixels(&picture, &panel, 0.26), 600 * 200);
        assert_eq!(dark_pixels(&picture, &panel, 0.24), 0);
    }
}
