#!/usr/bin/env python3
"""Peer benchmark: PyLops' space-variant (bilinearly interpolated PSF grid) convolution.

Measures, on the problem the svdeblur Rust benchmarks use (512 x 512 float32 image, 15 x 15
PSF grid spread evenly over the frame, bilinear interpolation between grid PSFs: Olivas,
Sorel & Ford 2012, Eq. 9-11 / 15), PyLops'
``pylops.signalprocessing.NonStationaryConvolve2D(engine="numba")``:

* forward ``H @ x`` (and adjoint ``H.H @ y``) time per PSF size, median of N repeats after a
  warm-up call that also pays the numba JIT compile;
* 30 Richardson-Lucy iterations ``u <- u * H^T(z / max(H u, eps))`` on the largest size
  (fewer measured and extrapolated linearly when 30 would exceed ``--rl-budget``; the output
  then says so in ``extrapolated_from``);
* the dot test (``pylops.utils.dottest``) and an independent check of the forward against
  Eq. 15 computed with FFTs (``sum_i fftconvolve(alpha_i * x, h_i)``, float64), plus whether
  two forward calls on the same input give bit-identical output.

One JSON object goes to stdout, a readable summary to stderr.  See README.md beside this file.

Threads: ``NUMBA_NUM_THREADS`` (``--threads``, default 2) is set before numba is imported.
BLAS: if ``OPENBLAS_CORETYPE`` / ``OPENBLAS_L2_SIZE`` are set in the environment (some
machines of this workplace set them for old OpenBLAS builds), both are removed for this
process only, before numpy is imported, so the peer runs numpy's own kernel selection
(``--keep-blas-env`` keeps them).  What was found and which kernel runs is in the JSON.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import statistics
import sys
import time

# ----------------------------------------------------------------------------------------
# Arguments first: the environment must be fixed before numpy / numba are imported.
# ----------------------------------------------------------------------------------------

BLAS_ENV_VARS = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description="PyLops NonStationaryConvolve2D (numba) peer benchmark; JSON on stdout."
    )
    p.add_argument("--sizes", default="31,101",
                   help="comma-separated odd PSF sizes (default 31,101)")
    p.add_argument("--repeats", type=int, default=0,
                   help="timed forward (and adjoint) calls per size after warm-up; "
                        "0 = auto: as many as fit in --forward-budget, clamped to 3..15")
    p.add_argument("--forward-budget", type=float, default=25.0,
                   help="seconds of timed forward+adjoint calls per size for --repeats 0 "
                        "(default 25)")
    p.add_argument("--rl-iterations", type=int, default=30,
                   help="Richardson-Lucy iterations to report (default 30)")
    p.add_argument("--rl-size", type=int, default=None,
                   help="PSF size for Richardson-Lucy (default: largest of --sizes)")
    p.add_argument("--rl-budget", type=float, default=60.0,
                   help="seconds allowed for the measured RL iterations; if the requested "
                        "count would take longer, fewer are run and the time is extrapolated "
                        "linearly (default 60; 0 = always run all)")
    p.add_argument("--no-rl", action="store_true", help="skip Richardson-Lucy")
    p.add_argument("--no-check", action="store_true",
                   help="skip the FFT Eq. 15 reference check of the forward")
    p.add_argument("--threads", type=int, default=2,
                   help="NUMBA_NUM_THREADS (default 2, the Rust benchmark's core count)")
    p.add_argument("--keep-blas-env", action="store_true",
                   help="keep OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE if set (default: unset "
                        "both for this process)")
    p.add_argument("--grid", type=int, default=15, help="PSF grid points per axis (15)")
    p.add_argument("--image-size", type=int, default=512, help="image side (512)")
    p.add_argument("--seed", type=int, default=2012, help="seed for image and PSFs")
    p.add_argument("--quick", action="store_true",
                   help="smoke run: sizes 31 only unless --sizes given, 3 repeats, "
                        "3 RL iterations extrapolated to --rl-iterations")
    p.add_argument("--pretty", action="store_true", help="indent the JSON")
    p.add_argument("--psf-grid", default=None, metavar="DIR",
                   help="run on an svdeblur PSF grid (DIR/psf_grid.npy and DIR/psf_grid.json, "
                        "as `svdeblur psf` and `svdeblur bench scale` write them): its kernels, "
                        "frame size and grid replace --sizes, --image-size and --grid (square "
                        "frames; the grid positions are rounded to a spacing exact in binary, "
                        "which PyLops' regular-sampling check needs)")
    args = p.parse_args(argv)
    if args.quick:
        if "--sizes" not in " ".join(sys.argv[1:] if argv is None else argv):
            args.sizes = "31"
        if args.repeats == 0:
            args.repeats = 3
    if args.psf_grid:
        with open(os.path.join(args.psf_grid, "psf_grid.json")) as f:
            meta = json.load(f)
        if meta["width"] != meta["height"] or len(meta["grid_x"]) != len(meta["grid_y"]):
            p.error("--psf-grid: only square frames with square grids are supported")
        args.sizes = str(meta["k"])
        args.image_size = int(meta["width"])
        args.grid = len(meta["grid_x"])
        args.rl_size = int(meta["k"])
    args.sizes = [int(s) for s in str(args.sizes).split(",") if s.strip()]
    for k in args.sizes:
        if k < 1 or k % 2 == 0:
            p.error(f"PSF sizes must be odd and positive, got {k}")
    if args.rl_size is None:
        args.rl_size = max(args.sizes)
    elif args.rl_size % 2 == 0:
        p.error("--rl-size must be odd")
    return args


ARGS = parse_args()

BLAS_ENV_FOUND = {k: os.environ.get(k) for k in BLAS_ENV_VARS}
BLAS_ENV_UNSET = False
if not ARGS.keep_blas_env and any(v is not None for v in BLAS_ENV_FOUND.values()):
    for _k in BLAS_ENV_VARS:  # both together, this process only
        os.environ.pop(_k, None)
    BLAS_ENV_UNSET = True

os.environ["NUMBA_NUM_THREADS"] = str(ARGS.threads)

import numpy as np  # noqa: E402
import numba  # noqa: E402
import scipy  # noqa: E402
from scipy.signal import fftconvolve  # noqa: E402

import pylops  # noqa: E402
from pylops.signalprocessing import NonStationaryConvolve2D  # noqa: E402
from pylops.utils import dottest  # noqa: E402

try:
    import threadpoolctl  # noqa: E402
except ImportError:  # optional: only for reporting which BLAS kernel runs
    threadpoolctl = None


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------
# Machine description
# ----------------------------------------------------------------------------------------

def cpu_model() -> str | None:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def loadavg():
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def blas_info():
    if threadpoolctl is None:
        return None
    out = []
    for d in threadpoolctl.threadpool_info():
        out.append({k: d.get(k) for k in
                    ("user_api", "internal_api", "version", "architecture",
                     "num_threads", "threading_layer", "prefix")})
    return out


def machine_info():
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = None
    return {
        "nproc": affinity or os.cpu_count(),
        "cpu_count": os.cpu_count(),
        "cpu_model": cpu_model(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "loadavg_start": loadavg(),
    }


# ----------------------------------------------------------------------------------------
# Problem: image and PSF grid (deterministic)
# ----------------------------------------------------------------------------------------

def grid_positions(n: int, length: int) -> np.ndarray:
    """``n`` positions spread evenly over ``0 ..= length-1`` (as svdeblur's psf::grid).

    For 15 points over 512 pixels this is 36.5 * i, exact in binary floating point, so
    PyLops' check that ``np.diff(ihx)`` is constant holds.
    """
    if n <= 1:
        return np.array([(length - 1) / 2.0])
    return (length - 1) * np.arange(n, dtype=np.float64) / (n - 1)


def exact_grid_positions(n: int, length: int) -> np.ndarray:
    """``n`` positions from 0 with a spacing of ``(length-1)/(n-1)`` rounded down to a multiple
    of 1/64: exact in binary, so ``np.diff`` is constant as PyLops asks (at most 0.016 px per
    step from svdeblur's ``grid_positions``)."""
    if n <= 1:
        return np.array([(length - 1) / 2.0])
    step = math.floor((length - 1) / (n - 1) * 64.0) / 64.0
    return step * np.arange(n, dtype=np.float64)


def load_psf_grid(directory: str) -> np.ndarray:
    """The ``(gy, gx, k, k)`` kernels of an svdeblur PSF grid, float32."""
    return np.load(os.path.join(directory, "psf_grid.npy")).astype(np.float32)


def make_image(n: int, rng: np.random.Generator) -> np.ndarray:
    """Positive test scene: smooth background, bright rectangles and discs, texture."""
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64) / n
    img = 0.2 + 0.15 * np.sin(6.0 * xx + 1.0) * np.cos(4.0 * yy)
    for _ in range(24):
        r0, c0 = rng.integers(0, n, 2)
        h, w = rng.integers(n // 40, n // 8, 2)
        img[r0:r0 + h, c0:c0 + w] += rng.uniform(0.2, 0.6)
    for _ in range(24):
        cy, cx = rng.uniform(0, 1, 2)
        rad = rng.uniform(0.01, 0.05)
        img[(yy - cy) ** 2 + (xx - cx) ** 2 < rad ** 2] += rng.uniform(0.3, 0.8)
    img += 0.05 * rng.random((n, n))
    return np.clip(img, 0.01, None).astype(np.float32)


def line_psf(k: int, length: float, angle: float, curve: float) -> np.ndarray:
    """Anti-aliased (bilinearly splatted) slightly curved segment through the kernel centre,
    normalised to sum 1: a motion-blur-like PSF."""
    h = np.zeros((k, k), dtype=np.float64)
    c = (k - 1) / 2.0
    nsamp = max(8, int(8 * length) + 1)
    t = np.linspace(-0.5, 0.5, nsamp)
    # along-track position and a small quadratic cross-track bend
    a = t * length
    b = curve * length * (t ** 2 - 1.0 / 12.0)
    ca, sa = math.cos(angle), math.sin(angle)
    rows = c + a * sa + b * ca
    cols = c + a * ca - b * sa
    r0 = np.floor(rows).astype(int)
    c0 = np.floor(cols).astype(int)
    fr, fc = rows - r0, cols - c0
    for dr, dc, w in ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc),
                      (1, 0, fr * (1 - fc)), (1, 1, fr * fc)):
        rr, cc = r0 + dr, c0 + dc
        ok = (rr >= 0) & (rr < k) & (cc >= 0) & (cc < k)
        np.add.at(h, (rr[ok], cc[ok]), w[ok])
    h /= h.sum()
    return h.astype(np.float32)


