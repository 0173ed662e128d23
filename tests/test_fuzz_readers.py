"""Property tests: random and mutated inputs to ingest and the readers either succeed or raise
a MagpipeError, and a failed ingest leaves no file behind."""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path

import click
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from magpipe.cli import Real, main
from magpipe.errors import MagpipeError
from magpipe.ingest import ingest
from magpipe.io.log import read_log, write_log
from magpipe.io.mcap_raw import MAGIC
from magpipe.layout import load_layout
from magpipe.schema import read_json

FUZZ = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
LAYOUT = load_layout("kawato3")
CHANNELS = LAYOUT.channels


def _samples(n=40):
    rng = np.random.default_rng(3)
    t = np.arange(n) / 800.0
    readings = rng.normal(0, 0.5, (n, len(CHANNELS)))
    readings[5, 1] = np.nan
    return t, readings, {"x_mm": rng.uniform(-5, 5, n), "y_mm": rng.uniform(-5, 5, n)}


def _csv_bytes():
    t, r, ref = _samples()
    lines = [",".join(["t_s", *CHANNELS, "x_mm", "y_mm"])]
    for i in range(len(t)):
        cells = [t[i], *r[i], ref["x_mm"][i], ref["y_mm"][i]]
        lines.append(",".join("" if np.isnan(v) else repr(float(v)) for v in cells))
    return ("\n".join(lines) + "\n").encode()


def _raw_parquet_bytes():
    import pyarrow as pa
    import pyarrow.parquet as pq

    t, r, ref = _samples()
    cols = {"t_s": t, **{c: r[:, j] for j, c in enumerate(CHANNELS)}, **ref}
    buf = io.BytesIO()
    pq.write_table(pa.table(cols), buf, row_group_size=16, compression="snappy")
    return buf.getvalue()


def _mcap_bytes():
    from mcap.writer import CompressionType, Writer

    t, r, ref = _samples()
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=512, compression=CompressionType.ZSTD)
    w.start()
    cid = w.register_channel(topic="/hall", message_encoding="json", schema_id=0)
    for i in range(len(t)):
        msg = {"t_s": t[i], **{c: None if np.isnan(r[i, j]) else r[i, j] for j, c in enumerate(CHANNELS)}}
        w.add_message(cid, log_time=i * 1250000, data=json.dumps(msg).encode(), publish_time=i * 1250000)
    w.finish()
    return buf.getvalue()


def _log_bytes():
    t, r, ref = _samples()
    with tempfile.TemporaryDirectory() as d:
        path = Path(d, "log.parquet")
        write_log(path, t, r, LAYOUT, ref)
        return path.read_bytes()


SEEDS = {"csv": _csv_bytes(), "parquet": _raw_parquet_bytes(), "mcap": _mcap_bytes()}
LOG = _log_bytes()


@st.composite
def mutations(draw, blob):
    """``blob`` with a few bytes flipped, overwritten, deleted or inserted, or cut short."""
    data = bytearray(blob)
    ops = draw(
        st.lists(
            st.tuples(
                st.sampled_from(["flip", "set", "delete", "insert", "cut"]),
                st.integers(0, 1 << 30),
                st.binary(min_size=1, max_size=8),
            ),
            min_size=1,
            max_size=4,
        )
    )
    for op, pos, chunk in ops:
        pos %= len(data) + 1
        if op == "flip" and pos < len(data):
            data[pos] ^= 1 << (chunk[0] % 8)
        elif op == "set":
            data[pos : pos + len(chunk)] = chunk
        elif op == "delete":
            del data[pos : pos + len(chunk)]
        elif op == "insert":
            data[pos:pos] = chunk
        elif op == "cut":
            del data[pos:]
    return bytes(data)


def ingest_outcome(blob, name="raw"):
    """Run ingest on ``blob``: success with a readable log, or a MagpipeError and no file."""
    with tempfile.TemporaryDirectory() as d:
        raw = Path(d, name)
        raw.write_bytes(blob)
        out = Path(d, "log.parquet")
        try:
            result = ingest(raw, "kawato3", out, batch_rows=16)
        except MagpipeError as exc:
            assert "\n" not in str(exc)
            assert os.listdir(d) == [name]
            return "error"
        log = read_log(out)  # what ingest wrote is a valid log
        assert len(log) == result.rows > 0
        assert sorted(os.listdir(d)) == sorted([name, "log.parquet"])
        return "ok"


def test_seeds_are_good():
    for blob in SEEDS.values():
        assert ingest_outcome(blob) == "ok"


@FUZZ
@given(st.binary(max_size=2048), st.sampled_from([b"", b"PAR1", MAGIC, b"t_s,A_x\n"]))
def test_ingest_random_bytes(blob, prefix):
    ingest_outcome(prefix + blob)


@FUZZ
@given(st.text(alphabet='0123456789.,;-+eE \t\nnaNiIf"xt_sAByCT\r', max_size=400))
def test_ingest_random_text(text):
    ingest_outcome(("t_s,A_x,A_y,B_x,B_y,C_x,C_y\n" + text).encode())


