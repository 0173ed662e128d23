"""ingest: CSV, Parquet and MCAP raw logs round-trip to the same canonical log; bad input
gets one line naming file, row and column, and leaves no file behind."""

from __future__ import annotations

import io
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from magpipe.errors import FormatError, InputError, MagpipeError
from magpipe.ingest import IngestResult, ingest
from magpipe.io.log import read_log
from magpipe.layout import load_layout

LAYOUT = load_layout("kawato3")
CHANNELS = LAYOUT.channels
REF = ("x_mm", "y_mm", "theta_rad")
N = 257
SCHEMA = Path(__file__).parent.parent / "schemas" / "ingest-mcap.schema.json"


@pytest.fixture(scope="module")
def data():
    """Synthetic samples: irregular increasing t_s, readings with some NaN, reference."""
    rng = np.random.default_rng(7)
    t = np.cumsum(rng.uniform(0.5e-3, 2e-3, N))
    readings = rng.normal(0.0, 0.5, (N, len(CHANNELS)))
    readings[3, 0] = np.nan
    readings[10:13, 4] = np.nan
    readings[N - 1, 5] = np.nan
    ref = {
        "x_mm": rng.uniform(-50, 50, N),
        "y_mm": rng.uniform(-50, 50, N),
        "theta_rad": rng.uniform(-0.2, 0.2, N),
    }
    return t, readings, ref


def expected_nan_counts(readings):
    return {c: int(np.isnan(readings[:, j]).sum()) for j, c in enumerate(CHANNELS)}


def cell(v, decimal="."):
    return "" if np.isnan(v) else repr(float(v)).replace(".", decimal)


def write_csv(path, data, sep=",", decimal=".", names=None, t=None, readings=None):
    t0, r0, ref = data
    t = t0 if t is None else t
    readings = r0 if readings is None else readings
    names = names or ["t_s", *CHANNELS, *REF]
    with open(path, "w", newline="") as fh:
        fh.write(sep.join(names) + "\n")
        for i in range(len(t)):
            cells = [t[i], *readings[i], *(ref[k][i] for k in REF)]
            fh.write(sep.join(cell(v, decimal) for v in cells) + "\n")
    return path


def write_parquet(path, data, t=None):
    import pyarrow as pa
    import pyarrow.parquet as pq

    t0, readings, ref = data
    cols = {"t_s": t0 if t is None else t}
    cols.update({c: readings[:, j] for j, c in enumerate(CHANNELS)})
    cols.update(ref)
    cols["note"] = ["x"] * len(cols["t_s"])  # a non-numeric column nobody asked for
    pq.write_table(pa.table(cols), path, row_group_size=100)
    return path


def mcap_messages(data, t=None, time_field="t_s"):
    t0, readings, ref = data
    t = t0 if t is None else t
    for i in range(len(t)):
        msg = {} if time_field is None else {time_field: float(t[i])}
        msg.update(
            {c: None if np.isnan(readings[i, j]) else float(readings[i, j]) for j, c in enumerate(CHANNELS)}
        )
        msg.update({k: float(ref[k][i]) for k in REF})
        yield int(round(t[i] * 1e9)), msg


def write_mcap(path, messages, topic="/hall", encoding="json", extra=None):
    from mcap.writer import Writer

    schema = SCHEMA.read_bytes()
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(name="hall", encoding="jsonschema", data=schema)
        cid = w.register_channel(topic=topic, message_encoding=encoding, schema_id=sid)
        other = (
            w.register_channel(topic="/other", message_encoding="protobuf", schema_id=0) if extra else None
        )
        for k, (log_time, msg) in enumerate(messages):
            data = msg if isinstance(msg, bytes) else json.dumps(msg).encode()
            w.add_message(cid, log_time=log_time, data=data, publish_time=log_time, sequence=k)
            if other is not None:
                w.add_message(other, log_time=log_time, data=b"\x08\x01", publish_time=log_time)
        w.finish()
    return path


def check_log(path, data, result=None):
    t, readings, ref = data
    log = read_log(path)
    np.testing.assert_array_equal(log.t_s, t)
    np.testing.assert_array_equal(log.readings_v, readings)
    assert sorted(log.reference) == sorted(REF)
    for k in REF:
        np.testing.assert_array_equal(log.reference[k], ref[k])
    if result is not None:
        assert isinstance(result, IngestResult)
        assert result.rows == len(t)
        assert result.channels == CHANNELS
        assert result.reference == REF
        assert result.nan_counts == expected_nan_counts(readings)
    return log


