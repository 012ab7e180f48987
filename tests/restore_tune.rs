mod restore_scene;
use restore_scene::*;
use svdeblur::operator::{Boundary, SvConv};
use svdeblur::restore::tv::{restore_tv, TvOptions};
use svdeblur::restore::lucy::{lucy, lucy_pixelwise};
use svdeblur::progress::{CancelFlag, NoProgress};

#[test]
fn tune() {
    for (name, m) in [("heavy", HEAVY), ("moderate", MODERATE)] {
        let s = scene(256, m, 0.005, 1);
        let z = &s.blurred.channels[0];
        let b = interior_rmse(&s, z);
        let op = SvConv::new(&s.measured.grid, Boundary::Enlarged);
        eprintln!("{name}: blurred rmse {b:.4} extent {}", s.measured.summary().max_extent_px);
        for its in [10, 30, 60] {
            let sol = lucy(&op, z, op.extend(z), its, &NoProgress, &CancelFlag::new()).unwrap();
            let r = interior_rmse(&s, &op.crop(&sol.u)) / b;
            eprintln!("  lr {its}: {r:.4}");
        }
        for its in [30] {
            let t = std::time::Instant::now();
            let sol = lucy_pixelwise(&s.measured.dwell, z, 256, 256, 16, its, &NoProgress, &CancelFlag::new()).unwrap();
            let r = interior_rmse(&s, &sol.u) / b;
            eprintln!("  lr-pixel {its}: {r:.4} {:.1}s", t.elapsed().as_secs_f64());
        }
        for lam in [5e-4, 1e-3] {
            for (outer, cg, tol, pre) in [(5, 4, 1e-3, true), (5, 4, 1e-3, false), (8, 5, 1e-4, true), (8, 5, 1e-4, false), (10, 10, 1e-4, true)] {
                let o = TvOptions { lambda: lam, max_outer: outer, cg_iterations: cg, cg_tol: tol, tol: 1e-4, precondition: pre, ..TvOptions::default() };
                let t = std::time::Instant::now();
                let sol = restore_tv(&op, &s.measured.grid, z, op.extend(z), &o, &NoProgress, &CancelFlag::new()).unwrap();
                let r = interior_rmse(&s, &op.crop(&sol.u)) / b;
                eprintln!("  tv lam {lam:e} outer {outer} cg {cg} tol {tol:e} pre {pre}: ratio {r:.4} pairs {} its {} {:.1}s", sol.operator_pairs, sol.iterations, t.elapsed().as_secs_f64());
            }
        }
    }
}
