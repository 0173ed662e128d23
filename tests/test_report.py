"""report: metrics against values computed here from the files, MCAP read back, plots."""

from __future__ import annotations

import base64
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from magpipe.errors import GateFailed, InputError
from magpipe.estimate import estimate
from magpipe.field.model import load_model
from magpipe.fit import fit_log
from magpipe.report import match_times, report
from magpipe.schema import validate
from magpipe.simulate import simulate
from magpipe.solvers.base import SolverSettings

PITCH = 50.8


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    simulate("kawato3", d / "fit.parquet", trajectory="zigzag", duration_s=2.0, rate_hz=800, seed=11)
    fit_log(d / "fit.parquet", "separable", (1, 5)).model.save(d / "model.json")
    simulate("kawato3", d / "steps.parquet", trajectory="steps", duration_s=2.0, rate_hz=800, seed=12)
    estimate(d / "steps.parquet", d / "model.json", d / "nls.parquet", "nls")
    estimate(d / "steps.parquet", d / "model.json", d / "glsdc.parquet", "glsdc")
    simulate("kawato3", d / "circle.parquet", trajectory="circle", duration_s=1.0, rate_hz=800, seed=13)
    estimate(d / "circle.parquet", d / "model.json", d / "circle3.parquet", "nls", SolverSettings(dof=3))
    return d


def _cols(path):
    tab = pq.read_table(path)
    return {n: tab.column(n).to_numpy() for n in tab.column_names}


def _meta(path):
    md = pq.ParquetFile(path).metadata.metadata
    doc = json.loads(md[b"magpipe"])
    if b"magpipe.footer" in md:
        doc.update(json.loads(md[b"magpipe.footer"]))
    return doc


def _fisher_std(model, x, y, th, noise, dof):
    """Per-sample Cramer-Rao std (N, dof) (mm, rad), computed here from the model's Jacobian."""
    _, jac = model.predict(x, y, th)
    j = jac[:, :, :dof]
    w = 1.0 / noise**2
    info = np.einsum("c,nci,ncj->nij", w, j, j)
    cov = np.linalg.inv(info)
    return np.sqrt(np.diagonal(cov, axis1=1, axis2=2))


def _fisher_bound(model, x, y, th, noise, dof):
    """RMS Cramer-Rao std (mm, rad), computed here from the model's Jacobian."""
    return np.sqrt(np.mean(_fisher_std(model, x, y, th, noise, dof) ** 2, axis=0))


def _slip_copy(src, dst, spans):
    """Copy a trajectory with x shifted by one pitch over the given sample spans."""
    tab = pq.read_table(src)
    x = tab.column("x_mm").to_numpy().copy()
    for a, b in spans:
        x[a:b] += PITCH
    tab = tab.set_column(tab.column_names.index("x_mm"), "x_mm", pa.array(x))
    pq.write_table(tab, dst)


def test_metrics_match_numpy(data, tmp_path):
    res = report(
        data / "nls.parquet",
        tmp_path / "r.parquet",
        reference=data / "steps.parquet",
        json_path=tmp_path / "s.json",
    )
    t, r = _cols(data / "nls.parquet"), _cols(data / "steps.parquet")
    assert np.array_equal(t["t_s"], r["t_s"])
    v = t["valid"]
    acc = res.summary["runs"][0]["accuracy"]
    for ax, col in (("x", "x_mm"), ("y", "y_mm")):
        e = (t[col] - r[col])[v] * 1e3
        a = np.abs(e)
        got = acc[ax]
        assert got["rmse"] == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-12)
        assert got["mean"] == pytest.approx(np.mean(e), rel=1e-9, abs=1e-12)
        assert got["max"] == pytest.approx(a.max(), rel=1e-12)
        assert got["p95"] == pytest.approx(np.percentile(a, 95), rel=1e-12)
        assert got["p99"] == pytest.approx(np.percentile(a, 99), rel=1e-12)
        assert got["slip_samples"] == 0 and got["slip_events"] == 0
    assert res.summary["runs"][0]["valid_share"] == pytest.approx(v.mean())
    # the summary on disk is the same document, and valid against its schema
    disk = json.loads((tmp_path / "s.json").read_text())
    assert disk == res.summary
    validate(disk, "summary", "s.json")
    run = disk["runs"][0]
    assert run["iterations"]["mean"] == pytest.approx(t["iterations"].mean())
    assert run["iterations"]["max"] == t["iterations"].max()
    assert run["residual_rms_v"]["mean"] == pytest.approx(t["residual_rms_v"].mean())
    assert run["residual_rms_v"]["p95"] == pytest.approx(np.percentile(t["residual_rms_v"], 95))
    m = _meta(data / "nls.parquet")
    assert run["throughput"]["samples_per_s"] == pytest.approx(m["stats"]["samples_per_s"])
    assert run["events"] == m["stats"]["events"] and run["rejected"] == m["stats"]["rejected"]


