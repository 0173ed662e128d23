"""Side-by-side speed and accuracy of magpipe's solvers against their peers, in one run.

    make bench                      # default sizes (a few minutes on 2 cores)
    python benchmarks/run.py --quick
    python benchmarks/run.py --big  # adds the 50-million-sample streaming memory check

Peers: FilterPy's UnscentedKalmanFilter (MerweScaledSigmaPoints) with the same state,
process model, noise and measurement model as magpipe's ukf; scipy.optimize.least_squares
called per sample, warm-started, with the analytic Jacobian, against nls and glsdc.  The
peers call magpipe's compiled field model for h(x), so the ratio measures the solver, not
the model.  Figures are samples per second of CPU time (time.process_time: one core, and
steadier than wall time on a busy machine); ratios are magpipe / peer.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from magpipe.crlb import crlb_std, rms_bound  # noqa: E402
from magpipe.estimate import estimate_log  # noqa: E402
from magpipe.fit import fit_log  # noqa: E402
from magpipe.io.log import read_log  # noqa: E402
from magpipe.simulate import simulate  # noqa: E402
from magpipe.solvers.base import SolverSettings  # noqa: E402


def _timed(fn, repeat=5):
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t0)
    return best, out


def _rmse(x, y, lg, n=None):
    n = len(x) if n is None else n
    ex = x[:n] - lg.reference["x_mm"][:n]
    ey = y[:n] - lg.reference["y_mm"][:n]
    return 1e3 * np.sqrt(np.mean(ex**2)), 1e3 * np.sqrt(np.mean(ey**2))


def fast_model(model):
    """h(x, y, theta) -> (readings (C,), Jacobian (C, 3)) through magpipe's compiled kernel,
    with the model's arrays built once (what a careful user of the peers would do)."""
    from magpipe.field.kernels import predict_many

    arrays = model.arrays()
    c = len(model.channels)
    pose = np.zeros((1, 3))
    h = np.empty((1, c))
    jac = np.empty((1, c, 3))
    outside = np.zeros((1, len(model.layout.sensors)), dtype=np.int64)

    def f(x, y, th=0.0):
        pose[0, 0], pose[0, 1], pose[0, 2] = x, y, th
        predict_many(pose, *arrays, h, jac, outside)
        return h[0], jac[0]

    return f


def scipy_least_squares(lg, model, n):
    """Per-sample scipy least_squares (method 'lm'), warm-started, analytic Jacobian."""
    from scipy.optimize import least_squares

    w = 1.0 / np.asarray(model.noise_v)
    hj = fast_model(model)
    x0 = np.array([lg.reference["x_mm"][0], lg.reference["y_mm"][0]])
    out = np.empty((n, 2))
    for i in range(n):
        v = lg.readings_v[i]

        def fun(p, v=v):
            return (hj(p[0], p[1])[0] - v) * w

        def jac(p):
            return hj(p[0], p[1])[1][:, :2] * w[:, None]

        r = least_squares(fun, x0, jac=jac, method="lm", xtol=1e-10)
        out[i] = x0 = r.x
    return out


def filterpy_ukf(lg, model, n, settings):
    """FilterPy's UKF with magpipe's ukf state, process model, noise and measurement model."""
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    dt = float(np.median(np.diff(lg.t_s[:1000])))
    q = settings.accel_std_mm_s2**2
    qa = np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]) * q

    def fx(x, dt):
        return np.array([x[0] + dt * x[2], x[1] + dt * x[3], x[2], x[3]])

    hj = fast_model(model)

    def hx(x):
        return hj(x[0], x[1])[0].copy()

    pts = MerweScaledSigmaPoints(
        4, alpha=settings.ukf_alpha, beta=settings.ukf_beta, kappa=settings.ukf_kappa
    )
    f = UnscentedKalmanFilter(dim_x=4, dim_z=len(model.channels), dt=dt, fx=fx, hx=hx, points=pts)
    f.x = np.array([lg.reference["x_mm"][0], lg.reference["y_mm"][0], 0.0, 0.0])
    f.P = np.diag([0.01, 0.01, 1e4, 1e4])
    f.R = np.diag(np.asarray(model.noise_v) ** 2)
    f.Q = np.zeros((4, 4))
    for a, b in ((0, 2), (1, 3)):
        f.Q[np.ix_([a, b], [a, b])] = qa
    out = np.empty((n, 2))
    for i in range(n):
        f.predict()
        f.update(lg.readings_v[i])
        out[i] = f.x[:2]
    return out


