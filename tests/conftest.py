"""Seeded fixtures: small simulated logs and fitted models shared by the tests, and the CLI."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from magpipe.cli import main
from magpipe.fit import fit_log
from magpipe.simulate import simulate


@pytest.fixture(scope="session")
def cli():
    """``cli(*args)``: run ``magpipe ARGS`` as users meet it (exceptions not caught: a test
    fails with the traceback of an internal error); the click Result, stdout and stderr apart."""

    def run(*args):
        return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)

    return run


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


@pytest.fixture(scope="session")
def zigzag_log(data_dir):
    """A 20 s zigzag over two pitches at 800 Hz, Fourier field, 1 mV noise (fit data)."""
    path = data_dir / "zigzag_fit.parquet"
    simulate("kawato3", path, trajectory="zigzag", duration_s=20.0, rate_hz=800, seed=11)
    return path


@pytest.fixture(scope="session")
def model_path(zigzag_log, data_dir):
    path = data_dir / "model.json"
    fit_log(zigzag_log, "separable", (1, 5)).model.save(path)
    return path


@pytest.fixture(scope="session")
def circle_log(data_dir):
    path = data_dir / "circle.parquet"
    simulate("kawato3", path, trajectory="circle", duration_s=10.0, rate_hz=800, seed=12)
    return path


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(1234)