@pytest.mark.parametrize("kind", sorted(SEEDS))
def test_ingest_mutated(kind):
    @FUZZ
    @given(mutations(SEEDS[kind]))
    def run(blob):
        ingest_outcome(blob)

    run()


@FUZZ
@given(mutations(LOG))
def test_read_log_mutated(blob):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d, "log.parquet")
        path.write_bytes(blob)
        try:
            log = read_log(path)
        except MagpipeError as exc:
            assert "\n" not in str(exc)
            return
        assert log.readings_v.shape == (len(log), len(log.layout.channels))


JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


@st.composite
def layout_docs(draw):
    """A kawato3 layout with a few fields dropped or replaced by random JSON."""
    doc = json.loads(LAYOUT.to_json())
    targets = [doc, *doc["sensors"], doc["zero"]]  # may be cut off from doc on the way
    for _ in range(draw(st.integers(1, 3))):
        target = draw(st.sampled_from(targets))
        key = draw(st.sampled_from(sorted(target) + ["extra"]))
        if draw(st.booleans()):
            target.pop(key, None)
        else:
            target[key] = draw(JSON)
    return doc


def _read_layout_text(data):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d, "layout.json")
        path.write_bytes(data)
        for read in (load_layout, lambda p: read_json(p, "layout"), lambda p: read_json(p, "model")):
            try:
                read(path)
            except MagpipeError as exc:
                assert "\n" not in str(exc)


@FUZZ
@given(JSON | layout_docs())
def test_layout_random_json(doc):
    _read_layout_text(json.dumps(doc).encode())


@FUZZ
@given(mutations(LAYOUT.to_json().encode()))
def test_layout_mutated_bytes(blob):
    _read_layout_text(blob)


# -- cases the fuzzing found in the readers outside ingest (now fixed there) -----------------


@pytest.mark.parametrize("meta", [b"[1]", b'"log"', b"3"])
def test_read_log_metadata_not_an_object(tmp_path, meta):
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({"t_s": [0.0, 1.0]}).replace_schema_metadata({b"magpipe": meta})
    pq.write_table(table, tmp_path / "log.parquet")
    with pytest.raises(MagpipeError):
        read_log(tmp_path / "log.parquet")


def test_read_json_deep_nesting(tmp_path):
    path = tmp_path / "layout.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(MagpipeError):
        load_layout(path)


# -- every numeric CLI option: a finite number in its range, or a usage error (issue 14) ------


def _numeric_options():
    out = []
    for name, cmd in sorted(main.commands.items()):
        for p in cmd.params:
            if isinstance(p.type, click.types.FloatParamType | click.types.IntParamType):
                out.append((name, p.opts[0]))
    return out


def _required_args(cmd):
    args = []
    for p in cmd.params:
        if not p.required:
            continue
        value = p.type.choices[0] if isinstance(p.type, click.Choice) else "a.parquet"
        args += [value] if isinstance(p, click.Argument) else [p.opts[0], value]
    return args


def _param(name, opt):
    return next(p for p in main.commands[name].params if p.opts[0] == opt)


def test_every_numeric_option_has_a_range_type():
    opts = _numeric_options()
    assert len(opts) > 40  # simulate, estimate, report, ... all found
    for name, opt in opts:
        typ = _param(name, opt).type
        assert isinstance(typ, Real | click.IntRange), f"{name} {opt}: {typ!r} takes nan or any number"


def _accepts(typ, text):
    """Whether ``text`` should be accepted: a finite number of the right kind inside the range."""
    import math

    try:
        v = int(text) if isinstance(typ, click.IntRange) else float(text)
    except ValueError:
        return False
    if isinstance(v, float) and not math.isfinite(v):
        return False
    if getattr(typ, "nonzero", False) and v == 0:
        return False
    lo, hi = typ.min, typ.max
    if lo is not None and (v < lo or (typ.min_open and v == lo)):
        return False
    return not (hi is not None and (v > hi or (typ.max_open and v == hi)))


NUMBER_TEXT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(2**70), 2**70).map(str),
    st.sampled_from(["nan", "NaN", "inf", "-inf", "Infinity", "1e309", "-0", "0", "1", "0.5", "", " 3"]),
    st.text(alphabet="0123456789.-+eEinfa ", max_size=8),
)


@pytest.mark.parametrize(("name", "opt"), _numeric_options())
def test_numeric_option_fuzz(name, opt):
    import math

    cmd = main.commands[name]
    typ = _param(name, opt).type
    base = _required_args(cmd)

    def parse(text):
        try:
            with cmd.make_context(name, [*base, opt, text]) as ctx:
                return True, ctx.params[_param(name, opt).name]
        except click.UsageError as exc:  # BadParameter: click prints it and exits 2
            assert exc.exit_code == 2
            return False, None

    for text in ("nan", "inf", "-inf"):
        assert parse(text) == (False, None), f"{name} {opt} {text}"

    @settings(max_examples=25, deadline=None, derandomize=True, database=None)
    @given(NUMBER_TEXT)
    def run(text):
        ok, value = parse(text)
        assert ok == _accepts(typ, text), f"{name} {opt} {text!r}"
        if ok:
            assert math.isfinite(value)

    run()