def make_psf_grid(g: int, k: int, seed: int) -> np.ndarray:
    """``(g, g, k, k)`` grid: hs[a, b] is the PSF at row ihx[a], column ihz[b] (the same
    ``(gy, gx, ky, kx)`` layout as svdeblur's PsfGrid.kernels).  Length and direction vary
    smoothly over the frame (a rotation-plus-translation-like field) with a seeded jitter;
    the longest segment is about 0.9 k."""
    rng = np.random.default_rng(seed + 1000 * k)
    hs = np.empty((g, g, k, k), dtype=np.float32)
    u = np.linspace(-1.0, 1.0, g)
    for a in range(g):
        for b in range(g):
            y, x = u[a], u[b]
            # translation (0.35, 0.15) plus rotation about the centre -> velocity field
            vx = 0.35 - 0.45 * y
            vy = 0.15 + 0.45 * x
            speed = math.hypot(vx, vy)  # in [~0.0, ~1.05]
            length = max(1.0, (k - 2) * min(0.9, 0.15 + 0.7 * speed / 1.05))
            length *= rng.uniform(0.9, 1.0)
            angle = math.atan2(vy, vx) + rng.normal(0.0, 0.05)
            curve = rng.uniform(-0.15, 0.15)
            hs[a, b] = line_psf(k, length, angle, curve)
    return hs


