"""Whole-process figures of ``magpipe estimate`` against the floors a user's machine sets.

    make bench                            # part of it
    python benchmarks/process.py          # 1M samples (a few minutes on 2 cores)
    python benchmarks/process.py --quick  # 100k samples, a smoke run

What a Makefile over many logs sees is the whole process: interpreter start, imports,
loading the compiled kernels, reading, solving, writing.  Each figure is the wall time of a
fresh ``magpipe`` process (the median of several runs) and its peak RSS, set beside two
floors measured in the same run, in turns with what they floor (floor, run, floor, run...):

- start-up: ``python -c "import numpy, pandas, pyarrow.parquet"``;
- I/O: a process that reads the log with pyarrow and writes a 14-column Parquet table of
  the same rows (what ``estimate`` must do whatever it solves).

Beside each ``--jobs`` speed-up stands its ceiling: the run in order's wall time over the
start (a 100-sample run's wall time, serial whatever the jobs) plus the rest of its CPU time
shared by every core (the run in order already reads and writes on threads while it solves,
so the cores are not idle in it).

The targets are issue 16's; a ratio above its target is marked ``over``.  The model is the
121-term one (full basis, harmonics 1,3,5,7,9) on kawato3's three two-axis sensors.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from magpipe.fit import fit_log  # noqa: E402
from magpipe.simulate import simulate  # noqa: E402

MAGPIPE = [sys.executable, "-m", "magpipe"]
H = (1, 3, 5, 7, 9)

# the floor of reading a log and writing a trajectory-sized table of the same rows
IO_FLOOR = """
import sys, numpy as np, pyarrow as pa, pyarrow.parquet as pq
src, dst = sys.argv[1], sys.argv[2]
f = pq.ParquetFile(src)
w = None
for b in f.iter_batches(batch_size=262144):
    n = b.num_rows
    cols = {c: b.column(c) for c in ("t_s",)}
    for i in range(13):
        cols[f"c{i}"] = pa.array(np.zeros(n))
    t = pa.table(cols)
    if w is None:
        w = pq.ParquetWriter(dst, t.schema)
    w.write_table(t)
