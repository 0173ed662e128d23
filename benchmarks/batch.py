"""`magpipe batch` with 1 and 2 dask workers on the same 4 logs: wall time and the ratio.

    make bench-batch                 # (also part of make bench)
    python benchmarks/batch.py --repeat 5 --duration 10

Four circle logs of ``--duration`` s at 800 Hz (kawato3, 1 mV noise, +-5 deg rotation,
so dof 3), each estimated with nls and reported against its truth.  Two figures for each
number of workers, each the best of ``--repeat`` (the two worker counts alternate, so
both see the same load on a shared machine):

- cold: the whole ``magpipe batch --workers N --force`` command, as a user runs it: the
  CLI's start, the LocalCluster's processes, each worker's first import of magpipe and
  load of numba's cached kernels, the runs, the cluster's shutdown;
- warm: ``magpipe.batch.batch(scheduler=..., force=True)`` on a running cluster
  (`dask scheduler` + `dask worker --nworkers N --nthreads 1` on 127.0.0.1) whose
  workers have done a batch before, as a long-running cluster's are: the runs and the
  engine's own overhead only.

Wall time, not CPU time: the point is what parallel workers save.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from magpipe.batch import batch  # noqa: E402
from magpipe.fit import fit_log  # noqa: E402
from magpipe.simulate import simulate  # noqa: E402

LOGS = 4


def make_data(d, duration_s):
    simulate("kawato3", d / "fit.parquet", trajectory="zigzag", duration_s=10.0, rate_hz=800, seed=71)
    fit_log(d / "fit.parquet", "separable", (1, 5)).model.save(d / "model.json")
    lines = ["label,log,model,reference,solver,dof"]
    for i in range(LOGS):
        log = d / f"circle{i}.parquet"
        simulate("kawato3", log, trajectory="circle", duration_s=duration_s, rate_hz=800, seed=80 + i)
        lines.append(f"run{i},{log.name},model.json,{log.name},nls,3")
    (d / "manifest.csv").write_text("\n".join(lines) + "\n")
    return d / "manifest.csv"


def magpipe_cmd():
    exe = shutil.which("magpipe", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "magpipe"]


def cold(manifest, out, workers):
    cmd = [*magpipe_cmd(), "batch", str(manifest), "-o", str(out), "--workers", str(workers), "--force"]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"magpipe batch failed:\n{res.stderr}")
    return wall


class Cluster:
    """`dask scheduler` and `dask worker --nworkers N` as subprocesses on 127.0.0.1."""

    def __init__(self, workers, tmp):
        dask = shutil.which("dask", path=str(Path(sys.executable).parent)) or "dask"
        sched_file = Path(tmp) / f"scheduler{workers}.json"
        self.procs = []
        quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
        self.procs.append(
            subprocess.Popen(
                [dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard"]
                + ["--scheduler-file", str(sched_file)],
                **quiet,
            )
        )
        deadline = time.monotonic() + 60
        while not sched_file.exists():
            if time.monotonic() > deadline:
                self.close()
                raise SystemExit("the dask scheduler did not start within 60 s")
            time.sleep(0.1)
        time.sleep(0.2)
        self.address = json.loads(sched_file.read_text())["address"]
        self.procs.append(
            subprocess.Popen(
                [dask, "worker", self.address, "--host", "127.0.0.1", "--no-dashboard"]
                + ["--nworkers", str(workers), "--nthreads", "1"],
                **quiet,
            )
        )
        from distributed import Client

        with Client(self.address, timeout="30s") as c:
            c.wait_for_workers(workers, timeout=120)

    def close(self):
        for p in reversed(self.procs):  # the worker first: it leaves while its scheduler is there
            p.terminate()
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)


def warm(manifest, out, address):
    t0 = time.perf_counter()
    batch(manifest, out, scheduler=address, force=True)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="timed batches per figure (best taken)")
    ap.add_argument("--duration", type=float, default=10.0, help="length of each log, s")
    ap.add_argument("--dir", default=None, help="work folder (default: a temporary one)")
    args = ap.parse_args()
    tmp = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="magpipe-bench-batch-"))
    tmp.mkdir(parents=True, exist_ok=True)
    manifest = make_data(tmp, args.duration)
    print(f"{LOGS} logs of {args.duration:g} s at 800 Hz, nls dof 3 + report; {os.cpu_count()} cores")

    times = {("cold", 1): [], ("cold", 2): [], ("warm", 1): [], ("warm", 2): []}
    cold(manifest, tmp / "out-cold", 1)  # numba's cache written, files in the page cache
    for _ in range(args.repeat):
        for n in (1, 2):
            times["cold", n].append(cold(manifest, tmp / f"out-cold{n}", n))

    clusters = {n: Cluster(n, tmp) for n in (1, 2)}
    try:
        for n, c in clusters.items():
            warm(manifest, tmp / f"out-warm{n}", c.address)  # the workers' first imports
        for _ in range(args.repeat):
            for n, c in clusters.items():
                times["warm", n].append(warm(manifest, tmp / f"out-warm{n}", c.address))
    finally:
        for c in clusters.values():
            c.close()

    print(f"{'':<6} {'1 worker [s]':>13} {'2 workers [s]':>14} {'ratio':>6}   (best of {args.repeat})")
    for kind in ("cold", "warm"):
        one, two = min(times[kind, 1]), min(times[kind, 2])
        print(f"{kind:<6} {one:>13.2f} {two:>14.2f} {two / one:>6.2f}")
        print(
            f"       all: 1 worker {', '.join(f'{t:.2f}' for t in times[kind, 1])}; "
            f"2 workers {', '.join(f'{t:.2f}' for t in times[kind, 2])}"
        )
    if not args.dir:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
