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
