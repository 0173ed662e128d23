"""The per-heading form of a full-basis model (the 2-DOF UKF's readings) against the general
kernel, and a 2-DOF UKF on a full-basis field through the CLI against the truth."""

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from magpipe.cli import main
from magpipe.crlb import crlb_std, rms_bound
from magpipe.field.fixed_heading import heading_work, predict_points_heading
from magpipe.field.kernels import predict_points, workspace
from magpipe.field.model import FieldModel, load_model
from magpipe.io.log import read_log
from magpipe.layout import load_layout
from magpipe.simulate import default_truth_model


def _model(layout, harmonics, rng):
    """A full-basis model with channel offsets and unequal gains (as a field-map fit gives)."""
    m = default_truth_model(load_layout(layout), "full", harmonics, seed=5)
    n = len(m.channels)
    return FieldModel(**{**m.__dict__, "offset_v": rng.normal(0, 0.01, n), "gain": rng.uniform(0.9, 1.1, n)})


def _heading(model, poses, hw, ws=None):
    a = model.arrays()
    n_ch = len(model.channels)
    ws = workspace(a.sensor_xy.shape[0], a.hmax) if ws is None else ws
    h = np.empty((len(poses), n_ch))
    outside = np.ones(a.sensor_xy.shape[0], dtype=np.int64)
    predict_points_heading(np.ascontiguousarray(poses), len(poses), *a, h, np.zeros(n_ch), outside, ws, hw)
    assert not outside.any()
    return h


@pytest.mark.parametrize(
    "layout, harmonics",
    [("kawato3", (1, 3, 5, 7, 9)), ("kawato3", (1, 2, 5)), ("linear4", (1, 5))],
)
@pytest.mark.parametrize("theta", [0.0, 0.27])
def test_matches_the_general_kernel(layout, harmonics, theta, rng):
    # every (odd) harmonic, a set with gaps, z-axis sensors; headings zero and not
    m = _model(layout, harmonics, rng)
    n = 40
    poses = np.column_stack([rng.uniform(-120, 120, n), rng.uniform(-120, 120, n), np.full(n, theta)])
    poses[1::3, 1] = poses[0::3, 1][: len(poses[1::3])]  # points sharing Y share u
    ref, _ = m.predict(*poses.T)
    hw = heading_work(len(m.channels), max(harmonics))
    got = _heading(m, poses, hw)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_depends_on_the_pose_alone(rng):
    """The same pose gives the same bits whatever was evaluated before it (any batching),
    across heading changes; an empty work array gives the general kernel's bits."""
    m = _model("kawato3", (1, 3, 5), rng)
    hw = heading_work(len(m.channels), 5)
    poses = np.column_stack([rng.uniform(-60, 60, 12), rng.uniform(-60, 60, 12), np.zeros(12)])
    poses[3:6, 1] = poses[2, 1]
    together = _heading(m, poses, hw)
    _heading(m, poses[:4] + [0.0, 0.0, 0.1], hw)  # another heading in between: rebuilt
    one_by_one = np.vstack([_heading(m, p[None], hw) for p in poses[::-1]])[::-1]
    np.testing.assert_array_equal(together, one_by_one)
    fresh = _heading(m, poses, heading_work(len(m.channels), 5))
    np.testing.assert_array_equal(together, fresh)
    # more poses than one chunk of lists
    many = np.repeat(poses, 3, axis=0)
    np.testing.assert_array_equal(_heading(m, many, hw), np.repeat(together, 3, axis=0))
    a = m.arrays()
    ref = np.empty_like(together)
    ws = workspace(3, 5)
    predict_points(poses, len(poses), *a, ref, np.zeros(6), np.zeros(3, dtype=np.int64), ws)
    np.testing.assert_array_equal(_heading(m, poses, np.zeros(0)), ref)


def test_two_dof_ukf_on_a_full_basis_field_through_the_cli(tmp_path):
    """A product field that needs the full basis: ukf (per-heading readings) at the bound
    of the truth, and with nls (the general kernel's Jacobian) within a few sigmas."""
    log, model, tu, tn = (tmp_path / f for f in ("c.parquet", "m.json", "u.parquet", "n.parquet"))

    def run(*args):
        r = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
        assert r.exit_code == 0, r.output
        return r

    field = ("--basis", "full", "--harmonics", "1,3")
    fit_log = tmp_path / "fit.parquet"
    run("simulate", "--trajectory", "raster", "--duration", 30, "--rate", 400, *field, "-o", fit_log)
    run("fit", fit_log, "--terms", "full", "--harmonics", "1,3", "-o", model)
    run("simulate", "--trajectory", "zigzag", "--duration", 6, "--seed", 7, *field, "-o", log)
    run("estimate", log, "--model", model, "--solver", "ukf", "--quiet", "-o", tu)
    run("estimate", log, "--model", model, "--solver", "nls", "--quiet", "-o", tn)
    lg = read_log(log)
    m = load_model(model)
    ukf, nls = (pq.read_table(p).to_pydict() for p in (tu, tn))
    ukf, nls = ({k: np.asarray(v) for k, v in t.items()} for t in (ukf, nls))
    ref = lg.reference
    bound = rms_bound(crlb_std(m, ref["x_mm"], ref["y_mm"]))
    eu = np.column_stack([ukf["x_mm"] - ref["x_mm"], ukf["y_mm"] - ref["y_mm"]])
    assert ukf["valid"].all()
    np.testing.assert_array_less(np.sqrt(np.mean(eu**2, axis=0)), 1.05 * bound)
    # the two solvers differ by the filter's smoothing only: within a few bound-sigmas
    d = np.column_stack([ukf["x_mm"] - nls["x_mm"], ukf["y_mm"] - nls["y_mm"]])
    np.testing.assert_array_less(np.abs(d).max(axis=0), 6 * bound)