def only(tmp_path, *names):
    """The folder holds exactly these files: no output, no stray temp file."""
    assert sorted(os.listdir(tmp_path)) == sorted(names)


# -- round trips -----------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["csv", "csv-semicolon", "csv-tab", "csv-spaces", "parquet", "mcap"])
def test_every_format_gives_the_same_log(tmp_path, data, kind):
    raw = tmp_path / "raw"
    if kind == "csv":
        write_csv(raw, data)
    elif kind == "csv-semicolon":
        write_csv(raw, data, sep=";", decimal=",")
    elif kind == "csv-tab":
        write_csv(raw, data, sep="\t")
    elif kind == "csv-spaces":
        write_csv(raw, data, sep="   ")
        text = raw.read_text().replace("      ", "   nan   ")  # aligned text has no empty cells
        raw.write_text(text.replace("\n   ", "\nnan   ").replace("   \n", "   nan\n"))
    elif kind == "parquet":
        write_parquet(raw, data)
    else:
        write_mcap(raw, mcap_messages(data))
    out = tmp_path / "log.parquet"
    result = ingest(raw, "kawato3", out)
    assert result.source_format == kind.split("-")[0]
    log = check_log(out, data, result)
    assert log.meta["source"]["format"] == result.source_format
    assert log.layout == LAYOUT
    only(tmp_path, "raw", "log.parquet")


def test_mcap_log_time_and_other_channels(tmp_path, data):
    t, readings, ref = data
    raw = write_mcap(tmp_path / "raw.mcap", mcap_messages(data, time_field=None), extra=True)
    result = ingest(raw, LAYOUT, tmp_path / "log.parquet")
    log = read_log(tmp_path / "log.parquet")
    np.testing.assert_allclose(log.t_s, t, rtol=0, atol=1e-9)  # log_time is whole ns
    np.testing.assert_array_equal(log.readings_v, readings)
    assert result.notes == (f"skipped {N} MCAP messages of other topics",)
    assert log.meta["source"]["time"] == {"column": "log_time", "unit": "ns"}


def test_mcap_topic_nested_fields_and_map(tmp_path, data):
    t, readings, ref = data
    msgs = [
        (lt, {"time_ms": m["t_s"] * 1e3, "hall": {c: m[c] for c in CHANNELS}, "x_mm": m["x_mm"]})
        for lt, m in mcap_messages(data)
    ]
    raw = write_mcap(tmp_path / "raw.mcap", msgs, topic="/hall")
    out = tmp_path / "log.parquet"
    ingest(
        raw, "kawato3", out, time_col="time_ms", time_unit="ms", mapping=["B_x=hall.B_x"], topic="/hall"
    )  # the rest match as hall.<name>
    log = read_log(out)
    np.testing.assert_array_equal(log.t_s, np.array([m[1]["time_ms"] for m in msgs]) / 1e3)
    np.testing.assert_array_equal(log.readings_v, readings)
    assert list(log.reference) == ["x_mm"]
    with pytest.raises(FormatError) as err:
        ingest(raw, "kawato3", out, topic="/nothing")
    assert str(err.value) == f"{raw}: no messages on topic /nothing; topics: /hall (json)"


def test_map_time_unit_and_scale(tmp_path, data):
    t, readings, ref = data
    t_ms = np.round(t * 1e6) / 1e3
    mv = readings * 1e3
    names = ["time", *(f"ch{j}" for j in range(len(CHANNELS))), "X", "Y", "TH"]
    raw = write_csv(tmp_path / "raw.csv", data, names=names, t=t_ms, readings=mv)
    mapping = {c: f"ch{j}" for j, c in enumerate(CHANNELS)}
    mapping.update({"x_mm": "X", "y_mm": "Y", "theta_rad": "TH"})
    out = tmp_path / "log.parquet"
    result = ingest(raw, "kawato3", out, mapping=mapping, time_unit="ms", scale=0.001)
    log = read_log(out)
    np.testing.assert_array_equal(log.t_s, t_ms / 1000)
    np.testing.assert_array_equal(log.readings_v, mv * 0.001)
    np.testing.assert_array_equal(log.reference["x_mm"], ref["x_mm"])  # not scaled
    assert result.nan_counts == expected_nan_counts(readings)
    assert result.columns["A_x"] == "ch0" and result.columns["t_s"] == "time"
    # the same as NAME=COLUMN strings, as the CLI passes them
    ingest(
        raw,
        "kawato3",
        out,
        mapping=[f"{k}={v}" for k, v in mapping.items()],
        time_col="time",
        time_unit="ms",
        scale="0.001",
    )
    np.testing.assert_array_equal(read_log(out).readings_v, mv * 0.001)


