import hashlib

import numpy as np

from magpipe.io.log import read_log
from magpipe.simulate import Imperfections, simulate


def _digest(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_same_seed_same_bytes(tmp_path):
    a, b, c = tmp_path / "a.parquet", tmp_path / "b.parquet", tmp_path / "c.parquet"
    for p, seed in ((a, 5), (b, 5), (c, 6)):
        simulate(
            "kawato3",
            p,
            trajectory="circle",
            duration_s=2,
            seed=seed,
            imperfections=Imperfections(offset_v=0.01, gain=0.01),
        )
    assert _digest(a) == _digest(b)
    assert _digest(a) != _digest(c)


def test_noise_and_reference_columns(tmp_path):
    p = tmp_path / "s.parquet"
    simulate("kawato3", p, trajectory="standstill", duration_s=5, rate_hz=1000, seed=2)
    lg = read_log(p)
    assert len(lg) == 5000
    np.testing.assert_allclose(lg.readings_v.std(axis=0), 1e-3, rtol=0.05)
    assert set(lg.reference) == {"x_mm", "y_mm", "theta_rad"}
    assert np.all(np.diff(lg.t_s) > 0)


def test_long_runs_stream_in_batches(tmp_path):
    p = tmp_path / "long.parquet"
    simulate("kawato3", p, trajectory="zigzag", duration_s=60, rate_hz=10_000, seed=1, batch_samples=200_000)
    import pyarrow.parquet as pq

    assert pq.ParquetFile(p).metadata.num_rows == 600_000


def test_channel_axes_in_and_out_of_plane(tmp_path):
    """A tilted, turned channel axis reads u_c . B: checked against the untilted head's
    components (the same field, noise-free) in closed form, through the CLI."""
    from click.testing import CliRunner

    from magpipe.cli import main

    runs = {}
    tol = ["--axis-error-deg", "1", "--tilt-deg", "1", "--uniform-errors"]
    for name, extra in (("plain", []), ("tilted", tol)):
        p = tmp_path / f"{name}.parquet"
        args = ["simulate", "--trajectory", "circle", "--duration", "1", "--noise-mv", "0", "-o", str(p)]
        res = CliRunner().invoke(main, args + extra)
        assert res.exit_code == 0, res.output
        runs[name] = read_log(p)
    plain, tilted = runs["plain"], runs["tilted"]
    drawn = tilted.meta["simulation"]["drawn"]
    axis, tilt = np.array(drawn["axis_rad"]), np.array(drawn["tilt_rad"])
    assert np.all(np.abs(axis) <= np.deg2rad(1)) and np.all(np.abs(tilt) <= np.deg2rad(1))
    assert np.abs(tilt).max() > np.deg2rad(0.3)  # uniform within +-1 deg, not all tiny
    # kawato3: two in-plane channels a sensor; the plain log gives the field in the heading's
    # frame, bx = (x channel), by = (y channel).  The Fourier truth of an x/y sensor has no
    # Bz, so the tilt only scales: u . B = cos(tau) (cos(e) bx + sin(e) by)
    v0, v1 = plain.readings_v, tilted.readings_v
    for c, name in enumerate(plain.layout.channels):
        partner = c + 1 if name.endswith("_x") else c - 1
        e = axis[c]
        bx, by = (v0[:, c], v0[:, partner]) if name.endswith("_x") else (v0[:, partner], v0[:, c])
        if name.endswith("_x"):
            inplane = np.cos(e) * bx + np.sin(e) * by
        else:
            inplane = -np.sin(e) * bx + np.cos(e) * by
        np.testing.assert_allclose(v1[:, c], np.cos(tilt[c]) * inplane, rtol=0, atol=1e-12)