def test_resolution_over_standstill(data, tmp_path):
    res = report(data / "nls.parquet", tmp_path / "r.parquet", reference=data / "steps.parquet")
    t, r = _cols(data / "nls.parquet"), _cols(data / "steps.parquet")
    # the steps profile rests between its steps: runs where the reference does not move
    still = (np.hypot(np.diff(r["x_mm"]), np.diff(r["y_mm"])) / np.diff(r["t_s"])) < 0.2
    segs, i = [], 0
    while i < len(still):
        if still[i]:
            j = i
            while j < len(still) and still[j]:
                j += 1
            if j - i + 1 >= 50:
                segs.append((i, j + 1))
            i = j
        else:
            i += 1
    assert len(segs) == 9
    acc = res.summary["runs"][0]["accuracy"]
    assert acc["standstill"]["segments"] == len(segs)
    assert any("9 standstill segments found" in n for n in res.notes)
    for ax, col in (("x", "x_mm"), ("y", "y_mm")):
        e = (t[col] - r[col]) * 1e3
        ss = sum(np.sum((e[a:b] - e[a:b].mean()) ** 2) for a, b in segs)
        dof = sum(b - a - 1 for a, b in segs)
        assert acc[ax]["resolution"] == pytest.approx(np.sqrt(ss / dof), rel=1e-9)


def test_crlb_and_efficiency(data, tmp_path):
    res = report(data / "nls.parquet", tmp_path / "r.parquet", reference=data / "steps.parquet")
    r = _cols(data / "steps.parquet")
    noise_doc = _meta(data / "nls.parquet")["noise_v"]
    model = load_model(data / "model.json")
    noise = np.array([noise_doc[c] for c in model.channels])
    b = _fisher_bound(model, r["x_mm"], r["y_mm"], r["theta_rad"], noise, 2) * 1e3
    std = _fisher_std(model, r["x_mm"], r["y_mm"], r["theta_rad"], noise, 2) * 1e3
    t = _cols(data / "nls.parquet")
    acc = res.summary["runs"][0]["accuracy"]
    assert t["valid"].all()
    for k, ax in enumerate(("x", "y")):
        assert acc[ax]["crlb_rms"] == pytest.approx(b[k], rel=1e-9)
        assert acc[ax]["efficiency"] == pytest.approx(acc[ax]["rmse"] / b[k], rel=1e-9)
        assert 0.8 < acc[ax]["efficiency"] < 1.5  # nls on the model's own data sits at the bound
        # the worst error in its own sample's bound: Gaussian noise's extreme over the run
        z = np.abs(t[f"{ax}_mm"] - r[f"{ax}_mm"]) * 1e3 / std[:, k]
        assert acc[ax]["max_sigmas"] == pytest.approx(z.max(), rel=1e-9)
        assert 2.5 < acc[ax]["max_sigmas"] < 6.0
        # the max at the bound against draws of each sample's error from its own bound
        draws = np.abs(np.random.default_rng(5).standard_normal((1000, len(std))) * std[:, k]).max(1)
        assert acc[ax]["max_at_bound"] == pytest.approx(np.median(draws), rel=0.02)
        assert acc[ax]["max_at_bound_p95"] == pytest.approx(np.percentile(draws, 95), rel=0.03)
        # an estimator at the bound shows a max inside that spread
        assert np.percentile(draws, 1) < acc[ax]["max"] < acc[ax]["max_at_bound_p95"]