class FakeStdin:
    def __init__(self, data):
        self.buffer = io.BufferedReader(io.BytesIO(data))

    def isatty(self):
        return False


@pytest.mark.parametrize("kind", ["csv", "parquet", "mcap"])
def test_stdin(tmp_path, data, monkeypatch, kind):
    src = tmp_path / "src"
    {
        "csv": lambda: write_csv(src, data),
        "parquet": lambda: write_parquet(src, data),
        "mcap": lambda: write_mcap(src, mcap_messages(data)),
    }[kind]()
    monkeypatch.setattr(sys, "stdin", FakeStdin(src.read_bytes()))
    result = ingest("-", "kawato3", tmp_path / "log.parquet")
    assert result.source == "<stdin>" and result.source_format == kind
    check_log(tmp_path / "log.parquet", data, result)


def test_stdin_bad_row_is_named(tmp_path, monkeypatch):
    monkeypatch.setattr(
        sys, "stdin", FakeStdin(b"t_s,A_x,A_y,B_x,B_y,C_x,C_y\n0,1,2,3,4,5,6\n1,1,2,3,4,5,six\n")
    )
    with pytest.raises(InputError) as err:
        ingest("-", "kawato3", tmp_path / "log.parquet")
    assert str(err.value) == (
        "<stdin> row 2, column C_y: expected a number or an empty cell; got 'six' (line 3)"
    )
    only(tmp_path)


def test_summary(tmp_path, data):
    raw = write_csv(tmp_path / "raw.csv", data)
    result = ingest(raw, "kawato3", tmp_path / "log.parquet")
    text = result.summary()
    assert text.splitlines()[0].startswith(f"ingested {N} rows of {raw} (csv) into ")
    assert "empty/NaN readings: A_x 1, C_x 3, C_y 1" in text
    assert "reference x_mm, y_mm, theta_rad" in text


def test_blank_lines_and_spaces(tmp_path):
    raw = tmp_path / "raw.csv"
    raw.write_text("t_s, A_x, A_y, B_x, B_y, C_x, C_y\n\n0, 1, 2, 3, 4, 5, NA\n\n0.5,1 , 2,3,4,5,6\n,,,,,,\n")
    result = ingest(raw, "kawato3", tmp_path / "log.parquet")
    assert result.rows == 2 and result.nan_counts["C_y"] == 1
    assert result.notes == ("skipped 3 blank lines",)
    # rows still count every line after the header
    raw.write_text("t_s,A_x,A_y,B_x,B_y,C_x,C_y\n\n0,1,2,3,4,5,6\n\n0,1,2,3,4,5,6\n")
    with pytest.raises(InputError) as err:
        ingest(raw, "kawato3", tmp_path / "log.parquet")
    assert str(err.value) == (f"{raw} row 4, column t_s: t_s must increase; got 0 after 0 (line 5)")
    raw.write_text("t_s,A_x,A_y,B_x,B_y,C_x,C_y\n0,1,2,3,4,5,6\n   \n")
    with pytest.raises(FormatError) as err:
        ingest(raw, "kawato3", tmp_path / "log.parquet")
    assert str(err.value) == (
        f"{raw} row 2, column A_x: expected 7 fields like the header; got 1 (line 3: only spaces)"
    )
    only(tmp_path, "raw.csv", "log.parquet")  # the first, good run's