# ----------------------------------------------------------------------------------------
# Reference: Eq. (15) with FFTs, float64
# ----------------------------------------------------------------------------------------

def eq15_reference(x: np.ndarray, hs: np.ndarray, ihx: np.ndarray, ihz: np.ndarray):
    """``H x = sum_i (alpha_i x) * h_i`` with hat-function bilinear weights (Eq. 11), zero
    outside the frame ('same' linear convolution, kernel centred at k//2), as PyLops."""
    n0, n1 = x.shape
    k0, k1 = hs.shape[2:]
    r0, r1 = k0 // 2, k1 // 2
    xd = x.astype(np.float64)
    y = np.zeros((n0 + 2 * r0, n1 + 2 * r1))  # full-size accumulator, cropped at the end

    def hat(pos, nodes, i):
        d = nodes[1] - nodes[0] if len(nodes) > 1 else np.inf
        w = np.clip(1.0 - np.abs(pos - nodes[i]) / d, 0.0, 1.0)
        # constant extrapolation outside the grid (PyLops clamps to the end filters)
        if i == 0:
            w[pos < nodes[0]] = 1.0
        if i == len(nodes) - 1:
            w[pos > nodes[-1]] = 1.0
        return w

    rows = np.arange(n0, dtype=np.float64)
    cols = np.arange(n1, dtype=np.float64)
    for a in range(len(ihx)):
        wa = hat(rows, ihx, a)
        ra = np.nonzero(wa)[0]
        if ra.size == 0:
            continue
        for b in range(len(ihz)):
            wb = hat(cols, ihz, b)
            cb = np.nonzero(wb)[0]
            if cb.size == 0:
                continue
            blk = xd[ra[0]:ra[-1] + 1, cb[0]:cb[-1] + 1] * np.outer(
                wa[ra[0]:ra[-1] + 1], wb[cb[0]:cb[-1] + 1])
            full = fftconvolve(blk, hs[a, b].astype(np.float64), mode="full")
            y[ra[0]:ra[0] + full.shape[0], cb[0]:cb[0] + full.shape[1]] += full
    return y[r0:r0 + n0, r1:r1 + n1]


