"""Where outputs go (issue 14): FIFOs, devices, symlinks, terminals, broken pipes, killed runs.

Every case runs the CLI on real files; the terminal is a real pty and the killed run a real
SIGKILL'd process.
"""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import threading

import pytest

from magpipe.atomic import sweep_stale
from magpipe.fit import fit_log
from magpipe.io.log import read_log
from magpipe.simulate import simulate

MAGPIPE = [sys.executable, "-m", "magpipe"]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A 1 s simulated log and its fitted model."""
    d = tmp_path_factory.mktemp("outputs")
    log = d / "z.parquet"
    simulate("kawato3", log, trajectory="zigzag", duration_s=1.0, rate_hz=800, seed=5)
    model = d / "m.json"
    fit_log(log, "separable", (1, 5)).model.save(model)
    return log, model


def test_fifo_is_written_through(small, tmp_path, cli):
    log, _ = small
    fifo = tmp_path / "out.fifo"
    os.mkfifo(fifo)
    got = bytearray()

    def read():
        with open(fifo, "rb") as fh:
            got.extend(fh.read())

    reader = threading.Thread(target=read)
    reader.start()
    r = cli("ingest", log, "--layout", "kawato3", "-o", fifo)
    reader.join()
    assert r.exit_code == 0, r.output
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)  # still a FIFO, not replaced by a file
    copy = tmp_path / "copy.parquet"
    copy.write_bytes(bytes(got))
    assert len(read_log(copy)) == 800
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy.parquet", "out.fifo"]


def test_char_device_stays_a_device(small, tmp_path, cli):
    log, model = small
    r = cli("estimate", log, "--model", model, "-o", os.devnull)
    assert r.exit_code == 0, r.output
    assert stat.S_ISCHR(os.stat(os.devnull).st_mode)


def test_symlink_target_replaced_and_link_kept(small, tmp_path, cli):
    log, model = small
    (tmp_path / "real").mkdir()
    target = tmp_path / "real" / "traj.parquet"
    target.write_bytes(b"old")
    os.chmod(target, 0o640)
    link = tmp_path / "traj.parquet"
    link.symlink_to(target)
    r = cli("estimate", log, "--model", model, "-o", link)
    assert r.exit_code == 0, r.output
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert len(read_log_or_traj(target)) == 800
    assert stat.S_IMODE(os.stat(target).st_mode) == 0o640  # the file's mode is kept
    assert sorted(p.name for p in (tmp_path / "real").iterdir()) == ["traj.parquet"]


def read_log_or_traj(path):
    import pyarrow.parquet as pq

    return pq.read_table(path)


def _on_pty(args):
    """Run the CLI with stdout on a fresh pty; return (exit code, stderr, bytes on the terminal)."""
    import pty

    master, slave = pty.openpty()
    got = bytearray()

    def drain():  # read while the command runs: a full pty buffer would block its writes
        try:
            while chunk := os.read(master, 1 << 16):
                got.extend(chunk)
        except OSError:  # EIO once the last writer has closed the slave side
            pass

    reader = threading.Thread(target=drain)
    reader.start()
    try:
        p = subprocess.run(MAGPIPE + [str(a) for a in args], stdout=slave, stderr=subprocess.PIPE, text=True)
    finally:
        os.close(slave)
        reader.join()
        os.close(master)
    return p.returncode, p.stderr, bytes(got)


def test_binary_to_a_terminal_is_refused(small, tmp_path, cli):
    log, model = small
    code, err, shown = _on_pty(["ingest", log, "--layout", "kawato3", "-o", "-"])
    assert code == 2, err
    assert err.startswith("Error: -: refusing to write binary PARQUET output to a terminal; redirect it")
    assert shown == b""
    traj = tmp_path / "t.parquet"
    assert cli("estimate", log, "--model", model, "-o", traj).exit_code == 0
    code, err, shown = _on_pty(["report", traj, "-o", tmp_path / "r.parquet", "--mcap", "-"])
    assert code == 2 and "binary MCAP output to a terminal" in err
    assert not (tmp_path / "r.parquet").exists()  # refused before any work
    # text to a terminal is fine
    code, err, shown = _on_pty(["fit", log, "-o", "-"])
    assert code == 0, err
    assert b'"format": "magpipe.model/1"' in shown


@pytest.mark.parametrize(
    "args",
    [
        ["ingest", "{log}", "--layout", "kawato3", "-o", "-"],
        ["fit", "{log}", "-o", "-"],
        ["estimate", "{log}", "--model", "{model}", "-o", "-"],
    ],
)
def test_broken_pipe_ends_quietly(small, args):
    log, model = small
    argv = MAGPIPE + [a.format(log=log, model=model) for a in args]
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # like `| head -c 0`: the reader is gone before the first byte
    with p.stderr:
        err = p.stderr.read().decode()
    assert p.wait() == 141, err  # 128 + SIGPIPE, as a Unix tool killed by it reports
    assert "Error" not in err and "Traceback" not in err and "Broken pipe" not in err


_WRITER = """
import sys, time
from magpipe.atomic import atomic_path
with atomic_path(sys.argv[1]) as tmp:
    tmp.write_bytes(b"partial")
    print(tmp, flush=True)
    time.sleep(600)