def test_parquet_types(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    n = 5
    cols = {
        "timestamp": pa.array(np.arange(n) * 1250, pa.timestamp("us")),
        **{c: pa.array(np.arange(n) + j, pa.int32()) for j, c in enumerate(CHANNELS)},
    }
    cols["C_y"] = pa.array(["1.5", "", None, " 2", "3e-3"])
    pq.write_table(pa.table(cols), tmp_path / "raw.parquet")
    result = ingest(tmp_path / "raw.parquet", "kawato3", tmp_path / "log.parquet")
    log = read_log(tmp_path / "log.parquet")
    np.testing.assert_array_equal(log.t_s, np.arange(n) * 1.25e-3)
    np.testing.assert_array_equal(log.readings_v[:, 0], np.arange(n))
    np.testing.assert_array_equal(log.readings_v[:, 5], [1.5, np.nan, np.nan, 2, 3e-3])
    assert result.nan_counts["C_y"] == 2
    cols["C_y"] = pa.array([True] * n)
    pq.write_table(pa.table(cols), tmp_path / "raw.parquet")
    with pytest.raises(
        FormatError,
        match=r"raw.parquet column C_y: expected a numeric "
        r"column; got bool$",
    ):
        ingest(tmp_path / "raw.parquet", "kawato3", tmp_path / "log.parquet")
    cols["C_y"] = pa.array(["1", "2", "3", "four", "5"])
    pq.write_table(pa.table(cols), tmp_path / "raw.parquet")
    with pytest.raises(
        InputError,
        match=r"raw.parquet row 4, column C_y: expected a number or "
        r"an empty cell; got 'four'$",
    ):
        ingest(tmp_path / "raw.parquet", "kawato3", tmp_path / "log.parquet")


# -- bad input: one line naming file, row and column; nothing left behind -------------------

H = "t_s,A_x,A_y,B_x,B_y,C_x,C_y,x_mm\n"


def row(t, a="1"):
    return f"{t},{a},2,3,4,5,6,7\n"


BAD_CSV = [
    (
        "ragged-short",
        H + row(0) + "0.1,1,2,3\n",
        FormatError,
        "row 2, column B_y: expected 8 fields like the header; got 4 (line 3)",
    ),
    (
        "ragged-long",
        H + row(0) + "0.1,1,2,3,4,5,6,7,8\n",
        FormatError,
        "row 2: expected 8 fields like the header; got 9 (line 3)",
    ),
    (
        "non-numeric",
        H + row(0) + row(0.1) + row(0.2, "1.2.3"),
        InputError,
        "row 3, column A_x: expected a number or an empty cell; got '1.2.3' (line 4)",
    ),
    (
        "infinite",
        H + row(0) + row(0.1, "-inf"),
        InputError,
        "row 2, column A_x: expected a finite number or an empty cell; got -inf (line 3)",
    ),
    (
        "missing-channel",
        "t_s,A_x,A_y,B_x,B_y,C_x\n0,1,2,3,4,5\n",
        InputError,
        "column C_y: missing channel column C_y (layout kawato3); the columns are t_s, "
        "A_x, A_y, B_x, B_y, C_x; map one with --map C_y=COLUMN",
    ),
    (
        "no-time",
        "A_x,A_y,B_x,B_y,C_x,C_y\n1,2,3,4,5,6\n",
        InputError,
        "no time column: expected one of t_s, t, time, timestamp (or give --time-col); "
        "the columns are A_x, A_y, B_x, B_y, C_x, C_y",
    ),
    (
        "time-equal",
        H + row(0) + row(0.5125) + row(0.5125),
        InputError,
        "row 3, column t_s: t_s must increase; got 0.5125 after 0.5125 (line 4)",
    ),
    (
        "time-back",
        H + row(0) + row(2) + row(1),
        InputError,
        "row 3, column t_s: t_s must increase; got 1 after 2 (line 4)",
    ),
    (
        "time-empty",
        H + row(0) + row(""),
        InputError,
        "row 2, column t_s: t_s is empty; every sample needs a time (line 3)",
    ),
    (
        "time-nan",
        H + row(0) + row("NaN"),
        InputError,
        "row 2, column t_s: t_s is empty; every sample needs a time (line 3)",
    ),
    (
        "binary",
        "\x00\x01\x02\x03garbage\n",
        FormatError,
        "binary data, not CSV text (a NUL byte on line 1); expected a CSV, Parquet or MCAP file",
    ),
    (
        "not-utf8",
        "\udcff\udcfe\udc89garbage\n",
        FormatError,
        "not UTF-8 text (byte 0xff at offset 0); expected a CSV, Parquet or MCAP file",
    ),
    (
        "latin-1-cell",
        H + row(0) + "0.1,1,\udce9,3,4,5,6,7\n",
        FormatError,
        "row 2, column A_y: not UTF-8 text (line 3); a CSV file must be UTF-8",
    ),
    ("empty", "", FormatError, "empty file; expected a CSV header row, or a Parquet or MCAP file"),
    ("header-only", H, InputError, "no data rows after the header"),
    (
        "no-header",
        row(0) + row(1),
        FormatError,
        "line 1 must be a header row naming the columns (e.g. t_s,A_x,...); got numbers: '0,1,2,3,4,5,6,7'",
    ),
    (
        "duplicate-column",
        "t_s,A_x,A_x,A_y,B_x,B_y,C_x,C_y\n0,1,1,2,3,4,5,6\n",
        FormatError,
        "column A_x: duplicate column name 'A_x' in the header (line 1)",
    ),
    (
        "gzip",
        "\x1f\udc8b\x08\x00rest",
        FormatError,
        "gzip-compressed; decompress it first, e.g. gunzip -c FILE | magpipe ingest - ...",
    ),
]


@pytest.mark.parametrize("name,text,exc,message", BAD_CSV, ids=[c[0] for c in BAD_CSV])
def test_bad_csv(tmp_path, name, text, exc, message):
    raw = tmp_path / "log.csv"
    raw.write_bytes(text.encode("utf-8", errors="surrogateescape"))
    with pytest.raises(exc) as err:
        ingest(raw, "kawato3", tmp_path / "out.parquet")
    sep = " " if message.startswith(("row ", "column ")) else ": "
    assert str(err.value) == f"{raw}{sep}{message}"
    assert "\n" not in str(err.value)
    only(tmp_path, "log.csv")


def test_failure_keeps_an_older_output(tmp_path):
    raw = tmp_path / "log.csv"
    raw.write_text(H + row(0) + row(0))
    out = tmp_path / "out.parquet"
    out.write_bytes(b"older")
    with pytest.raises(InputError):
        ingest(raw, "kawato3", out)
    assert out.read_bytes() == b"older"
    only(tmp_path, "log.csv", "out.parquet")


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"time_unit": "sec"}, "--time-unit: expected one of s, ms, us, ns; got 'sec'"),
        ({"scale": "x"}, "--scale: expected a number; got 'x'"),
        ({"scale": 0}, "--scale: expected a finite non-zero number; got 0"),
        (
            {"mapping": {"Q_x": "ch0"}},
            "--map Q_x=ch0: Q_x is neither a channel of layout kawato3 "
            "(A_x, A_y, B_x, B_y, C_x, C_y) nor a reference column "
            "(x_mm, y_mm, theta_rad, z_mm) nor t_s",
        ),
        ({"mapping": ["A_x"]}, "--map: expected NAME=COLUMN (e.g. A_x=ch0); got 'A_x'"),
        (
            {"mapping": {"A_x": "ch9"}},
            "{raw} column ch9: no column ch9 (from --map A_x=ch9); the "
            "columns are t_s, A_x, A_y, B_x, B_y, C_x, C_y, x_mm",
        ),
        (
            {"time_col": "clock"},
            "{raw} column clock: no time column clock (--time-col); the columns "
            "are t_s, A_x, A_y, B_x, B_y, C_x, C_y, x_mm",
        ),
    ],
)
def test_bad_options(tmp_path, kwargs, message):
    raw = tmp_path / "log.csv"
    raw.write_text(H + row(0))
    with pytest.raises(InputError) as err:
        ingest(raw, "kawato3", tmp_path / "out.parquet", **kwargs)
    assert str(err.value) == message.format(raw=raw)
    only(tmp_path, "log.csv")


