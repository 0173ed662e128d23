"""Field symmetries: the crossed matrix's readings repeat every (p/2, p/2); the start hint and
the motion choose among the twins, on both magnet patterns, through the CLI.

The crossed-matrix logs in sample_data/ come from magpipe's physical (magpylib) simulation
at a 2.5 mm gap with magnet errors and a head built to tolerances (+-20 mV offsets, +-2 %
gains, +-0.1 mm positions, axes up to 1 deg off in and out of plane; sample_data/
regenerate.sh); the superposed ones at the layout's 2 mm gap.  Everything is checked
against the simulation's truth.
"""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from magpipe.cli import main
from magpipe.field.model import load_model
from magpipe.field.symmetry import find_symmetry
from magpipe.io.log import read_log, write_log
from magpipe.io.table import read_columns

SD = Path(__file__).resolve().parent.parent / "sample_data"
P = 50.8
SOLVERS = ["nls", "glsdc", "ekf", "ukf"]
COLS = ["x_mm", "y_mm", "valid", "flags"]


def _run(*args):
    res = CliRunner().invoke(main, [str(a) for a in args])
    assert res.exit_code == 0, res.output
    return res.output


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Fourier models fitted through the CLI: the crossed matrix with odd harmonics (the
    issue's model), the superposed one with its own (from a third of its raster)."""
    d = tmp_path_factory.mktemp("sym")
    out = {"dir": d}
    cr = d / "crossed.json"
    out["crossed_fit"] = _run(
        "fit", SD / "crossed_raster.parquet", "--terms", "full", "--harmonics", "1,3,5,7,9", "-o", cr
    )
    lg = read_log(SD / "raster.parquet")
    write_log(d / "sup_raster.parquet", lg.slice(slice(0, None, 3)))
    sp = d / "superposed.json"
    _run("fit", d / "sup_raster.parquet", "--terms", "full", "--harmonics", "1,2,3,4,5,7,9", "-o", sp)
    out["crossed"], out["superposed"] = cr, sp
    return out


def test_the_physics_repeats_on_the_crossed_matrix_only():
    """The truth itself (magpylib, no errors): crossed B(x + p/2, y + p/2) = B(x, y); the
    superposed matrix's field changes sign there instead."""
    from magpipe.field.halbach import HalbachConfig, HalbachField

    rng = np.random.default_rng(3)
    x, y = rng.uniform(-P / 2, 0, 8), rng.uniform(-P / 2, 0, 8)  # far from the array's edges
    for pattern, sign in (("crossed", 1.0), ("superposed", -1.0)):
        f = HalbachField(HalbachConfig(n_pitches=8, pattern=pattern), tabulate=False)
        b0 = f.field_direct_t(x, y)
        b1 = f.field_direct_t(x + P / 2, y + P / 2)
        np.testing.assert_allclose(b1, sign * b0, atol=2e-3 * np.abs(b0).max())


def test_symmetry_found_from_the_readings(models):
    """fit finds the lattice and says what it means; a model of product terms of odd
    harmonics only is symmetric in closed form; the superposed model repeats per pitch."""
    assert "readings repeat every (25.4, 25.4) mm and (-25.4, 25.4) mm" in models["crossed_fit"]
    assert "|dx| + |dy| < 25.4 mm" in models["crossed_fit"]
    doc = json.loads(Path(models["crossed"]).read_text())
    np.testing.assert_allclose(doc["symmetry"]["lattice_mm"], [[25.4, 25.4], [-25.4, 25.4]])
    assert load_model(models["crossed"]).lattice().lookalike_mm == pytest.approx(P / np.sqrt(2))
    sup = load_model(models["superposed"]).lattice()
    assert sup.is_pitch and sup.basis_mm == ((P, 0.0), (0.0, P))
    # closed form: keep only terms trig(m kx) trig(n ky) with m, n odd -> (-1)^(m+n) = +1
    m = load_model(models["superposed"]).with_noise(1e-3)
    t = m.terms
    odd = (t[:, 0] % 2 == 1) & (t[:, 2] % 2 == 1)
    sym = find_symmetry(replace(m, coef=m.coef * odd, symmetry=None))
    np.testing.assert_allclose(sym.basis_mm, [[25.4, 25.4], [-25.4, 25.4]])
    # and the fundamental along x alone (m + n = 1: the superposed field's main term) breaks it
    broken = odd | ((t[:, 0] == 1) & (t[:, 2] == 0))
    assert find_symmetry(replace(m, coef=m.coef * broken, symmetry=None)).is_pitch


def test_model_symmetry_is_checked_on_load(models, tmp_path):
    doc = json.loads(Path(models["crossed"]).read_text())
    doc["symmetry"]["lattice_mm"] = [[25.4, 25.4], [50.8, 50.8]]  # collinear
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    res = CliRunner().invoke(
        main,
        [
            "estimate",
            str(SD / "crossed_circle.parquet"),
            "--model",
            str(bad),
            "-o",
            str(tmp_path / "t.parquet"),
        ],
    )
    assert res.exit_code == 1
    assert "symmetry.lattice_mm" in res.output


def test_layout_check_counts_no_twin_as_ambiguity(models):
    out = _run("layout-check", "kawato3", "--model", models["crossed"])
    assert "symmetry: readings repeat every (25.4, 25.4) mm" in out
    assert "AMBIGUOUS" not in out


def _errors(traj, log):
    tr, _ = read_columns(traj, COLS)
    lg = read_log(log)
    e = np.hypot(tr["x_mm"] - lg.reference["x_mm"], tr["y_mm"] - lg.reference["y_mm"])
    return e, tr["valid"].astype(bool), tr["flags"], lg


def _faults(src, dst):
    """A 0.5 s dropout of A_x and 60 spikes of +-0.5 V on B_y."""
    lg = read_log(src)
    rng = np.random.default_rng(5)
    v = lg.readings_v
    drop = (lg.t_s >= 4.0) & (lg.t_s < 4.5)
    v[drop, 0] = np.nan
    sp = rng.choice(np.flatnonzero(~drop), size=60, replace=False)
    v[sp, 3] += rng.choice([-0.5, 0.5], size=60)
    write_log(dst, lg)


SCENARIOS = {
    # name: (log, start hint offset from the true start (|dx| + |dy| <= 16 mm) or None)
    "circle": ("circle", None),
    "circle-hint": ("circle", (10.0, -6.0)),
    "circle-hint2": ("circle", (-8.0, 8.0)),
    "rotation": ("rotation", None),
    "faults": ("circle", None),
}


CASES = [(p, s) for p in ("crossed", "superposed") for s in SCENARIOS if (p, s) != ("superposed", "rotation")]


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("pattern, scenario", CASES)
def test_no_twin_on_either_pattern(pattern, solver, scenario, models, tmp_path):
    """Hints up to 16 mm off (|dx| + |dy|) or none, a +-5 deg circle, a 16 deg rotation ramp,
    a dropout with spikes: no valid sample more than 1 mm off, 98 % valid, no period slip."""
    name, hint = SCENARIOS[scenario]
    log = SD / (f"crossed_{name}.parquet" if pattern == "crossed" else f"{name}.parquet")
    if scenario == "faults":
        _faults(log, tmp_path / "faults.parquet")
        log = tmp_path / "faults.parquet"
    args = ["estimate", log, "--model", models[pattern], "--solver", solver, "--dof", 3]
    if hint is not None:
        lg = read_log(log)
        args += [
            "--start-x-mm",
            lg.reference["x_mm"][0] + hint[0],
            "--start-y-mm",
            lg.reference["y_mm"][0] + hint[1],
        ]
    out = tmp_path / "t.parquet"
    _run(*args, "-o", out)
    e, valid, flags, _ = _errors(out, log)
    assert valid.mean() >= 0.98
    assert not np.any(flags & 16)  # nothing here the motion could not bridge
    if pattern == "crossed":
        # the Fourier model's own error: 0.7 mm at worst on the clean circle, with channels
        # 14 sigma off its stated noise in places, so a 14-sigma spike is no outlier by any
        # one-sample test there; it must not pull the fix away from the motion (nls and glsdc
        # test the prediction with one channel out: 1.05 -> 0.68 mm; the filters' fallback
        # iterates, the UKF's too: 1.06 -> 0.96 mm); a twin would be 36 mm off
        worst = 1.0
        assert e[valid].max() < worst, f"{e[valid].max():.3f} mm at sample {np.argmax(np.where(valid, e, 0))}"
    else:
        # the Fourier model alone is far from the superposed matrix (its magnets' errors: the
        # README's p95 0.4-1.7 mm; this model, from a third of the raster, leaves 7 mm for nls
        # and 11.6 mm for the ekf near a lost lock, as before this change); what is asserted
        # here is no pitch slip
        assert e[valid].max() < 0.3 * P
        assert np.sqrt(np.mean(e[valid] ** 2)) < 1.5


@pytest.mark.parametrize("solver", SOLVERS)
def test_fast_sweeps_on_the_crossed_matrix(solver, models, tmp_path):
    """0.4 pitch per sample at 100 Hz (2 m/s, 2.7 g): the count holds.  The filters'
    default process noise (2000 mm/s^2) is 13x too small for this stage: estimate says so,
    from the motion it estimated, with a value to try, and that value holds the count."""
    log = SD / "crossed_sweeps.parquet"
    out = tmp_path / "t.parquet"
    args = ["estimate", log, "--model", models["crossed"], "--solver", solver, "--dof", 3, "-o", out]
    said = _run(*args)
    if solver in ("ekf", "ukf"):
        m = re.search(r"accelerates at up to (\S+) mm/s\^2.*try --accel-std (\S+)", said)
        assert m, said
        lg = read_log(log)
        truth = np.abs(np.diff(lg.reference["x_mm"], 2)).max() / 0.01**2  # 2.6e4 mm/s^2
        assert 0.8 * truth < float(m.group(1)) < 1.25 * truth
        said = _run(*args, "--accel-std", m.group(2))
        assert "accelerates at up to" not in said
    else:
        assert "accelerates at up to" not in said  # the filters' setting only
    e, valid, flags, lg = _errors(out, log)
    assert np.abs(np.diff(lg.reference["x_mm"])).max() > 0.39 * P  # it is that fast
    assert valid.mean() >= 0.98
    assert e[valid].max() < 1.0


@pytest.mark.parametrize("solver", SOLVERS)
def test_a_gap_in_the_time_base_is_bridged_or_flagged(solver, models, tmp_path):
    """0.6 s of rows missing from the crossed circle: nothing valid and unflagged more than
    1 mm off; a gap the motion cannot bridge is counted and said."""
    lg = read_log(SD / "crossed_circle.parquet")
    gap = tmp_path / "gap.parquet"
    write_log(gap, lg.slice(~((lg.t_s >= 5.0) & (lg.t_s < 5.6))))
    out = tmp_path / "t.parquet"
    res = CliRunner().invoke(
        main,
        [
            "estimate",
            str(gap),
            "--model",
            str(models["crossed"]),
            "--solver",
            solver,
            "--dof",
            "3",
            "-o",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "time base has 1 gaps over 2 sample intervals (largest 0.6" in res.output
    e, valid, flags, _ = _errors(out, gap)
    unflagged = valid & ((flags & 16) == 0)
    assert e[unflagged].max() < 1.0
    assert valid.mean() > 0.95
    from magpipe.io.table import open_table

    stats = open_table(out)[1]["stats"]
    assert stats["time_gaps"]["gaps"] == 1
    if stats["events"]["period_uncertain"]:
        assert "could not bridge a gap" in res.output
        assert np.all(flags[np.flatnonzero(flags & 16)[0] :] & 16)  # from there on
    else:
        assert e[valid].max() < 1.0


def test_acquisition_takes_the_twin_the_hint_points_at(models):
    """The readings cannot tell (x, y) from (x + p/2, y + p/2): the hint decides, either way."""
    from magpipe import SolverSettings
    from magpipe.estimate import estimate_log

    lg = read_log(SD / "crossed_circle.parquet").slice(slice(0, 50))
    x0, y0 = lg.reference["x_mm"][0], lg.reference["y_mm"][0]
    model = load_model(models["crossed"])
    for shift in ((0.0, 0.0), (P / 2, P / 2), (-P / 2, P / 2), (P, 0.0)):
        st = SolverSettings(start_x_mm=x0 + shift[0] + 9.0, start_y_mm=y0 + shift[1] - 7.0)
        tr = estimate_log(lg, model, "nls", st)
        np.testing.assert_allclose(tr["x_mm"][0], x0 + shift[0], atol=0.5)
        np.testing.assert_allclose(tr["y_mm"][0], y0 + shift[1], atol=0.5)
        assert not tr["flags"][0] & 2  # the hint decided: not ambiguous


def test_unwrap_counts_on_the_lattice(models, tmp_path):
    """Positions wrapped into the crossed matrix's symmetry cell come back whole with the
    model's lattice; counted per pitch instead, they would not."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from magpipe.field.symmetry import Symmetry

    lg = read_log(SD / "crossed_circle.parquet")
    x, y = lg.reference["x_mm"], lg.reference["y_mm"]
    sym = Symmetry(((25.4, 25.4), (-25.4, 25.4)), P)
    sx, sy = sym.fold(x, y)
    wrapped = tmp_path / "wrapped.parquet"
    pq.write_table(pa.table({"t_s": lg.t_s, "x_mm": x - sx, "y_mm": y - sy}), wrapped)
    assert np.abs(sx).max() > 20  # the run crosses cells
    for with_model in (True, False):
        out = tmp_path / f"u{with_model}.parquet"
        extra = ["--model", models["crossed"]] if with_model else []
        _run("unwrap", wrapped, "--pitch-mm", P, "--zero-x-mm", 0, "--zero-y-mm", 0, *extra, "-o", out)
        got, _ = read_columns(out, ["x_mm", "y_mm"])
        d = np.hypot(got["x_mm"] - x, got["y_mm"] - y)
        if with_model:
            assert d.max() < 1e-9
        else:
            assert d.max() > 20


@pytest.fixture(scope="module")
def field_model(models):
    out = models["dir"] / "crossed_field.json"
    _run(
        "calibrate",
        "--reference",
        SD / "crossed_raster.parquet",
        "--kind",
        "field",
        "--model",
        models["crossed"],
        "--map-step-mm",
        1,
        "-o",
        out,
    )
    return out


@pytest.mark.parametrize("solver", SOLVERS)
def test_field_maps_loaded_keep_the_twin_out(solver, field_model, tmp_path):
    """With field maps (the magnets' errors tell twins apart inside them) the circle enters
    the maps from the plain model's area: no twin, no valid sample more than 1 mm off."""
    doc = json.loads(Path(field_model).read_text())
    assert doc["symmetry"]["broken_by_maps"] is True
    out = tmp_path / "t.parquet"
    log = SD / "crossed_circle.parquet"
    _run("estimate", log, "--model", field_model, "--solver", solver, "--dof", 3, "-o", out)
    e, valid, flags, _ = _errors(out, log)
    assert valid.mean() >= 0.98
    assert e[valid].max() < 1.0
    inside = valid & ((flags & 8) == 0)
    assert np.sqrt(np.mean(e[inside] ** 2)) < 0.04  # the maps at work: ~19 um against ~105 um


@pytest.fixture(scope="module")
def auto_model(models):
    """The crossed matrix's model as `fit --terms auto --harmonics auto` chooses it (h = 1-5,
    7, 9: its even harmonics are the head's and magnets' errors, not a broken symmetry)."""
    out = models["dir"] / "crossed_auto.json"
    said = _run("fit", SD / "crossed_raster.parquet", "--terms", "auto", "--harmonics", "auto", "-o", out)
    assert "readings repeat every (25.4, 25.4) mm" in said
    return out


@pytest.mark.parametrize("solver", SOLVERS)
def test_the_auto_model_keeps_the_twin_out_through_faults(solver, auto_model, tmp_path):
    """The issue's other model: a hint 16 mm off (|dx| + |dy|), the dropout and the spikes."""
    log = tmp_path / "faults.parquet"
    _faults(SD / "crossed_circle.parquet", log)
    lg = read_log(log)
    out = tmp_path / "t.parquet"
    x0, y0 = lg.reference["x_mm"][0] - 8.0, lg.reference["y_mm"][0] + 8.0
    _run(
        "estimate",
        log,
        "--model",
        auto_model,
        "--solver",
        solver,
        "--dof",
        3,
        "--start-x-mm",
        x0,
        "--start-y-mm",
        y0,
        "-o",
        out,
    )
    e, valid, flags, _ = _errors(out, log)
    assert valid.mean() >= 0.98
    assert not np.any(flags & 16)
    assert e[valid].max() < 1.0  # measured 0.64-0.90 mm; a twin would be 36 mm off
