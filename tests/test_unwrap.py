import numpy as np
import pytest

from magpipe.io.table import read_columns, write_table
from magpipe.unwrap import unwrap, unwrap_phase


def test_patent_rule_counts_periods():
    true = np.linspace(0, 6 * np.pi * 2, 500) + 0.3
    wrapped = np.mod(true, 2 * np.pi)
    cont, periods, amb = unwrap_phase(wrapped)
    np.testing.assert_allclose(cont, true, atol=1e-9)
    np.testing.assert_array_equal(periods, np.floor(true / (2 * np.pi)))
    assert not amb.any()


def test_backwards_and_ambiguous_jumps():
    true = np.array([0, 2.5, 5.0, 2.5, 0.0, -0.95 * np.pi])
    cont, _, amb = unwrap_phase(np.mod(true, 2 * np.pi))
    np.testing.assert_allclose(cont, true, atol=1e-9)
    # 2.5 rad steps are within 0.9 pi: not ambiguous; the 0.95 pi one is
    assert amb.tolist() == [False, False, False, False, False, True]


def test_nan_gaps_are_bridged():
    true = np.linspace(0, 20, 50)
    w = np.mod(true, 2 * np.pi)
    w[10:13] = np.nan
    cont, _, _ = unwrap_phase(w)
    assert np.isnan(cont[10:13]).all()
    np.testing.assert_allclose(cont[13:], true[13:], atol=1e-9)


def test_unwrap_file_of_wrapped_positions(tmp_path):
    t = np.arange(1000) / 800.0
    x = 120.0 * t - 3.0
    y = -40.0 * t + 10.0
    src = tmp_path / "wrapped.parquet"
    write_table(src, {"t_s": t, "x_mm": np.mod(x, 50.8), "y_mm": np.mod(y, 50.8)}, {"format": "other-tool"})
    res = unwrap(src, tmp_path / "out.parquet", pitch_mm=50.8)
    cols, meta = read_columns(tmp_path / "out.parquet", ["x_mm", "y_mm", "periods_x"])
    # the first sample fixes the pitch: the rest follows it
    np.testing.assert_allclose(cols["x_mm"] - cols["x_mm"][0], x - x[0], atol=1e-9)
    np.testing.assert_allclose(cols["y_mm"] - cols["y_mm"][0], y - y[0], atol=1e-9)
    assert res.ambiguous_x == 0 and meta["unwrap"]["ambiguous_y"] == 0


def test_unwrap_needs_a_pitch(tmp_path):
    from magpipe.errors import InputError

    src = tmp_path / "w.parquet"
    write_table(src, {"t_s": np.arange(3.0), "x_mm": np.zeros(3), "y_mm": np.zeros(3)}, {})
    with pytest.raises(InputError, match="give --pitch-mm"):
        unwrap(src, tmp_path / "o.parquet")
    assert not (tmp_path / "o.parquet").exists()