def test_theta_metrics_dof3(data, tmp_path):
    res = report(data / "circle3.parquet", tmp_path / "r.parquet", reference=data / "circle.parquet")
    t, r = _cols(data / "circle3.parquet"), _cols(data / "circle.parquet")
    v = t["valid"]
    e = np.angle(np.exp(1j * (t["theta_rad"] - r["theta_rad"])))[v] * 1e6
    th = res.summary["runs"][0]["accuracy"]["theta"]
    assert th["unit"] == "urad"
    assert th["rmse"] == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-9)
    assert th["max"] == pytest.approx(np.abs(e).max(), rel=1e-9)
    assert res.summary["runs"][0]["precision"]["theta"]["std_rms"] == pytest.approx(
        np.sqrt(np.mean(t["std_theta_rad"][v] ** 2)) * 1e6, rel=1e-9
    )
    assert "theta RMSE [urad]" in res.table()


def test_period_slips_counted(data, tmp_path):
    _slip_copy(data / "nls.parquet", tmp_path / "slip.parquet", [(100, 120), (500, 507)])
    res = report(
        tmp_path / "slip.parquet",
        tmp_path / "r.parquet",
        reference=data / "steps.parquet",
        model=data / "model.json",
    )
    acc = res.summary["runs"][0]["accuracy"]
    assert acc["x"]["slip_samples"] == 27 and acc["x"]["slip_events"] == 2
    assert acc["y"]["slip_samples"] == 0
    assert acc["slips"] == {"samples": 27, "events": 2, "half_pitch_mm": PITCH / 2}
    assert acc["x"]["max"] > PITCH / 2 * 1e3


def test_report_parquet_per_sample_and_metrics(data, tmp_path):
    out = tmp_path / "r.parquet"
    res = report([data / "nls.parquet", data / "glsdc.parquet"], out, reference=data / "steps.parquet")
    c = _cols(out)
    n = len(_cols(data / "nls.parquet")["t_s"])
    assert len(c["t_s"]) == 2 * n
    assert np.array_equal(np.unique(c["run"]), [0, 1])
    t, r = _cols(data / "glsdc.parquet"), _cols(data / "steps.parquet")
    sel = c["run"] == 1
    assert np.allclose(c["err_x_um"][sel], (t["x_mm"] - r["x_mm"]) * 1e3, rtol=0, atol=1e-9)
    assert np.allclose(c["err_y_um"][sel], (t["y_mm"] - r["y_mm"]) * 1e3, rtol=0, atol=1e-9)
    assert np.array_equal(c["valid"][sel], t["valid"])
    meta = _meta(out)
    validate(meta, "report", str(out))
    validate(meta["summary"], "summary", str(out))
    assert meta["summary"] == res.summary
    rows = {(m["run"], m["metric"]): m for m in meta["metrics"]}
    assert rows[(1, "accuracy.x.rmse")]["value"] == res.summary["runs"][1]["accuracy"]["x"]["rmse"]
    assert rows[(1, "accuracy.x.rmse")]["unit"] == "um"
    # side by side: one column per run
    table = res.table().splitlines()
    assert "nls" in table[0] and "glsdc" in table[0]
    assert table[1].split()[-2:] == ["nls", "glsdc"]