# ----------------------------------------------------------------------------------------
# Measurements
# ----------------------------------------------------------------------------------------

def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def timed_cpu(fn):
    """Wall and process CPU time (all threads) of one call."""
    c = time.process_time()
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, time.process_time() - c, out


def summarize(ts):
    return {
        "median_ms": round(1e3 * statistics.median(ts), 3),
        "min_ms": round(1e3 * min(ts), 3),
        "max_ms": round(1e3 * max(ts), 3),
        "n": len(ts),
    }


def bench_size(k, x, ihx, ihz, args):
    hs = load_psf_grid(args.psf_grid) if args.psf_grid else make_psf_grid(args.grid, k, args.seed)
    t_build, Op = timed(lambda: NonStationaryConvolve2D(
        dims=x.shape, hs=hs, ihx=tuple(ihx), ihz=tuple(ihz), engine="numba",
        dtype="float32"))
    xv = x.ravel()
    # warm-up: first calls pay the numba JIT compile (once per process and signature)
    t_fw0, y0 = timed(lambda: Op @ xv)
    t_ad0, _ = timed(lambda: Op.H @ y0)
    log(f"  k={k}: first forward {t_fw0:.2f} s, first adjoint {t_ad0:.2f} s "
        "(include JIT compile on first size)")
    if args.repeats > 0:
        n = args.repeats
    else:
        # one more warm call each to estimate the steady-state cost
        t1, _ = timed(lambda: Op @ xv)
        t2, _ = timed(lambda: Op.H @ y0)
        n = int(args.forward_budget // max(t1 + t2, 1e-9))
        n = min(15, max(3, n))
    tf, ta, cf, ca = [], [], [], []
    y_last = None
    for _ in range(n):
        t, c, y_last = timed_cpu(lambda: Op @ xv)
        tf.append(t)
        cf.append(c)
        t, c, _ = timed_cpu(lambda: Op.H @ y0)
        ta.append(t)
        ca.append(c)
    res = {
        "forward": summarize(tf),
        "adjoint": summarize(ta),
        # process CPU time over all threads: less sensitive to other load on a shared
        # machine than wall time (wall ~= cpu / threads when the cores are free)
        "forward_cpu_median_ms": round(1e3 * statistics.median(cf), 3),
        "adjoint_cpu_median_ms": round(1e3 * statistics.median(ca), 3),
        "first_forward_ms": round(1e3 * t_fw0, 1),
        "first_adjoint_ms": round(1e3 * t_ad0, 1),
        "build_ms": round(1e3 * t_build, 1),
        "forward_all_ms": [round(1e3 * t, 2) for t in tf],
        "adjoint_all_ms": [round(1e3 * t, 2) for t in ta],
    }
    # consistency: dot test (pylops) and our own relative mismatch with seeded vectors
    np.random.seed(args.seed + k)
    res["dottest"] = bool(dottest(Op, rtol=1e-4, raiseerror=False, verb=False))
    rng = np.random.default_rng(args.seed + 7 * k)
    u = rng.standard_normal(Op.shape[1]).astype(np.float32)
    v = rng.standard_normal(Op.shape[0]).astype(np.float32)
    lhs = float(np.dot((Op @ u).astype(np.float64), v.astype(np.float64)))
    rhs = float(np.dot(u.astype(np.float64), (Op.H @ v).astype(np.float64)))
    res["dottest_rel_mismatch"] = abs(lhs - rhs) / max(abs(lhs), abs(rhs), 1e-300)
    # forward repeatability (the numba forward scatters inside a parallel loop)
    y1 = Op @ xv
    res["forward_bit_identical_on_repeat"] = bool(np.array_equal(y_last, y1))
    res["forward_repeat_max_abs_diff"] = float(np.max(np.abs(
        y_last.astype(np.float64) - y1.astype(np.float64))))
    if not args.no_check:
        t_refs = []
        for _ in range(3):
            t_ref, yref = timed(lambda: eq15_reference(x, hs, ihx, ihz))
            t_refs.append(t_ref)
        yd = y1.reshape(x.shape).astype(np.float64)
        err = np.linalg.norm(yd - yref) / np.linalg.norm(yref)
        res["eq15_fft_check"] = {
            "rel_l2_err": float(err),
            "max_abs_err": float(np.max(np.abs(yd - yref))),
            # NOT PyLops: this script's own float64 scipy.signal.fftconvolve version of
            # Eq. 15 (225 cropped blocks, single-threaded), median of 3 calls
            "ref_median_ms": round(1e3 * statistics.median(t_refs), 1),
        }
    return res, Op


def richardson_lucy(Op, x_true, args):
    z = (Op @ x_true.ravel()).astype(np.float32)
    eps = np.float32(1e-6)
    u = np.full_like(z, np.float32(z.mean()))
    n_req = args.rl_iterations
    times = []

    def err(u_):
        return float(np.linalg.norm(u_ - x_true.ravel()) / np.linalg.norm(x_true))

    err0 = err(u)
    n_run = n_req
    c_all = time.process_time()
    t_all = time.perf_counter()
    for it in range(n_req):
        t = time.perf_counter()
        hu = Op @ u
        ratio = z / np.maximum(hu, eps)
        u = u * (Op.H @ ratio)
        times.append(time.perf_counter() - t)
        if args.quick and it + 1 >= 3 and n_req > 3:
            n_run = it + 1
            break
        if it == 0 and args.rl_budget > 0:
            # decide from the first iteration how many fit in the budget
            fit = int(args.rl_budget // max(times[0], 1e-9))
            n_run = max(2, min(n_req, fit))
            if n_run < n_req:
                log(f"  RL: one iteration {times[0]:.1f} s; measuring {n_run} of {n_req} "
                    "iterations and extrapolating linearly")
        if it + 1 >= n_run:
            break
    measured = time.perf_counter() - t_all
    measured_cpu = time.process_time() - c_all
    n_done = len(times)
    per_iter = measured / n_done
    total = measured if n_done == n_req else per_iter * n_req
    return {
        "iterations": n_req,
        "iterations_measured": n_done,
        "measured_s": round(measured, 3),
        "measured_cpu_s": round(measured_cpu, 3),
        "per_iteration_s": round(per_iter, 4),
        "per_iteration_all_s": [round(t, 3) for t in times],
        "total_s": round(total, 3),
        "extrapolated_from": None if n_done == n_req else n_done,
        "rel_err_start": round(err0, 5),
        "rel_err_end": round(err(u), 5),
        "finite": bool(np.all(np.isfinite(u))),
    }


def main():
    args = ARGS
    info = machine_info()
    n = args.image_size
    positions = exact_grid_positions if args.psf_grid else grid_positions
    ihx = positions(args.grid, n)
    ihz = positions(args.grid, n)
    rng = np.random.default_rng(args.seed)
    x = make_image(n, rng)

    log(f"pylops {pylops.__version__}, numba {numba.__version__}, numpy {np.__version__}; "
        f"NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}; nproc {info['nproc']}, "
        f"load {info['loadavg_start']}")
    if BLAS_ENV_UNSET:
        log(f"  unset for this process: {BLAS_ENV_FOUND}")
    log(f"image {n} x {n} float32, PSF grid {args.grid} x {args.grid}, "
        f"grid step {ihx[1] - ihx[0] if len(ihx) > 1 else 0} px, sizes {args.sizes}")

    per_size = {}
    ops = {}
    for k in args.sizes:
        res, Op = bench_size(k, x, ihx, ihz, args)
        per_size[str(k)] = res
        ops[k] = Op
        msg = (f"  k={k}: forward median {res['forward']['median_ms']:.1f} ms, adjoint "
               f"median {res['adjoint']['median_ms']:.1f} ms (n={res['forward']['n']}; "
               f"forward CPU {res['forward_cpu_median_ms']:.0f} ms over all threads); "
               f"dottest {res['dottest']} (rel {res['dottest_rel_mismatch']:.1e}); "
               f"repeat identical {res['forward_bit_identical_on_repeat']}")
        if "eq15_fft_check" in res:
            msg += (f"; vs FFT Eq.15 rel err {res['eq15_fft_check']['rel_l2_err']:.1e} "
                    f"(that scipy FFT reference: {res['eq15_fft_check']['ref_median_ms']:.0f}"
                    " ms)")
        log(msg)

    rl = None
    if not args.no_rl:
        k = args.rl_size
        if k not in ops:
            hs = make_psf_grid(args.grid, k, args.seed)
            ops[k] = NonStationaryConvolve2D(x.shape, hs, tuple(ihx), tuple(ihz),
                                             engine="numba", dtype="float32")
        rl = richardson_lucy(ops[k], x, args)
        rl["psf_size"] = k
        ex = rl["extrapolated_from"]
        log(f"  RL {rl['iterations']} it, k={k}: {rl['total_s']:.1f} s"
            + (f" (EXTRAPOLATED from {ex} iterations, {rl['measured_s']:.1f} s measured)"
               if ex else "")
            + f"; rel err {rl['rel_err_start']} -> {rl['rel_err_end']}")

    info["loadavg_end"] = loadavg()
    try:
        threading_layer = numba.threading_layer()
    except ValueError:
        threading_layer = None
    out = {
        "peer": "pylops",
        "operator": "pylops.signalprocessing.NonStationaryConvolve2D(engine='numba')",
        "version": pylops.__version__,
        "versions": {
            "pylops": pylops.__version__, "numba": numba.__version__,
            "numpy": np.__version__, "scipy": scipy.__version__,
            "python": platform.python_version(),
        },
        "date_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "problem": {
            "image": [n, n], "dtype": "float32", "grid": [args.grid, args.grid],
            "grid_positions_px": [float(v) for v in ihx],
            "psf": (f"svdeblur PSF grid {args.psf_grid}" if args.psf_grid
                    else "normalised anti-aliased curved line segments, seeded"),
            "seed": args.seed, "boundary": "zero outside the frame (same-size output)",
        },
        "numba_threads": numba.get_num_threads(),
        "numba_threading_layer": threading_layer,
        "forward_ms": {k: v["forward"]["median_ms"] for k, v in per_size.items()},
        "adjoint_ms": {k: v["adjoint"]["median_ms"] for k, v in per_size.items()},
        "forward_cpu_ms": {k: v["forward_cpu_median_ms"] for k, v in per_size.items()},
        # secondary, NOT PyLops: scipy fftconvolve Eq. 15 reference (float64, 1 thread)
        "scipy_fft_eq15_ms": {k: v["eq15_fft_check"]["ref_median_ms"]
                              for k, v in per_size.items() if "eq15_fft_check" in v},
        "rl30_s": rl["total_s"] if rl and rl["iterations"] == 30 else None,
        "rl30_extrapolated_from": rl["extrapolated_from"] if rl else None,
        "rl": rl,
        "dottest": all(v["dottest"] for v in per_size.values()),
        "sizes": per_size,
        "blas": {
            "env_found": BLAS_ENV_FOUND,
            "env_unset_for_this_process": BLAS_ENV_UNSET,
            "threadpool": blas_info(),
        },
        "machine": info,
        "quick": bool(args.quick),
    }
    print(json.dumps(out, indent=2 if args.pretty else None))


if __name__ == "__main__":
    main()
