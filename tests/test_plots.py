"""Report plots a user can read (issue 14): a run at the noise floor next to one with millimetre
errors stays visible; colour scales are shared; legends say what they count."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from magpipe.cli import main
from magpipe.fit import fit_log
from magpipe.plots import error_hist_figure, error_map_figure, error_time_figure
from magpipe.report import report
from magpipe.simulate import simulate


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """A 2 s zigzag estimated with the right model (µm errors) and a too-simple one (mm errors)."""
    d = tmp_path_factory.mktemp("plots")
    log = d / "z.parquet"
    simulate("kawato3", log, trajectory="zigzag", duration_s=2.0, rate_hz=800, seed=8)
    fit_log(log, "separable", (1, 5)).model.save(d / "good.json")
    fit_log(log, "separable", (1,)).model.save(d / "poor.json")
    run = CliRunner().invoke
    for name in ("good", "poor"):
        args = [
            "estimate",
            log,
            "--model",
            d / f"{name}.json",
            "--min-valid",
            "0",
            "-o",
            d / f"{name}.parquet",
        ]
        r = run(main, [str(a) for a in args], catch_exceptions=False)
        assert r.exit_code == 0, r.output
    return d, log


def test_report_plots_through_the_cli(two_runs, tmp_path):
    d, log = two_runs
    args = ["report", d / "good.parquet", d / "poor.parquet", "--reference", log]
    args += ["-o", tmp_path / "r.parquet", "--plots", tmp_path / "plots"]
    r = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    names = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert names == ["error_hist.png", "error_map.png", "error_time.png", "trajectory.png"]
    assert all((tmp_path / "plots" / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)


@pytest.fixture(scope="module")
def runs(two_runs, tmp_path_factory):
    d, log = two_runs
    out = tmp_path_factory.mktemp("rep") / "r.parquet"
    res = report([d / "good.parquet", d / "poor.parquet"], out, reference=log)
    from magpipe.io.log import read_log

    good, poor = res.runs
    scale = [np.nanpercentile(np.abs(r.err["x"][r.cols["valid"]]), 50) for r in (good, poor)]
    assert scale[1] > 10 * scale[0]  # the premise: errors of very different sizes
    return res.runs, read_log(log)


def test_error_time_one_row_per_run_on_symlog_axes(runs):
    rs, _ = runs
    fig = error_time_figure(rs)
    axes = [a for a in fig.axes if a.lines]
    assert len(axes) == 2 * len(rs)  # x and y for each run
    assert all(a.get_yscale() == "symlog" for a in axes)
    # the good run's panel is scaled to its own errors, not to the poor run's millimetres
    good_x, poor_x = axes[0], axes[2]
    assert np.diff(good_x.get_ylim())[0] < 0.2 * np.diff(poor_x.get_ylim())[0]
    assert good_x.get_title().startswith(rs[0].label)


def test_error_map_shares_one_colour_scale(runs):
    rs, log = runs
    fig = error_map_figure(rs, log)
    panels = [a for a in fig.axes if a.get_xlabel() == "reference x (mm)"]
    meshes = [c for a in panels for c in a.collections]
    assert len(meshes) == len(rs)
    norms = {(m.norm.vmin, m.norm.vmax) for m in meshes}
    assert len(norms) == 1  # the same colours mean the same error in every panel
    assert all(m.norm is meshes[0].norm for m in meshes)
    bars = [a for a in fig.axes if "same for every panel" in a.get_ylabel()]
    assert len(bars) == 1


def test_error_hist_legends_count_and_explain_outside(runs):
    rs, _ = runs
    fig = error_hist_figure(rs)
    texts = [t.get_text() for a in fig.axes if a.get_legend() for t in a.get_legend().get_texts()]
    for r in rs:
        assert f"{int(np.isfinite(r.err['x'][r.cols['valid']]).sum())} valid samples" in texts
    outside = [t for t in texts if "beyond" in t]
    for t in outside:
        assert t.endswith("µm (slips?), not drawn")
    assert any("per bin" in a.get_ylabel() for a in fig.axes)