def bench_model(label, lg, model, n_mag, n_peer, rows, peers=True):
    settings = SolverSettings()
    bound = 1e3 * rms_bound(crlb_std(model, lg.reference["x_mm"][:n_mag], lg.reference["y_mm"][:n_mag]))
    sub = lg.slice(slice(0, n_mag))
    res = {}
    for solver in ("nls", "glsdc", "ekf", "ukf"):
        try:
            estimate_log(lg.slice(slice(0, 2000)), model, solver, settings)  # JIT warm-up
        except Exception as exc:  # a solver not built yet
            print(f"  {solver}: skipped ({type(exc).__name__}: {exc})", file=sys.stderr)
            continue
        el, tr = _timed(lambda s=solver: estimate_log(sub, model, s, settings))
        res[solver] = (n_mag / el, _rmse(tr["x_mm"], tr["y_mm"], lg), tr)
    rows.append((label, "CRLB (rms)", "", "", f"{bound[0]:.2f} / {bound[1]:.2f}", ""))
    if not peers:
        for solver, (rate, rmse, _) in res.items():
            rows.append((label, solver, f"{rate:,.0f}", "", f"{rmse[0]:.2f} / {rmse[1]:.2f}", ""))
        return
    # the peers get the same best-of-3 as magpipe (their short runs are the noisiest)
    el, ls = _timed(lambda: scipy_least_squares(lg, model, n_peer))
    ls_rate = n_peer / el
    el, fp = _timed(lambda: filterpy_ukf(lg, model, n_peer, settings))
    fp_rate = n_peer / el
    ls_rmse = _rmse(ls[:, 0], ls[:, 1], lg, n_peer)
    fp_rmse = _rmse(fp[:, 0], fp[:, 1], lg, n_peer)
    for solver, (rate, rmse, tr) in res.items():
        if solver in ("nls", "glsdc"):
            peer, prate, prmse = "scipy least_squares", ls_rate, ls_rmse
        else:
            peer, prate, prmse = "FilterPy UKF", fp_rate, fp_rmse
        # accuracy on the same samples as the peer
        same = _rmse(tr["x_mm"], tr["y_mm"], lg, n_peer)
        rows.append(
            (
                label,
                solver,
                f"{rate:,.0f}",
                f"{peer} {prate:,.0f}",
                f"{rmse[0]:.2f} / {rmse[1]:.2f}",
                f"{rate / prate:,.0f}x  (rmse on peer's {n_peer}: {same[0]:.2f} vs {prmse[0]:.2f} um)",
            )
        )


def bench_memory(tmp):
    """Peak RSS of streaming a 50-million-sample log through nls (separate process)."""
    import subprocess

    log = Path(tmp) / "big.parquet"
    t0 = time.process_time()
    simulate(
        "kawato3", log, trajectory="zigzag", duration_s=5000, rate_hz=10_000, seed=9, batch_samples=1_000_000
    )
    print(
        f"  wrote 50M-sample log in {time.process_time() - t0:.0f} s ({log.stat().st_size / 1e9:.2f} GB)",
        file=sys.stderr,
    )
    model = Path(tmp) / "m.json"
    fitlog = Path(tmp) / "big_fit.parquet"
    simulate("kawato3", fitlog, trajectory="raster", duration_s=60, rate_hz=2000, seed=1)
    fit_log(fitlog, "separable", (1, 5)).model.save(model)
    # the child's own peak: VmHWM starts afresh at exec (ru_maxrss would carry the parent's)
    code = (
        "import re, magpipe.estimate as e; "
        f"r = e.estimate({str(log)!r}, {str(model)!r}, {str(Path(tmp) / 't.parquet')!r}, 'nls'); "
        "hwm = re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1); "
        "print(r.samples, r.samples_per_s, hwm)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    n, rate, rss_kb = out.stdout.split()
    return int(n), float(rate), int(rss_kb) / 1024


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    ap.add_argument("--big", action="store_true", help="also the 50M-sample memory check")
    ap.add_argument("--big-only", action="store_true", help="only the 50M-sample memory check")
    ap.add_argument(
        "--kernels-only",
        action="store_true",
        help="magpipe's in-process rates only (no peers): for a refactor's before/after",
    )
    args = ap.parse_args()
    if args.big_only:
        with tempfile.TemporaryDirectory() as tmp:
            n, rate, rss = bench_memory(tmp)
        print(f"streaming {n:,} samples through nls: {rate:,.0f} samples/s, peak RSS {rss:.0f} MB")
        return
    n_mag, n_peer = (20_000, 300) if args.quick else (200_000, 2_000)
    print(
        f"magpipe benchmark on {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, Python {platform.python_version()}",
        file=sys.stderr,
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        fitlog = Path(tmp) / "fit.parquet"
        simulate("kawato3", fitlog, trajectory="raster", duration_s=60, rate_hz=2000, seed=1)
        runlog = Path(tmp) / "run.parquet"
        simulate("kawato3", runlog, trajectory="zigzag", duration_s=n_mag / 10_000, rate_hz=10_000, seed=2)
        lg = read_log(runlog)
        sep = fit_log(fitlog, "separable", (1, 5)).model
        bench_model(
            "kawato3, separable h=1,5 (9 terms/ch)", lg, sep, n_mag, n_peer, rows, not args.kernels_only
        )
        fitlog_f = Path(tmp) / "fit_full.parquet"
        simulate(
            "kawato3",
            fitlog_f,
            trajectory="raster",
            duration_s=60,
            rate_hz=2000,
            seed=3,
            basis="full",
            harmonics=(1, 3, 5, 7, 9),
        )
        runlog_f = Path(tmp) / "run_full.parquet"
        simulate(
            "kawato3",
            runlog_f,
            trajectory="zigzag",
            duration_s=n_mag / 10 / 10_000,
            rate_hz=10_000,
            seed=4,
            basis="full",
            harmonics=(1, 3, 5, 7, 9),
        )
        full = fit_log(fitlog_f, "full", (1, 3, 5, 7, 9)).model
        bench_model(
            "kawato3, full h=1..9 (121 terms/ch)",
            read_log(runlog_f),
            full,
            n_mag // 10,
            n_peer // 2,
            rows,
            not args.kernels_only,
        )
        mem = bench_memory(tmp) if args.big else None
    head = ("model", "solver", "samples/s", "peer samples/s", "RMSE x / y um", "ratio")
    widths = [max(len(str(r[i])) for r in rows + [head]) for i in range(len(head))]
    for r in [head, *rows]:
        print("  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)))
    if mem:
        print(f"streaming {mem[0]:,} samples through nls: {mem[1]:,.0f} samples/s, peak RSS {mem[2]:.0f} MB")
    print(f"(peak RSS of this benchmark: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB)")


if __name__ == "__main__":
    main()
