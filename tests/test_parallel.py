"""estimate --jobs: pieces solved on threads and stitched at the seams, against the run in order."""

from pathlib import Path

import numpy as np
import pytest

from magpipe import parallel
from magpipe.io.log import read_log, write_log
from magpipe.io.table import read_columns
from magpipe.simulate import simulate

SD = Path(__file__).resolve().parent.parent / "sample_data"
COLS = ["x_mm", "y_mm", "theta_rad", "valid", "flags", "periods_x", "periods_y"]


@pytest.fixture
def small_pieces(monkeypatch):
    """Pieces of a few hundred rows, so that a test log has several seams a batch."""
    monkeypatch.setattr(parallel, "MIN_PIECE_ROWS", 300)


def _estimate(cli, log, model, out, *args):
    res = cli("estimate", log, "--model", model, "-q", *args, "-o", out)
    assert res.exit_code == 0, res.output
    cols, meta = read_columns(out, COLS)
    cols["pieces"] = meta["stats"].get("pieces")
    return cols


def _same(seq, par, tol_mm, worst_mm):
    """The same samples valid and flags, poses within ``tol_mm``; a check at its
    margin may decide the other way from another warm start (a re-acquisition, 0.1 % of
    rows at most), and those poses lie within ``worst_mm``."""
    differ = (seq["flags"] != par["flags"]) | (seq["valid"] != par["valid"])
    assert differ.mean() <= 1e-3
    ok = seq["valid"].astype(bool) & par["valid"].astype(bool)
    for c in ("x_mm", "y_mm"):  # (periods follow: a pose may lie a nanometre from a boundary)
        d = np.abs(seq[c] - par[c])
        assert d[ok & ~differ].max() <= tol_mm
        assert d[ok].max() <= worst_mm


@pytest.mark.parametrize("solver", ["nls", "glsdc", "ekf", "ukf"])
def test_pieces_give_the_run_in_order(cli, solver, model_path, tmp_path, small_pieces):
    # 8000 rows in batches of 2500 (and 500), three pieces a batch: 6 seams, each between frames
    # a whole number of pitches apart (a fresh piece acquires near the layout's zero)
    log = tmp_path / "z.parquet"
    simulate("kawato3", log, trajectory="zigzag", duration_s=10, rate_hz=800, seed=3)
    args = ["--solver", solver, "--batch-rows", 2500]
    seq = _estimate(cli, log, model_path, tmp_path / "s.parquet", *args, "--jobs", 1)
    par = _estimate(cli, log, model_path, tmp_path / "p.parquet", *args, "--jobs", 3)
    assert np.abs(seq["x_mm"]).max() > 60  # the run leaves the first pitch: the seams must count
    assert seq["pieces"] is None and par["pieces"] == {"jobs": 3, "seams": 6, "solved_in_order": 0}
    # nls converges to its tolerance from any warm start; GLSDC leans on its own; a filter
    # started afresh on the overlap has forgotten its start by the seam (its bandwidth at the
    # default process noise is a few samples)
    _same(seq, par, {"nls": 2e-3, "glsdc": 2e-2}.get(solver, 1e-4), 0.05)
    lg = read_log(log)
    e = np.hypot(par["x_mm"] - lg.reference["x_mm"], par["y_mm"] - lg.reference["y_mm"])
    assert e.max() < 0.2


@pytest.mark.parametrize("solver", ["nls", "ukf"])
def test_pieces_on_the_crossed_matrix_keep_the_twin(cli, tmp_path, small_pieces, solver):
    # look-alike twins 36 mm apart: each fresh piece may acquire either; the seam folds it
    lg = read_log(SD / "crossed_raster.parquet")
    write_log(tmp_path / "fit.parquet", lg.slice(slice(0, None, 3)))
    model = tmp_path / "m.json"
    res = cli("fit", tmp_path / "fit.parquet", "--terms", "full", "--harmonics", "1,3,5,7,9", "-o", model)
    assert res.exit_code == 0, res.output
    log = SD / "crossed_circle.parquet"
    args = ["--dof", 3, "--batch-rows", 1000, "--solver", solver]
    seq = _estimate(cli, log, model, tmp_path / "s.parquet", *args, "--jobs", 1)
    par = _estimate(cli, log, model, tmp_path / "p.parquet", *args, "--jobs", 2)
    # the Fourier model alone leaves ~0.1 mm here and a loose heading: a fresh piece may
    # settle on another of the nearby minima, and such a seam is solved again in order
    _same(seq, par, 0.01, 0.05)
    assert 0 < par["pieces"]["solved_in_order"] < par["pieces"]["seams"]
    ref = read_log(log).reference
    e = np.hypot(par["x_mm"] - ref["x_mm"], par["y_mm"] - ref["y_mm"])
    assert e[par["valid"].astype(bool)].max() < 1.0  # no twin (36 mm) anywhere


@pytest.mark.parametrize("solver", ["nls", "ukf"])
def test_a_seam_in_a_blackout_is_solved_from_the_last_pose(cli, model_path, tmp_path, small_pieces, solver):
    # nothing read across the second piece's overlap: no lattice vector from the seam, so
    # the piece is solved again from the first one's last pose (18 mm before, inside a leg)
    log = tmp_path / "z.parquet"
    simulate("kawato3", log, trajectory="zigzag", duration_s=4, rate_hz=800, seed=5)
    lg = read_log(log)
    seam = int(np.linspace(0, len(lg), 4)[1])  # three pieces of one batch
    lg.readings_v[seam - 66 : seam + 4] = np.nan
    write_log(log, lg)
    seq = _estimate(cli, log, model_path, tmp_path / "s.parquet", "--solver", solver, "--jobs", 1)
    par = _estimate(cli, log, model_path, tmp_path / "p.parquet", "--solver", solver, "--jobs", 3)
    assert par["pieces"]["solved_in_order"] >= 1
    ok = seq["valid"].astype(bool) & par["valid"].astype(bool)
    assert ok[seam + 40 :].mean() > 0.99
    assert np.abs(seq["x_mm"] - par["x_mm"])[ok].max() < 0.05  # the same pitch
    e = np.hypot(par["x_mm"] - lg.reference["x_mm"], par["y_mm"] - lg.reference["y_mm"])
    assert e[par["valid"].astype(bool)].max() < 0.2