def test_output_must_not_be_the_input(tmp_path):
    raw = tmp_path / "log.csv"
    raw.write_text(H + row(0))
    with pytest.raises(InputError, match="output would overwrite the input"):
        ingest(raw, "kawato3", raw)
    assert raw.read_text() == H + row(0)


def test_missing_and_folder_input(tmp_path):
    with pytest.raises(FormatError, match=r"nope.csv: no such file$"):
        ingest(tmp_path / "nope.csv", "kawato3", tmp_path / "out.parquet")
    with pytest.raises(FormatError, match="is a folder"):
        ingest(tmp_path, "kawato3", tmp_path / "out.parquet")
    only(tmp_path)


def test_bad_mcap(tmp_path, data):
    out = tmp_path / "out.parquet"
    good = write_mcap(tmp_path / "good.mcap", mcap_messages(data))
    blob = good.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(FormatError) as err:
        ingest(cut, "kawato3", out)
    assert str(err.value).startswith(f"{cut}: damaged or truncated MCAP file")
    assert "\n" not in str(err.value)

    def msgs(bad_row, value):
        for k, (lt, m) in enumerate(mcap_messages(data)):
            yield lt, (value if k == bad_row else m)

    cases = [
        (msgs(4, b"[1, 2]"), "row 5: expected a JSON object per message; got list"),
        (
            msgs(4, b"{not json"),
            "row 5: message is not JSON (Expecting property name enclosed in double quotes: line 1...)",
        ),
        (
            msgs(4, {"t_s": 0.5, **{c: "1.5" for c in CHANNELS}}),
            'row 5, column A_x: expected a number or null; got "1.5"',
        ),
        (msgs(4, {"t_s": None, "A_x": 1}), "row 5, column t_s: the time field t_s is null"),
        (
            msgs(4, {"t_s": 9.0, "A_x": 1}),
            f"row 6, column t_s: t_s must increase; got {float(data[0][5])!r} after 9.0",
        ),
        (
            msgs(4, {"t_s": 9.0, "status": "ok"}),
            "row 5: message on topic /hall has none of the fields A_x, A_y, B_x, B_y, C_x, C_y, "
            "x_mm, y_mm, theta_rad; give the topic of the Hall samples",
        ),
        (
            msgs(0, {"t_s": 0.0, "A_x": 1}),
            "column A_y: missing channel field A_y (layout "
            "kawato3); the fields of topic /hall are t_s, A_x; map one with "
            "--map A_y=FIELD",
        ),
    ]
    for k, (messages, message) in enumerate(cases):
        raw = write_mcap(tmp_path / f"bad{k}.mcap", messages)
        with pytest.raises(MagpipeError) as err:
            ingest(raw, "kawato3", out)
        assert str(err.value) == f"{raw} {message}"
    assert not out.exists()
    assert not [f for f in os.listdir(tmp_path) if not f.endswith(".mcap")]


