"""Documents that passed their schema are remembered by digest (magpipe.schema): the next
read skips jsonschema; a changed byte, or a document that failed, is checked afresh."""

import json
import os
import subprocess
import sys

import pytest

from magpipe.errors import FormatError
from magpipe.field.model import load_model

LOAD = (
    "import sys\n"
    "from magpipe.field.model import load_model\n"
    "m = load_model(sys.argv[1])\n"
    "print(len(m.channels), 'jsonschema' in sys.modules)\n"
)


def _load_in_a_process(model, cache):
    env = dict(os.environ, MAGPIPE_CACHE_DIR=str(cache))
    out = subprocess.run([sys.executable, "-c", LOAD, str(model)], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


@pytest.fixture
def model(cli, tmp_path):
    log, model = tmp_path / "z.parquet", tmp_path / "m.json"
    assert cli("simulate", "--duration", 1, "--seed", 2, "-o", log).exit_code == 0
    assert cli("fit", log, "-o", model).exit_code == 0
    return model


def test_a_model_read_again_skips_the_schema_check(model, tmp_path):
    cache = tmp_path / "cache"
    assert _load_in_a_process(model, cache) == ["6", "True"]  # checked, and remembered
    known = len(list((cache / "valid").iterdir()))
    assert known == 2  # the model file, and the layout inside it (checked as a layout)
    assert _load_in_a_process(model, cache) == ["6", "False"]  # the same bytes: known valid
    assert len(list((cache / "valid").iterdir())) == known
    # the same content written differently is other bytes: checked again, and remembered too
    model.write_text(json.dumps(json.loads(model.read_text())))
    assert _load_in_a_process(model, cache) == ["6", "True"]
    assert len(list((cache / "valid").iterdir())) == known + 1


def test_a_changed_or_bad_document_is_checked_every_time(model, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("MAGPIPE_CACHE_DIR", str(cache))
    load_model(model)
    known = len(list((cache / "valid").iterdir()))
    doc = json.loads(model.read_text())
    doc["harmonics"] = ["one"]
    model.write_text(json.dumps(doc))
    for _ in range(2):  # a failure is never remembered
        with pytest.raises(FormatError, match=r"harmonics\[0\]: 'one' is not of type 'integer'"):
            load_model(model)
    assert len(list((cache / "valid").iterdir())) == known


def test_an_unwritable_cache_is_no_error(model, tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("MAGPIPE_CACHE_DIR", str(blocker))  # a file where the folder would be
    assert len(load_model(model).channels) == 6
    assert len(load_model(model).channels) == 6