"""


def test_temp_file_of_a_killed_run_is_swept(small, tmp_path, cli):
    log, _ = small
    out = tmp_path / "log.parquet"
    p = subprocess.Popen([sys.executable, "-c", _WRITER, str(out)], stdout=subprocess.PIPE, text=True)
    with p.stdout:
        tmp = p.stdout.readline().strip()
    assert os.path.basename(tmp).startswith(f".magpipe-{p.pid}-")  # pid, host, random part
    # a live run's temp file is left alone
    assert sweep_stale(tmp_path) == [] and os.path.exists(tmp)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert os.path.exists(tmp)  # SIGKILL runs no cleanup
    r = cli("ingest", log, "--layout", "kawato3", "-o", out)
    assert r.exit_code == 0, r.output
    assert sorted(x.name for x in tmp_path.iterdir()) == ["log.parquet"]


def test_unwritable_output_folder_is_found_before_any_work(small, tmp_path, cli):
    log, model = small
    traj = tmp_path / "t.parquet"
    assert cli("estimate", log, "--model", model, "-o", traj).exit_code == 0
    r = cli(
        "report", traj, "-o", tmp_path / "r.parquet", "--mcap", tmp_path / "r.mcap", "--json", "nodir/s.json"
    )
    assert r.exit_code == 1
    assert r.stderr == "Error: nodir/s.json: output folder nodir does not exist\n"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["t.parquet"]
    r = cli("estimate", log, "--model", model, "-o", tmp_path / "no" / "t.parquet")
    assert r.exit_code == 1 and "output folder" in r.stderr


def test_columns_read_as_arrow_holds_them(tmp_path):
    """Bool (bit-packed), float32 and int columns come back as pyarrow's own conversion gives
    them, over batches that start mid-byte of the bit buffer."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    from magpipe.io.table import iter_batches

    rng = np.random.default_rng(4)
    n = 1003
    t = pa.table(
        {
            "ok": pa.array(rng.random(n) < 0.5),
            "f32": pa.array(rng.standard_normal(n).astype(np.float32)),
            "i16": pa.array(rng.integers(-300, 300, n).astype(np.int16)),
        }
    )
    pq.write_table(t, tmp_path / "t.parquet", row_group_size=250)
    pf = pq.ParquetFile(tmp_path / "t.parquet")
    parts = list(iter_batches(pf, ["ok", "f32", "i16"], tmp_path / "t.parquet", batch_rows=77))
    assert len(parts) > 10
    ok = np.concatenate([p["ok"] for p in parts])
    assert ok.dtype == bool and (ok == np.array(t["ok"].to_pylist())).all()
    f32 = np.concatenate([p["f32"] for p in parts])
    assert f32.dtype == np.float64 and (f32 == np.array(t["f32"].to_pylist(), np.float64)).all()
    assert (np.concatenate([p["i16"] for p in parts]) == np.array(t["i16"].to_pylist())).all()
