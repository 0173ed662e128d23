"""Issue 13's acceptance runs through the CLI: field maps and the 2D table on the physical
Halbach matrix, both patterns, against the Cramer-Rao bound.

    python benchmarks/calibration.py [--work DIR] [--patterns crossed,superposed]
        [--solvers nls,glsdc,ekf,ukf] [--jobs 2]

What it simulates (kawato3, 2.5 mm gap, 1 mV noise; magnets 1 % / 1 deg / 0.05 mm, seed 7;
a head at +-20 mV, +-2 % gains, +-0.1 mm, axes 1 deg off in and out of plane, uniform,
sensor seed 3), for each pattern:

- ``raster``: the named calibration raster, 300 Hz, 150 s; ``fit --terms full --harmonics
  1,2,3,4,5,7,9 --gap-mm 2.5`` gives the plain model;
- ``zz0`` / ``zz5``: 60 passes 1 mm apart over one pitch plus 5 mm at 300 Hz, 1 s a pass,
  the heading 0 or 5 deg sin(2 pi t / 7.3 s); ``zz5d`` as zz5 with passes 0.5 mm apart
  (what ``calibrate`` advises for zz5's holes); ``calibrate --kind field`` at its defaults;
- held-out runs: ``steps`` (the named profile, theta = 0) for the zz0 maps; ``steps5``
  (2.5 / 2 mm steps from (21, 20) mm, standstill, then 10 um steps, theta = 0) and
  ``circle5`` (radius 1.5 mm about (26.9, 28) mm, two turns, +-3 deg) for the zz5 and zz5d
  maps;
  ``leave`` (from (25, 25) mm to 90 mm beyond the zz0 maps);
- the 2D table from the zz0 maps (``calibrate --surface maps``, 0.25 mm cells) applied to
  the nls fix of ``steps``.

Every estimate starts from a hint at the true start (which pitch and twin is the solvers'
matter, tested elsewhere); ``report --noise-mv 1`` gives the figures inside the maps, with
the max an estimator at the bound would show over the same samples (median and p95 of
``max_at_bound``): a max target below the median is missed more often than not by any
solver that fixes each sample on its own, and the table says so ("noise floor") where the
RMSE target is met and the max is within the p95.  The
logs and outputs stay in ``--work`` (default ``benchmarks/.calibration``): a second run
reuses what exists, so delete it after changing the code under test.  Takes ~10 min on
two cores from nothing.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

RATE = 300.0
GAP_MM = 2.5  # --gap-mm
ARRAY = (
    "--field halbach --remanence-spread 0.01 --direction-error-deg 1 "
    "--magnet-pos-error-mm 0.05 --magnet-seed 7"
).split()
HEAD = (
    "--noise-mv 1 --offset-mv 20 --gain-error 0.02 --sensor-pos-error-mm 0.1 --axis-error-deg 1 "
    "--tilt-deg 1 --uniform-errors --sensor-seed 3"
).split()
SEEDS = {
    "raster": 21,
    "zz0": 22,
    "zz5": 23,
    "zz5d": 28,
    "steps": 24,
    "steps5": 25,
    "circle5": 26,
    "leave": 27,
}

# (maps, held-out run, dof, target rmse / bound, target max um) of the "done when"
CASES = [
    ("zz0", "steps", 2, 1.5, 10.0),
    ("zz5", "steps5", 3, 1.5, 15.0),
    ("zz5", "circle5", 3, 1.5, 15.0),
    ("zz5d", "steps5", 3, 1.5, 15.0),
    ("zz5d", "circle5", 3, 1.5, 15.0),
]


def _mp(*args, log=None):
    cmd = [sys.executable, "-m", "magpipe", *map(str, args)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"failed ({r.returncode}): {' '.join(cmd)}\n{r.stderr}")
    if log is not None:
        Path(log).write_text(r.stderr)
    return r.stderr


def _csv(path, t, x, y, th):
    pd.DataFrame({"t_s": t, "x_mm": x, "y_mm": y, "theta_rad": th}).to_csv(path, index=False)


def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def trajectory(name, path):
    """Write the CSV of a run that is not a named profile; return its start (x, y) mm."""
    if name in ("zz0", "zz5", "zz5d"):
        # zz5d: the advice calibrate gives for zz5's holes, passes 0.5 mm apart (120 s)
        apart = 0.5 if name == "zz5d" else 1.0
        t = np.arange(0.0, 60.0 / apart, 1 / RATE)
        line, frac = np.floor(t), t - np.floor(t)
        turn = 0.0 if name == "zz0" else 5.0
        x = -3 + 55.8 * np.where(line % 2 == 0, frac, 1 - frac)
        _csv(path, t, x, -3 + apart * (line + frac), np.deg2rad(turn) * np.sin(2 * np.pi * t / 7.3))
    elif name == "steps5":
        t = np.arange(0.0, 20.0, 1 / RATE)
        k = np.minimum((t / 2).astype(int), 9)
        frac = t / 2 - k
        big = np.minimum(k, 5) + _smooth((frac - 0.1) / 0.1) * (k < 5)
        small = 0.010 * np.maximum(k - 5, 0)
        _csv(path, t, 21 + 2.5 * big + small, 20 + 2.0 * big, np.zeros_like(t))
    elif name == "circle5":
        t = np.arange(0.0, 20.0, 1 / RATE)
        w = 2 * np.pi * 2 / 20.0
        _csv(
            path,
            t,
            26.9 + 1.5 * np.cos(w * t),
            28 + 1.5 * np.sin(w * t),
            np.deg2rad(3.0) * np.sin(0.5 * w * t),
        )
    elif name == "leave":
        t = np.arange(0.0, 20.0, 1 / RATE)
        _csv(path, t, 25 + 120 * _smooth(t / 20.0), np.full_like(t, 25.0), np.zeros_like(t))
    else:
        return None
    d = pd.read_csv(path, nrows=1)
    return float(d.x_mm[0]), float(d.y_mm[0])


def simulate(work, pattern, name):
    out = work / f"{name}.parquet"
    if not out.exists():
        if name in ("raster", "steps"):
            traj = [name, "--rate", RATE, "--duration", 150 if name == "raster" else 20]
        else:
            trajectory(name, work / f"{name}.csv")
            traj = [work / f"{name}.csv"]
        _mp(
            "simulate",
            "--trajectory",
            *traj,
            "--pattern",
            pattern,
            *ARRAY,
            "--gap-mm",
            GAP_MM,
            *HEAD,
            "--seed",
            SEEDS[name],
            "-o",
            out,
        )
    return out


def _start(log):
    d = pd.read_parquet(log, columns=["x_mm", "y_mm"])
    return float(d.x_mm.iloc[0]), float(d.y_mm.iloc[0])


def estimate(work, log, model, solver, dof, out):
    if not out.exists():
        x0, y0 = _start(log)
        _mp(
            "estimate",
            log,
            "--model",
            model,
            "--solver",
            solver,
            "--dof",
            dof,
            "-q",
            "--start-x-mm",
            x0,
            "--start-y-mm",
            y0,
            "-o",
            out,
        )
    return out


def report(work, traj, log, name):
    js = work / f"{name}.json"
    if not js.exists():
        _mp(
            "report",
            traj,
            "--reference",
            log,
            "--noise-mv",
            1,
            "-o",
            work / f"{name}_report.parquet",
            "--json",
            js,
        )
    return json.loads(js.read_text())["runs"][0]


def _axes(run):
    acc = run["accuracy"]
    inside = acc.get("inside_maps")
    blk = inside if inside is not None else acc
    share = inside.get("share", None) if inside is not None else 1.0
    return blk, share


def prepare(work, pattern, pool):
    """Logs, the plain model and both maps of one pattern."""
    logs = dict(zip(SEEDS, pool.map(lambda n: simulate(work, pattern, n), SEEDS), strict=True))
    model = work / "model.json"
    if not model.exists():
        _mp(
            "fit",
            logs["raster"],
            "--terms",
            "full",
            "--harmonics",
            "1,2,3,4,5,7,9",
            "--gap-mm",
            GAP_MM,
            "-o",
            model,
        )

    def maps(z):
        out = work / f"maps_{z}.json"
        if not out.exists():
            _mp(
                "calibrate",
                "--reference",
                logs[z],
                "--kind",
                "field",
                "--model",
                model,
                "-o",
                out,
                log=work / f"calibrate_{z}.txt",
            )
        return out

    zigzags = ("zz0", "zz5", "zz5d")
    return logs, model, dict(zip(zigzags, pool.map(maps, zigzags), strict=True))


def run_pattern(work, pattern, solvers, pool):
    work.mkdir(parents=True, exist_ok=True)
    logs, model, maps = prepare(work, pattern, pool)
    rows = []
    jobs = [(z, run, dof, s, tr, tm) for z, run, dof, tr, tm in CASES for s in solvers]

    def one(job):
        z, run, dof, s, tr, tm = job
        tj = estimate(work, logs[run], maps[z], s, dof, work / f"{run}_{z}_{s}.parquet")
        r = report(work, tj, logs[run], f"{run}_{z}_{s}")
        blk, share = _axes(r)
        ratio = [blk[a]["efficiency"] for a in "xy"]
        mx = [blk[a]["max"] for a in "xy"]
        sig = [blk[a].get("max_sigmas") for a in "xy"]
        floor = [blk[a].get("max_at_bound") for a in "xy"]
        floor95 = [blk[a].get("max_at_bound_p95") for a in "xy"]
        ok = max(ratio) <= tr and max(mx) <= tm
        # over a max target no solver reaches: an estimator at the bound would show more
        # than the target more often than not (its median max above it), and this max is
        # within the 95th percentile of that estimator's
        at_floor = (
            not ok
            and max(ratio) <= tr
            and all(m <= max(tm, f) for m, f in zip(mx, floor95, strict=True))
            and max(floor) > tm
        )
        return dict(
            pattern=pattern,
            maps=z,
            run=run,
            solver=s,
            valid=r["valid_share"],
            inside=share,
            rmse=[blk[a]["rmse"] for a in "xy"],
            ratio=ratio,
            max=mx,
            max_sigmas=sig,
            floor=floor,
            floor95=floor95,
            target=f"<= {tr}x, max <= {tm:g} um",
            ok=ok,
            at_floor=at_floor,
        )

    rows += list(pool.map(one, jobs))

    # a run leaving the maps: flagged outside, no valid sample more than 0.5 mm off
    for s in solvers:
        tj = estimate(work, logs["leave"], maps["zz0"], s, 2, work / f"leave_{s}.parquet")
        r = report(work, tj, logs["leave"], f"leave_{s}")
        mx = max(r["accuracy"][a]["max"] for a in "xy")
        rows.append(
            dict(
                pattern=pattern,
                maps="zz0",
                run="leave",
                solver=s,
                valid=r["valid_share"],
                max=[mx],
                target="every valid sample <= 500 um",
                ok=mx <= 500,
            )
        )

    # the 2D table from the zz0 maps on the plain model's nls fix of the steps run
    table = work / "table.parquet"
    if not table.exists():
        _mp(
            "calibrate",
            "--surface",
            "maps",
            "--maps",
            maps["zz0"],
            "--model",
            model,
            "--cell-mm",
            0.25,
            "-o",
            table,
        )
    plain = estimate(work, logs["steps"], model, "nls", 2, work / "steps_plain_nls.parquet")
    cal = work / "steps_table_nls.parquet"
    if not cal.exists():
        _mp("apply-cal", plain, "--caltable", table, "-o", cal)
    for name, tj in (("steps_plain_nls", plain), ("steps_table_nls", cal)):
        r = report(work, tj, logs["steps"], name)
        rm = [r["accuracy"][a]["rmse"] for a in "xy"]
        rows.append(
            dict(
                pattern=pattern,
                maps="table" if "table" in name else "none",
                run="steps",
                solver="nls",
                valid=r["valid_share"],
                rmse=rm,
                ratio=[r["accuracy"][a]["efficiency"] for a in "xy"],
                target="rmse <= 10 um" if "table" in name else "",
                ok=max(rm) <= 10 if "table" in name else None,
            )
        )
    return rows


def _fmt(v, f="{:.2f}"):
    if v is None:
        return "-"
    if isinstance(v, list):
        return " / ".join(_fmt(u, f) for u in v)
    return f.format(v)


def main(argv=None):
    global GAP_MM
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path(__file__).parent / ".calibration")
    ap.add_argument("--patterns", default="crossed,superposed")
    ap.add_argument("--solvers", default="nls,glsdc,ekf,ukf")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument(
        "--gap-mm", type=float, default=GAP_MM, help="the array's gap (work in a folder of its own)"
    )
    a = ap.parse_args(argv)
    GAP_MM = a.gap_mm
    rows = []
    with ThreadPoolExecutor(a.jobs) as pool:
        for p in a.patterns.split(","):
            work = a.work if a.gap_mm == 2.5 else a.work / f"gap{a.gap_mm:g}"
            rows += run_pattern(work / p, p, a.solvers.split(","), pool)
    (work / "results.json").write_text(json.dumps(rows, indent=1))
    head = (
        "pattern",
        "maps",
        "run",
        "solver",
        "inside",
        "RMSE x / y (um)",
        "/ bound",
        "max (um)",
        "max / own bound",
        "max at bound, median",
        "p95",
    )
    print("| " + " | ".join(head) + " | target | |")
    print("| --- " * (len(head) + 2) + "|")
    for r in rows:
        ok = {True: "ok", False: "OVER", None: ""}[r["ok"]]
        ok = "noise floor" if r.get("at_floor") else ok
        print(
            f"| {r['pattern']} | {r['maps']} | {r['run']} | {r['solver']} "
            f"| {_fmt(r.get('inside'), '{:.0%}')} "
            f"| {_fmt(r.get('rmse'))} | {_fmt(r.get('ratio'))} | {_fmt(r.get('max'), '{:.1f}')} "
            f"| {_fmt(r.get('max_sigmas'), '{:.1f}')} | {_fmt(r.get('floor'), '{:.1f}')} "
            f"| {_fmt(r.get('floor95'), '{:.1f}')} | {r['target']} | {ok} |"
        )
    met = sum(r["ok"] is True for r in rows)
    print(f"\n{met} of {sum(r['ok'] is not None for r in rows)} targets met")
    n_floor = sum(bool(r.get("at_floor")) for r in rows)
    print(
        f"{n_floor} more over a max target the noise puts out of reach: RMSE on target, the"
        " target below the median max at the bound, this max within its p95"
    )


if __name__ == "__main__":
    main()
