"""The report as MCAP, for Foxglove: poses, errors, residuals, raw readings, the caltable.

Channels (JSON messages, each with a JSON Schema; log time = ``t_s`` in integer ns):

- ``/pose/reference``, ``/pose/estimate``: ``foxglove.PoseInFrame`` in frame
  ``magnet_array``, position in metres, orientation a quaternion about z;
- ``/error``: ``magpipe.PoseError`` (err_x_um, err_y_um, err_theta_urad, valid);
- ``/residual``: ``magpipe.Residual`` (residual_rms_v, nis, iterations);
- ``/raw``: ``magpipe.RawReadings`` (the reference log's channels, V);
- ``/caltable``: one ``foxglove.Grid`` of a calibration table (float32 fields).

With several runs the per-run topics get a suffix of the run's index and label,
``/pose/estimate/run1-nls_cal`` (label characters other than letters, digits, ``_``, ``-`` and
``.`` become ``_``), and each channel's metadata holds ``run``, ``label``, ``trajectory`` and
``solver``, so Foxglove shows which run a topic is.  Streams
faster than ``max_rate_hz`` are decimated (the first sample of each 1/max_rate bucket of
t_s, so streams sharing t_s keep the same samples); the ``magpipe`` metadata record says
so.  Chunks are zstd-compressed.
"""

from __future__ import annotations

import base64
import json
import math
from typing import NamedTuple

import numpy as np

from .errors import InputError

__all__ = ["write_report_mcap", "decimate", "POSE_IN_FRAME_SCHEMA", "GRID_SCHEMA", "FRAME_ID"]

FRAME_ID = "magnet_array"

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_VEC3 = {
    "title": "foxglove.Vector3",
    "type": "object",
    "properties": {a: {"type": "number"} for a in "xyz"},
    "required": ["x", "y", "z"],
}
_QUAT = {
    "title": "foxglove.Quaternion",
    "type": "object",
    "properties": {a: {"type": "number"} for a in "xyzw"},
    "required": ["x", "y", "z", "w"],
}
_POSE = {
    "title": "foxglove.Pose",
    "type": "object",
    "properties": {"position": _VEC3, "orientation": _QUAT},
    "required": ["position", "orientation"],
}

# Foxglove's well-known schemas (foxglove-sdk schemas/jsonschema), the fields magpipe writes
POSE_IN_FRAME_SCHEMA = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE},
    "required": ["timestamp", "frame_id", "pose"],
}
_NUMERIC_TYPE = {
    "title": "foxglove.NumericType",
    "oneOf": [
        {"title": t, "const": i}
        for i, t in enumerate(
            ("UNKNOWN", "UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32", "FLOAT32", "FLOAT64")
        )
    ],
}
GRID_SCHEMA = {
    "title": "foxglove.Grid",
    "description": "A 2D grid of data",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": _POSE,
        "column_count": {"type": "integer", "minimum": 0},
        "cell_size": {
            "title": "foxglove.Vector2",
            "type": "object",
            "properties": {"x": {"type": "number"}, "y": {"type": "number"}},
        },
        "row_stride": {"type": "integer", "minimum": 0},
        "cell_stride": {"type": "integer", "minimum": 0},
        "fields": {
            "type": "array",
            "items": {
                "title": "foxglove.PackedElementField",
                "type": "object",
                "properties": {
                    "name": {"type": "string"},
                    "offset": {"type": "integer", "minimum": 0},
                    "type": _NUMERIC_TYPE,
                },
            },
        },
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}
_NUM = {"type": ["number", "null"]}
ERROR_SCHEMA = {
    "title": "magpipe.PoseError",
    "description": "Estimate minus reference; null where the estimate is not finite",
    "type": "object",
    "properties": {"err_x_um": _NUM, "err_y_um": _NUM, "err_theta_urad": _NUM, "valid": {"type": "boolean"}},
    "required": ["err_x_um", "err_y_um", "err_theta_urad", "valid"],
}
RESIDUAL_SCHEMA = {
    "title": "magpipe.Residual",
    "description": "Per-sample fit of the readings: residual rms (V), NIS, solver iterations",
    "type": "object",
    "properties": {"residual_rms_v": _NUM, "nis": _NUM, "iterations": {"type": "integer"}},
    "required": ["residual_rms_v", "nis", "iterations"],
}