def test_no_reference_consistency(data, tmp_path):
    res = report(data / "nls.parquet", tmp_path / "r.parquet", json_path=tmp_path / "s.json")
    assert "accuracy needs a reference (--reference LOG.parquet)" in res.notes
    assert "accuracy needs a reference (--reference LOG.parquet)" in res.table()
    run = res.summary["runs"][0]
    assert run["accuracy"] is None
    t = _cols(data / "nls.parquet")
    v = t["valid"]
    assert run["nis"]["expected"] == 6 - 2  # six channels, nls with dof 2
    assert run["nis"]["mean"] == pytest.approx(t["nis"][v].mean(), rel=1e-12)
    assert run["nis"]["ratio"] == pytest.approx(t["nis"][v].mean() / 4, rel=1e-12)
    assert 0.7 < run["nis"]["ratio"] < 1.3
    assert run["precision"]["x"]["std_rms"] == pytest.approx(
        np.sqrt(np.mean(t["std_x_mm"][v] ** 2)) * 1e3, rel=1e-12
    )
    assert run["noise_v"] == _meta(data / "nls.parquet")["noise_v"]
    validate(json.loads((tmp_path / "s.json").read_text()), "summary", "s.json")
    assert np.isnan(_cols(tmp_path / "r.parquet")["err_x_um"]).all()


def test_times_that_do_not_match_are_refused(data, tmp_path):
    simulate("kawato3", tmp_path / "other.parquet", trajectory="steps", duration_s=1.0, rate_hz=500, seed=1)
    with pytest.raises(InputError, match="have no reference sample at the same t_s"):
        report(data / "nls.parquet", tmp_path / "r.parquet", reference=tmp_path / "other.parquet")
    assert not (tmp_path / "r.parquet").exists()
    idx = match_times([0.5, 0.25], [0.0, 0.25, 0.5, 0.75])
    assert idx.tolist() == [2, 1]


def test_gate_writes_outputs_then_fails(data, tmp_path):
    res = report(data / "nls.parquet", tmp_path / "a.parquet", reference=data / "steps.parquet")
    worst = max(res.summary["runs"][0]["accuracy"][ax]["max"] for ax in ("x", "y"))
    with pytest.raises(GateFailed) as info:
        report(
            data / "nls.parquet",
            tmp_path / "b.parquet",
            reference=data / "steps.parquet",
            json_path=tmp_path / "b.json",
            fail_above_um=worst * 0.999,
        )
    assert info.value.exit_code == 3
    assert (tmp_path / "b.parquet").exists() and (tmp_path / "b.json").exists()
    assert json.loads((tmp_path / "b.json").read_text())["gate"]["passed"] is False
    ok = report(
        data / "nls.parquet",
        tmp_path / "c.parquet",
        reference=data / "steps.parquet",
        fail_above_um=worst * 1.001,
    )
    assert ok.gate["passed"] is True
    with pytest.raises(InputError, match="needs a reference"):
        report(data / "nls.parquet", tmp_path / "d.parquet", fail_above_um=10.0)


def _read_mcap(path_or_bytes):
    import io

    from mcap.reader import make_reader

    fh = io.BytesIO(path_or_bytes) if isinstance(path_or_bytes, bytes) else open(path_or_bytes, "rb")
    with fh:
        reader = make_reader(fh)
        summ = reader.get_summary()
        msgs = {}
        for schema, channel, msg in reader.iter_messages():
            msgs.setdefault(channel.topic, []).append((schema, channel, msg))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    return summ, msgs, meta