def test_damaged_parquet(tmp_path, data):
    good = write_parquet(tmp_path / "good.parquet", data)
    blob = good.read_bytes()
    (tmp_path / "cut.parquet").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(FormatError, match=r"cut.parquet: not a readable Parquet file \("):
        ingest(tmp_path / "cut.parquet", "kawato3", tmp_path / "out.parquet")
    only(tmp_path, "good.parquet", "cut.parquet")


# -- batches ---------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["csv", "parquet", "mcap"])
@pytest.mark.parametrize("bad", [9, 10, 11])  # last row of batch 2, first of 3, second of 3
def test_time_order_across_batch_edges(tmp_path, data, kind, bad):
    t = data[0].copy()
    t[bad - 1] = t[bad - 2]  # 1-based row `bad` repeats the row before it
    raw = tmp_path / "raw"
    {
        "csv": lambda: write_csv(raw, data, t=t),
        "parquet": lambda: write_parquet(raw, data, t=t),
        "mcap": lambda: write_mcap(raw, mcap_messages(data, t=t)),
    }[kind]()
    with pytest.raises(InputError) as err:
        ingest(raw, "kawato3", tmp_path / "log.parquet", batch_rows=5)
    where = f" (line {bad + 1})" if kind == "csv" else ""
    assert str(err.value) == (
        f"{raw} row {bad}, column t_s: t_s must increase; "
        f"got {float(t[bad - 1])!r} after {float(t[bad - 2])!r}{where}"
    )
    only(tmp_path, "raw")


@pytest.mark.parametrize("kind", ["csv", "parquet", "mcap"])
def test_small_batches_same_log(tmp_path, data, kind):
    raw = tmp_path / "raw"
    {
        "csv": lambda: write_csv(raw, data),
        "parquet": lambda: write_parquet(raw, data),
        "mcap": lambda: write_mcap(raw, mcap_messages(data)),
    }[kind]()
    result = ingest(raw, "kawato3", tmp_path / "log.parquet", batch_rows=7)
    check_log(tmp_path / "log.parquet", data, result)


def test_mcap_schema_describes_the_messages(data):
    import jsonschema

    schema = json.loads(SCHEMA.read_text())
    validator = jsonschema.Draft202012Validator(schema)
    jsonschema.Draft202012Validator.check_schema(schema)
    for example in schema["examples"]:
        validator.validate(example)
    for _, msg in list(mcap_messages(data))[:20]:
        validator.validate(msg)
    assert not validator.is_valid({"t_s": 0.0, "A_x": "1.5"})