def decimate(t_s, max_rate_hz):
    """Indices of the samples to keep so that a stream stays at or below ``max_rate_hz``.

    Keeps everything when the median rate is not above the limit; otherwise the first
    sample of each ``1/max_rate_hz`` bucket of t_s.
    """
    t = np.asarray(t_s, float)
    if max_rate_hz is None or len(t) < 2:
        return np.arange(len(t))
    dt = float(np.median(np.diff(t)))
    if dt > 0 and 1.0 / dt <= max_rate_hz * (1 + 1e-9):
        return np.arange(len(t))
    b = np.floor(t * max_rate_hz + 1e-6)  # sample times on a bucket edge count as on it
    return np.flatnonzero(np.concatenate([[True], np.diff(b) > 0]))


def _ns(t_s):
    t = np.asarray(t_s, float)
    if t.size and t.min() < 0:
        raise InputError(f"MCAP log times are unsigned; t_s starts at {t.min()!r} s")
    return np.round(t * 1e9).astype(np.int64)


def _f(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _stamp(ns):
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


def _pose_msg(ns, x_mm, y_mm, th):
    return {
        "timestamp": _stamp(ns),
        "frame_id": FRAME_ID,
        "pose": {
            "position": {"x": x_mm * 1e-3, "y": y_mm * 1e-3, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(th / 2), "w": math.cos(th / 2)},
        },
    }


def _raw_schema(channels):
    return {
        "title": "magpipe.RawReadings",
        "description": "Raw Hall readings of the reference log, V (null = missing)",
        "type": "object",
        "properties": {c: _NUM for c in channels},
        "required": list(channels),
    }


def _read_caltable(path):
    """A calibration table Parquet as a grid: (origin_mm, cell_mm, (ny, nx) per field)."""
    import pyarrow.parquet as pq

    try:
        tab = pq.read_table(str(path))
    except Exception as exc:  # noqa: BLE001 - pyarrow raises several types for a bad file
        raise InputError(f"not a readable Parquet calibration table ({exc})", path=path) from None
    cols = {}
    for name in tab.column_names:
        arr = tab.column(name).to_numpy(zero_copy_only=False)
        if np.issubdtype(arr.dtype, np.number) or arr.dtype == bool:
            cols[name] = arr.astype(float)
    if len(tab) == 0 or not ({"x_mm", "y_mm"} <= cols.keys()):
        raise InputError(
            f"a calibration table needs rows with x_mm, y_mm (cell centres); "
            f"got columns {', '.join(tab.column_names) or 'none'}",
            path=path,
        )
    x, y = cols["x_mm"], cols["y_mm"]

    def step(v):
        u = np.unique(np.round(v[np.isfinite(v)], 9))
        d = np.diff(u)
        return float(np.min(d[d > 1e-9])) if d.size and (d > 1e-9).any() else 1.0

    cx, cy = step(x), step(y)
    ix = cols["ix"].astype(int) if "ix" in cols else np.round((x - np.nanmin(x)) / cx).astype(int)
    iy = cols["iy"].astype(int) if "iy" in cols else np.round((y - np.nanmin(y)) / cy).astype(int)
    ix, iy = ix - ix.min(), iy - iy.min()
    nx, ny = int(ix.max()) + 1, int(iy.max()) + 1
    x0 = float(np.nanmin(x - ix * cx)) - cx / 2
    y0 = float(np.nanmin(y - iy * cy)) - cy / 2
    fields = {}
    for name, v in cols.items():
        if name in ("ix", "iy", "x_mm", "y_mm"):
            continue
        s = np.zeros((ny, nx))
        n = np.zeros((ny, nx))
        ok = np.isfinite(v)
        np.add.at(s, (iy[ok], ix[ok]), v[ok])  # several rows per cell (e.g. theta) are averaged
        np.add.at(n, (iy[ok], ix[ok]), 1)
        with np.errstate(invalid="ignore"):
            fields[name] = np.where(n > 0, s / np.maximum(n, 1), np.nan)
    return (x0, y0), (cx, cy), fields


def _grid_msg(ns, origin_mm, cell_mm, fields):
    names = list(fields)
    ny, nx = next(iter(fields.values())).shape if fields else (0, 0)
    packed = (
        np.stack([fields[n].astype("<f4") for n in names], axis=-1) if names else np.zeros((ny, nx, 0), "<f4")
    )
    return {
        "timestamp": _stamp(ns),
        "frame_id": FRAME_ID,
        "pose": {
            "position": {"x": origin_mm[0] * 1e-3, "y": origin_mm[1] * 1e-3, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        },
        "column_count": int(nx),
        "cell_size": {"x": cell_mm[0] * 1e-3, "y": cell_mm[1] * 1e-3},
        "row_stride": int(nx * 4 * len(names)),
        "cell_stride": int(4 * len(names)),
        "fields": [{"name": n, "offset": 4 * i, "type": 7} for i, n in enumerate(names)],
        "data": base64.b64encode(np.ascontiguousarray(packed).tobytes()).decode("ascii"),
    }


def _topic_part(label):
    """A run label as a topic path component: letters, digits, _ - . kept, others _."""
    import re

    return re.sub(r"[^A-Za-z0-9_.-]", "_", str(label)) or "run"


class _Stream(NamedTuple):
    """One topic's messages: the samples kept and how to build each one's message."""

    topic: str
    schema: str
    ns: np.ndarray  # (K,) int64 log times of the kept samples, ns
    keep: np.ndarray  # (K,) their sample indices
    build: object  # (sample index, ns) -> message dict, or None to skip the sample
    samples: int  # before decimation
    rate_hz: float | None  # the source's median rate
    meta: dict  # channel metadata


def _stream(topic, schema, t_s, build, max_rate_hz, meta=None):
    keep = decimate(t_s, max_rate_hz)
    dt = np.median(np.diff(t_s)) if len(t_s) > 1 else 0.0
    rate = float(1 / dt) if dt > 0 else None
    return _Stream(topic, schema, _ns(np.asarray(t_s)[keep]), keep, build, len(t_s), rate, meta or {})


def _reference_streams(log, runs, max_rate_hz):
    """The reference pose and the raw readings over the runs' span (with the raw schema)."""
    t_lo = min(float(r.cols["t_s"][0]) for r in runs)
    t_hi = max(float(r.cols["t_s"][-1]) for r in runs)
    i0, i1 = np.searchsorted(log.t_s, [t_lo, t_hi], side="left")
    sl = slice(int(i0), int(i1) + 1)
    lt, ref = log.t_s[sl], {k: v[sl] for k, v in log.reference.items()}
    rth = ref.get("theta_rad", np.zeros(len(lt)))
    raw = log.readings_v[sl]
    ch = list(log.layout.channels)
    streams = [
        _stream(
            "/pose/reference",
            "foxglove.PoseInFrame",
            lt,
            lambda i, ns: _pose_msg(ns, ref["x_mm"][i], ref["y_mm"][i], rth[i]),
            max_rate_hz,
        ),
        _stream(
            "/raw",
            "magpipe.RawReadings",
            lt,
            lambda i, ns: {c: _f(raw[i, k]) for k, c in enumerate(ch)},
            max_rate_hz,
        ),
    ]
    return streams, _raw_schema(ch)


def _run_streams(r, multi, max_rate_hz):
    """A run's estimated pose, its error (with a reference) and its residuals."""
    sfx = f"/run{r.index}-{_topic_part(r.label)}" if multi else ""
    c = r.cols
    rmeta = {"run": str(r.index), "label": r.label, "trajectory": str(r.path), "solver": r.solver}

    def pose(i, ns):
        if np.isfinite(c["x_mm"][i]) and np.isfinite(c["y_mm"][i]):
            return _pose_msg(ns, c["x_mm"][i], c["y_mm"][i], c["theta_rad"][i])
        return None

    def error(i, ns, e=r.err):
        return {
            "err_x_um": _f(e["x"][i]),
            "err_y_um": _f(e["y"][i]),
            "err_theta_urad": _f(e["theta"][i]),
            "valid": bool(c["valid"][i]),
        }

    def residual(i, ns):
        return {
            "residual_rms_v": _f(c["residual_rms_v"][i]),
            "nis": _f(c["nis"][i]),
            "iterations": int(c["iterations"][i]),
        }

    out = [_stream(f"/pose/estimate{sfx}", "foxglove.PoseInFrame", c["t_s"], pose, max_rate_hz, rmeta)]
    if r.err is not None:
        out.append(_stream(f"/error{sfx}", "magpipe.PoseError", c["t_s"], error, max_rate_hz, rmeta))
    out.append(_stream(f"/residual{sfx}", "magpipe.Residual", c["t_s"], residual, max_rate_hz, rmeta))
    return out


def _write_messages(w, streams, ids):
    """Every stream's messages interleaved in log-time order; returns (counts per topic, all ns)."""
    counts = {}
    all_ns = np.concatenate([s.ns for s in streams]) if streams else np.zeros(0, np.int64)
    which = (
        np.concatenate([np.full(len(s.ns), k) for k, s in enumerate(streams)])
        if streams
        else np.zeros(0, int)
    )
    pos = np.concatenate([np.arange(len(s.ns)) for s in streams]) if streams else which
    for j in np.argsort(all_ns, kind="stable"):
        k, p = int(which[j]), int(pos[j])
        s = streams[k]
        msg = s.build(int(s.keep[p]), int(s.ns[p]))
        if msg is None:
            continue
        t = int(s.ns[p])
        w.add_message(
            channel_id=ids[k],
            log_time=t,
            publish_time=t,
            sequence=p,
            data=json.dumps(msg, separators=(",", ":")).encode(),
        )
        counts[s.topic] = counts.get(s.topic, 0) + 1
    return counts, all_ns


def write_report_mcap(path, runs, log=None, *, caltable=None, max_rate_hz=200.0):
    """Write the report MCAP to ``path`` (``-`` for stdout); return what went in.

    Parameters
    ----------
    path : output file, or ``-``
    runs : list of :class:`magpipe.report.RunData` (``err`` set when there is a reference)
    log : the reference :class:`magpipe.io.log.Log`, or None
    caltable : calibration table Parquet (columns x_mm, y_mm cell centres, optional ix, iy,
        and value columns such as err_x_um, err_y_um, count), or None
    max_rate_hz : decimation limit per stream (None: every sample)

    Returns
    -------
    dict: ``messages`` per topic, ``decimated`` (bool), ``source_rate_hz`` per topic
    """
    from mcap.writer import CompressionType, Writer

    from .atomic import atomic_path

    streams, schemas = [], {}
    if log is not None and runs:
        streams, schemas["magpipe.RawReadings"] = _reference_streams(log, runs, max_rate_hz)
    for r in runs:
        streams += _run_streams(r, len(runs) > 1, max_rate_hz)
    grid = None if caltable is None else _read_caltable(caltable)
    schemas.update(
        {
            "foxglove.PoseInFrame": POSE_IN_FRAME_SCHEMA,
            "magpipe.PoseError": ERROR_SCHEMA,
            "magpipe.Residual": RESIDUAL_SCHEMA,
            "foxglove.Grid": GRID_SCHEMA,
        }
    )
    decimated = any(len(s.keep) < s.samples for s in streams)
    with atomic_path(path, suffix=".mcap") as tmp, open(tmp, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library="magpipe")
        sids = {}

        def channel(topic, schema, meta=None):
            if schema not in sids:
                sids[schema] = w.register_schema(
                    name=schema, encoding="jsonschema", data=json.dumps(schemas[schema]).encode()
                )
            return w.register_channel(
                topic=topic, message_encoding="json", schema_id=sids[schema], metadata=meta or {}
            )

        ids = [channel(s.topic, s.schema, s.meta) for s in streams]
        counts, all_ns = _write_messages(w, streams, ids)
        if grid is not None:
            t = int(all_ns.min()) if all_ns.size else 0
            gid = channel("/caltable", "foxglove.Grid", {"source": str(caltable)})
            w.add_message(
                channel_id=gid,
                log_time=t,
                publish_time=t,
                sequence=0,
                data=json.dumps(_grid_msg(t, *grid)).encode(),
            )
            counts["/caltable"] = 1
        rates = {s.topic: s.rate_hz for s in streams}
        w.add_metadata(
            "magpipe",
            {
                "format": "magpipe.report-mcap/1",
                "decimated": "true" if decimated else "false",
                "max_rate_hz": "none" if max_rate_hz is None else f"{max_rate_hz:g}",
                "source_rate_hz": json.dumps(
                    {k: (None if v is None else round(v, 6)) for k, v in rates.items()}
                ),
                "samples": json.dumps({s.topic: s.samples for s in streams}),
                "messages": json.dumps(counts),
                "note": (
                    "decimated for viewing: the first sample of each 1/max_rate_hz interval; "
                    "the report Parquet keeps every sample"
                )
                if decimated
                else "every sample",
                "runs": json.dumps([{"run": r.index, "label": r.label, "trajectory": r.path} for r in runs]),
                "frame_id": FRAME_ID,
            },
        )
        w.finish()
    return {"messages": counts, "decimated": decimated, "source_rate_hz": rates}