def test_mcap_channels_schemas_counts(data, tmp_path):
    cal = tmp_path / "cal.parquet"
    ix, iy = np.meshgrid(np.arange(4), np.arange(3), indexing="ij")
    ix, iy = ix.ravel(), iy.ravel()
    pq.write_table(
        pa.table(
            {
                "ix": ix,
                "iy": iy,
                "x_mm": 1.0 + 2 * ix,
                "y_mm": 5.0 + 2 * iy,
                "err_x_um": 10.0 * ix + iy,
                "err_y_um": -1.0 * iy,
                "count": (ix + 1) * 3,
            }
        ),
        cal,
    )
    out = tmp_path / "r.mcap"
    res = report(
        data / "nls.parquet",
        tmp_path / "r.parquet",
        reference=data / "steps.parquet",
        mcap=out,
        caltable=cal,
        mcap_max_rate_hz=200.0,
    )
    assert any("MCAP decimated to at most 200 Hz" in n for n in res.notes)
    summ, msgs, meta = _read_mcap(out)
    topics = {c.topic: summ.schemas[c.schema_id] for c in summ.channels.values()}
    assert set(topics) == {"/pose/reference", "/pose/estimate", "/error", "/residual", "/raw", "/caltable"}
    assert topics["/pose/estimate"].name == "foxglove.PoseInFrame"
    assert topics["/pose/reference"].name == "foxglove.PoseInFrame"
    assert topics["/caltable"].name == "foxglove.Grid"
    assert topics["/error"].name == "magpipe.PoseError"
    assert all(s.encoding == "jsonschema" for s in topics.values())
    assert all(c.message_encoding == "json" for c in summ.channels.values())
    assert all(ci.compression in ("zstd", "lz4") for ci in summ.chunk_indexes)
    t = _cols(data / "nls.parquet")["t_s"]
    kept = t[::4]  # 800 Hz -> 200 Hz
    for topic in ("/pose/reference", "/pose/estimate", "/error", "/residual", "/raw"):
        times = np.array([m.log_time for _, _, m in msgs[topic]])
        assert np.array_equal(times, np.round(kept * 1e9).astype(np.int64)), topic
    assert meta["magpipe"]["decimated"] == "true"
    # a pose in metres with its timestamp, the error in um
    est = _cols(data / "nls.parquet")
    m0 = json.loads(msgs["/pose/estimate"][10][2].data)
    assert m0["frame_id"] and m0["pose"]["position"]["x"] == pytest.approx(est["x_mm"][40] / 1e3)
    assert m0["timestamp"]["sec"] * 10**9 + m0["timestamp"]["nsec"] == round(t[40] * 1e9)
    ref = _cols(data / "steps.parquet")
    e0 = json.loads(msgs["/error"][10][2].data)
    assert e0["err_x_um"] == pytest.approx((est["x_mm"][40] - ref["x_mm"][40]) * 1e3)
    raw0 = json.loads(msgs["/raw"][10][2].data)
    assert raw0["A_x"] == pytest.approx(ref["A_x"][40])
    g = json.loads(msgs["/caltable"][0][2].data)
    assert g["column_count"] == 4 and g["cell_size"]["x"] == pytest.approx(0.002)
    assert g["pose"]["position"]["x"] == pytest.approx(0.0)
    assert g["pose"]["position"]["y"] == pytest.approx(0.004)
    names = [f["name"] for f in g["fields"]]
    cells = np.frombuffer(base64.b64decode(g["data"]), "<f4").reshape(3, 4, len(names))
    assert cells[2, 3, names.index("err_x_um")] == pytest.approx(32.0)
    assert cells[1, 0, names.index("err_y_um")] == pytest.approx(-1.0)


def test_mcap_every_sample_below_limit_and_missing_caltable(data, tmp_path):
    out = tmp_path / "r.mcap"
    res = report(
        [data / "nls.parquet", data / "glsdc.parquet"],
        tmp_path / "r.parquet",
        mcap=out,
        caltable=tmp_path / "absent.parquet",
        mcap_max_rate_hz=1000.0,
    )
    assert any("absent.parquet not found" in n for n in res.notes)
    summ, msgs, meta = _read_mcap(out)
    assert set(msgs) == {
        "/pose/estimate/run0-nls",
        "/pose/estimate/run1-glsdc",
        "/residual/run0-nls",
        "/residual/run1-glsdc",
    }  # no reference: no /error, /raw, /pose/reference; each run's label in its topics
    meta1 = msgs["/residual/run1-glsdc"][0][1].metadata
    assert meta1["run"] == "1" and meta1["label"] == "glsdc" and meta1["trajectory"].endswith("glsdc.parquet")
    n = len(_cols(data / "nls.parquet")["t_s"])
    assert all(len(v) == n for v in msgs.values())
    assert meta["magpipe"]["decimated"] == "false"


