use svdeblur::accuracy::study::{run_scene, Config, Group};
use svdeblur::pipeline::{Method, Prior, PsfOptions, RestoreOptions};
use svdeblur::simulate::LoadedScene;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let loaded = LoadedScene::load(std::path::Path::new(&args[1])).unwrap();
    let mut configs = Vec::new();
    let mk = |label: String, prior: Prior, alpha: f64, f: f64, it: usize| Config {
        group: Group::Prior,
        label,
        psf: PsfOptions::default(),
        restore: Some(RestoreOptions {
            method: Method::Tv,
            prior,
            alpha,
            iterations: Some(it),
            ..RestoreOptions::default()
        }),
        lambda_factor: f,
        variant: None,
        ignore_lens: false,
    };
    configs.push(mk("tv".into(), Prior::Tv, 1.0, 1.0, 6));
    for &a in &[0.5, 0.7, 0.8] {
        for &f in &[0.1, 0.25, 0.5, 1.0] {
            configs.push(mk(
                format!("hl a={a} f={f}"),
                Prior::HyperLaplacian,
                a,
                f,
                6,
            ));
        }
    }
    configs.push(mk(
        "hl a=0.7 f=0.5 it10".into(),
        Prior::HyperLaplacian,
        0.7,
        0.5,
        10,
    ));
    run_scene(&loaded, &configs, true, &mut |r| {
        eprintln!(
            "{:<28} {:.2} s RMSE {:.4} ssim {:.4}",
            r.label, r.total_seconds, r.rmse_interior, r.ssim
        )
    })
    .unwrap();
}