w.close()
"""


def timed(cmd, repeat):
    """(median wall s, max peak RSS MB, median CPU s) of ``cmd`` run ``repeat`` times as a
    fresh process."""
    walls, rss, cpu = [], [], []
    for _ in range(repeat):
        out = subprocess.run(
            ["/usr/bin/time", "-f", "%e %M %U %S", *cmd], capture_output=True, text=True, env=_env()
        )
        if out.returncode not in (0, 3):  # 3: the valid-share gate, still a full run
            raise SystemExit(f"{' '.join(map(str, cmd))} failed:\n{out.stderr}")
        wall, kb, user, sys_ = out.stderr.strip().splitlines()[-1].split()
        walls.append(float(wall))
        rss.append(int(kb) / 1024)
        cpu.append(float(user) + float(sys_))
    return statistics.median(walls), max(rss), statistics.median(cpu)


def timed_turns(cmds, repeat):
    """:func:`timed` of several commands run in turns, ``repeat`` rounds: a ratio of two of
    them is measured over the same spell of the machine (whose speed drifts by tens of % over
    minutes on a shared host)."""
    runs = [[timed(c, 1) for c in cmds] for _ in range(repeat)]
    return [
        (
            statistics.median(r[i][0] for r in runs),
            max(r[i][1] for r in runs),
            statistics.median(r[i][2] for r in runs),
        )
        for i in range(len(cmds))
    ]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _estimate(log, model, out, solver, dof, *extra):
    return [
        *MAGPIPE, "estimate", str(log), "--model", str(model), "--solver", solver,
        "--dof", str(dof), *extra, "-o", str(out),
    ]  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="100k samples instead of 1M")
    ap.add_argument("--repeat", type=int, default=3, help="runs per figure (the median)")
    args = ap.parse_args()
    n = 100_000 if args.quick else 1_000_000
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        fitlog = tmp / "fit.parquet"
        sim = dict(basis="full", harmonics=H)
        simulate("kawato3", fitlog, trajectory="raster", duration_s=60, rate_hz=2000, seed=3, **sim)
        model = tmp / "model.json"
        fit_log(fitlog, "full", H).model.save(model)
        small = tmp / "small.parquet"
        simulate("kawato3", small, trajectory="standstill", duration_s=0.125, rate_hz=800, seed=5, **sim)
        big = tmp / "big.parquet"
        simulate("kawato3", big, trajectory="zigzag", duration_s=n / 10_000, rate_hz=10_000, seed=4, **sim)
        out = tmp / "t.parquet"
        for s in ("nls", "glsdc", "ekf", "ukf"):  # warm the kernel caches, untimed
            timed(_estimate(small, model, out, s, 3), 1)
            timed(_estimate(small, model, out, s, 2), 1)

        # every ratio from commands run in turns (the floor beside what it floors)
        starts = [
            [sys.executable, "-c", "import numpy, pandas, pyarrow.parquet"],
            [*MAGPIPE, "--help"],
            *(_estimate(small, model, out, s, 3) for s in ("nls", "ukf")),
        ]
        (imports, *_), (helps, *_), *small_runs = timed_turns(starts, 2 * args.repeat)
        rows.append(("magpipe --help", "", f"{helps:.2f}", "", f"{helps / imports:.2f}x imports", ""))
        starts_of = dict(zip(("nls", "ukf"), small_runs, strict=True))
        for s, (wall, rss, _) in starts_of.items():
            rows.append(
                (f"estimate 100 samples, {s}", "", f"{wall:.2f}", f"{rss:.0f}",
                 f"{wall / imports:.2f}x imports", _mark(wall / imports, 1.5))
            )  # fmt: skip
        io_script = tmp / "io_floor.py"
        io_script.write_text(IO_FLOOR)
        io_cmd = [sys.executable, str(io_script), str(big), str(out)]
        # the targets at the default --jobs (auto: both cores here, what a user's run does),
        # and each run in order (--jobs 1) beside it: the speed-up of the pieces
        targets = {("nls", 2): 2.5, ("ukf", 2): 3.0, ("nls", 3): 3.5, ("ukf", 3): 4.5}
        for (s, dof), target in targets.items():
            cmds = [
                io_cmd,
                _estimate(big, model, out, s, dof),
                _estimate(big, model, out, s, dof, "--jobs", "1"),
            ]
            (floor, floor_rss, _), (wall, rss, _), (seq, seq_rss, seq_cpu) = timed_turns(cmds, args.repeat)
            rows.append(
                (f"I/O floor, {n:,} rows", f"{n / floor:,.0f}", f"{floor:.2f}", f"{floor_rss:.0f}",
                 "1.00x", "")
            )  # fmt: skip
            rows.append(
                (f"estimate {n:,}, {s} dof {dof}", f"{n / wall:,.0f}", f"{wall:.2f}", f"{rss:.0f}",
                 f"{wall / floor:.2f}x floor", _mark(wall / floor, target))
            )  # fmt: skip
            speedup = seq / wall
            goal = f">= 1.6: {'ok' if speedup >= 1.6 else 'under'}" if s == "nls" else ""
            # at best: the start serial, then every core busy for the rest of the CPU time the
            # run in order took (its reading and writing threads already overlap its solving)
            start, _, start_cpu = starts_of[s]  # the same solver's 100-sample run
            bound = seq / (start + max(seq_cpu - start_cpu, 0.0) / (os.cpu_count() or 1))
            rows.append(
                ("  the same, --jobs 1", f"{n / seq:,.0f}", f"{seq:.2f}", f"{seq_rss:.0f}",
                 f"{speedup:.2f}x faster with {os.cpu_count()} jobs (at most {bound:.2f}x)", goal)
            )  # fmt: skip
            if s == "nls":  # the pieces' own speed-up: the solve of a log in memory, no I/O
                one, two = _in_process(big, model, s, dof, args.repeat)
                rows.append(
                    ("  in process (log in memory)", f"{n / two:,.0f}", f"{two:.2f}", "",
                     f"{one / two:.2f}x faster with {os.cpu_count()} jobs",
                     f">= 1.6: {'ok' if one / two >= 1.6 else 'under'}")
                )  # fmt: skip
    print(f"python -c 'import numpy, pandas, pyarrow.parquet': {imports:.2f} s (median)")
    head = ("run", "samples/s", "wall s", "peak MB", "ratio", "target")
    widths = [max(len(str(r[i])) for r in [*rows, head]) for i in range(len(head))]
    for r in [head, *rows]:
        print("  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)))


def _in_process(log, model, solver, dof, repeat):
    """Best wall time (s) of ``estimate_log`` on the log read into memory: 1 job, then all cores."""
    import time

    from magpipe.estimate import estimate_log
    from magpipe.io.log import read_log
    from magpipe.solvers.base import SolverSettings

    lg, st, cores = read_log(log), SolverSettings(dof=dof), os.cpu_count() or 1
    estimate_log(lg.slice(slice(0, 20_000)), model, solver, st, jobs=cores)  # warm
    best = {}
    for _ in range(repeat):
        for jobs in (1, cores):
            t0 = time.perf_counter()
            estimate_log(lg, model, solver, st, jobs=jobs)
            best[jobs == 1] = min(best.get(jobs == 1, float("inf")), time.perf_counter() - t0)
    return best[True], best[False]


def _mark(ratio, target):
    return f"<= {target:g}: {'ok' if ratio <= target else 'over'}"


if __name__ == "__main__":
    main()