def test_plots_written(data, tmp_path):
    res = report(
        [data / "nls.parquet", data / "glsdc.parquet"],
        tmp_path / "r.parquet",
        reference=data / "steps.parquet",
        plots=tmp_path / "plots",
    )
    names = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert names == ["error_hist.png", "error_map.png", "error_time.png", "trajectory.png"]
    assert len(res.outputs["plots"]) == 4
    for p in (tmp_path / "plots").iterdir():
        b = p.read_bytes()
        assert b[:8] == b"\x89PNG\r\n\x1a\n" and len(b) > 10_000
    report(data / "nls.parquet", tmp_path / "q.parquet", plots=tmp_path / "noref")
    assert sorted(p.name for p in (tmp_path / "noref").iterdir()) == ["residual_time.png", "trajectory.png"]


def test_inside_maps_dof3_theta_and_bound(data, tmp_path):
    from magpipe.flags import F_OUTSIDE_MAP

    src = pq.ParquetFile(data / "circle3.parquet")
    tab = src.read()
    flags = tab.column("flags").to_numpy().copy()
    th = tab.column("theta_rad").to_numpy().copy()
    flags[0:40] |= F_OUTSIDE_MAP
    flags[300:320] |= F_OUTSIDE_MAP
    th[0:40] += np.pi  # errors near +-pi: wrapped the same way in both subsets
    tab = tab.set_column(tab.column_names.index("flags"), "flags", pa.array(flags))
    tab = tab.set_column(tab.column_names.index("theta_rad"), "theta_rad", pa.array(th))
    footer = {k: v for k, v in src.metadata.metadata.items() if k == b"magpipe.footer"}  # dof, noise
    pq.write_table(
        tab.replace_schema_metadata({**tab.schema.metadata, **footer}), tmp_path / "flagged.parquet"
    )
    res = report(tmp_path / "flagged.parquet", tmp_path / "r.parquet", reference=data / "circle.parquet")
    validate(res.summary, "summary", "summary")
    t, r = _cols(tmp_path / "flagged.parquet"), _cols(data / "circle.parquet")
    inside = t["valid"] & ((t["flags"] & F_OUTSIDE_MAP) == 0)
    sub = res.summary["runs"][0]["accuracy"]["inside_maps"]
    assert sub["samples"] == inside.sum() and set(sub) >= {"x", "y", "theta"}
    e = np.angle(np.exp(1j * (t["theta_rad"] - r["theta_rad"])))[inside] * 1e6
    assert sub["theta"]["unit"] == "urad"
    assert sub["theta"]["rmse"] == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-9)
    assert sub["theta"]["max"] == pytest.approx(np.abs(e).max(), rel=1e-9)
    model = load_model(data / "model.json")
    noise_doc = _meta(data / "circle3.parquet")["noise_v"]
    noise = np.array([noise_doc[c] for c in model.channels])
    b = _fisher_bound(model, r["x_mm"][inside], r["y_mm"][inside], r["theta_rad"][inside], noise, 3)
    for k, ax in enumerate(("x", "y", "theta")):
        assert sub[ax]["crlb_rms"] == pytest.approx(b[k] * (1e6 if ax == "theta" else 1e3), rel=1e-9)
        assert sub[ax]["efficiency"] == pytest.approx(sub[ax]["rmse"] / sub[ax]["crlb_rms"], rel=1e-12)
    assert res.table().count("theta RMSE [urad]") == 2
