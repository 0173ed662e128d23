"""`magpipe ingest` of MCAP as robots write it: messages per second, ROS 2 CDR and JSON.

    make bench                       # (this is part of it)
    python benchmarks/ingest.py --messages 48000 --repeat 3

The files: ``--messages`` readings on /hall at 1 kHz (``std_msgs/Header`` + ``float64[] data``
of the six kawato3 channels; ROS 2 written by mcap_ros2's writer, JSON by mcap's with the same
fields) and a reference on /reference at a third of the rate at other times (a
``PoseStamped``-like message: header, pose.position, theta), zstd chunks of 1 MB as the writers
make them.  Ingested with ``--map A_x=/hall:data[0] ... x_mm=/reference:pose.position.x``,
``--time-col header.stamp``, the reference interpolated to every reading.

Two figures each, readings (rows written) per second:

- warm: ``magpipe.ingest.ingest()`` in a process that has ingested before (best of
  ``--repeat``): reading, decoding, interpolating, checking and writing the log;
- cold: the whole ``magpipe ingest`` command as a user runs it, Python's and the imports'
  start included (best of ``--repeat``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from magpipe.ingest import ingest  # noqa: E402

CHANNELS = ("A_x", "A_y", "B_x", "B_y", "C_x", "C_y")
MAP = [f"{c}=/hall:data[{j}]" for j, c in enumerate(CHANNELS)] + [
    "x_mm=/reference:pose.position.x",
    "y_mm=/reference:pose.position.y",
    "theta_rad=/reference:theta",
]
HALL = (
    "std_msgs/Header header\nfloat64[] data\n"
    + "=" * 80
    + ("\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n")
)
POSE = (
    "std_msgs/Header header\ngeometry_msgs/Pose pose\nfloat64 theta\n"
    + "=" * 80
    + "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    + "=" * 80
    + "\nMSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n"
    + "=" * 80
    + "\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
    + "=" * 80
    + "\nMSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
)
T0_NS = 1_765_000_000 * 10**9


def _messages(n):
    """(log_time, topic, message dict) in log-time order."""
    import numpy as np

    rng = np.random.default_rng(1)
    readings = rng.normal(0, 0.4, (n, len(CHANNELS)))
    for i in range(n):
        ns = T0_NS + i * 1_000_000
        stamp = {"sec": ns // 10**9, "nanosec": ns % 10**9}
        yield (
            ns + 40_000,
            "/hall",
            {"header": {"stamp": stamp, "frame_id": "head"}, "data": readings[i].tolist()},
        )
        if i % 3 == 1:
            r = ns + 370_000
            t = (r - T0_NS) / 1e9
            pose = {
                "position": {"x": 20 * np.sin(t), "y": 15 * np.cos(t), "z": 0.0},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            }
            rstamp = {"sec": r // 10**9, "nanosec": r % 10**9}
            doc = {"header": {"stamp": rstamp, "frame_id": "world"}, "pose": pose, "theta": 0.1 * t}
            yield r + 40_000, "/reference", doc


def write_ros2(path, n):
    from mcap_ros2.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        schemas = {"/hall": w.register_msgdef("hall_msgs/msg/Hall", HALL)}
        schemas["/reference"] = w.register_msgdef("stage_msgs/msg/StagePose", POSE)
        for log_time, topic, msg in sorted(_messages(n), key=lambda m: m[0]):
            w.write_message(topic, schemas[topic], msg, log_time=log_time)
        w.finish()


def write_json(path, n):
    from mcap.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("hall", "jsonschema", b"{}")
        ids = {t: w.register_channel(t, "json", sid) for t in ("/hall", "/reference")}
        for log_time, topic, msg in sorted(_messages(n), key=lambda m: m[0]):
            w.add_message(ids[topic], log_time=log_time, data=json.dumps(msg).encode(), publish_time=log_time)
        w.finish()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=48_000, help="readings on /hall")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    magpipe = Path(sys.executable).parent / "magpipe"
    with tempfile.TemporaryDirectory(prefix="magpipe-bench-ingest-") as tmp:
        rows = []
        for kind, writer in (("ROS 2 CDR", write_ros2), ("JSON", write_json)):
            raw = Path(tmp) / f"{kind.split()[0].lower()}.mcap"
            writer(raw, args.messages)
            out = Path(tmp) / "log.parquet"
            kw = {"mapping": MAP, "time_col": "header.stamp"}
            ingest(raw, "kawato3", out, **kw)  # imports and first use
            warm = min(
                _timed(lambda raw=raw, out=out, kw=kw: ingest(raw, "kawato3", out, **kw))
                for _ in range(args.repeat)
            )
            cmd = [str(magpipe), "ingest", str(raw), "--layout", "kawato3", "-o", str(out)]
            cmd += [a for m in MAP for a in ("--map", m)] + ["--time-col", "header.stamp"]
            env = {**os.environ, "PYTHONWARNINGS": "ignore"}
            run = lambda cmd=cmd, env=env: subprocess.run(cmd, check=True, capture_output=True, env=env)  # noqa: E731
            cold = min(_timed(run) for _ in range(args.repeat))
            size = raw.stat().st_size / 1e6
            rows.append((kind, args.messages, size, warm, cold))
    print(f"ingest of MCAP: {args.messages} readings on /hall + {args.messages // 3} reference messages")
    head = ("encoding", "file MB", "warm s", "warm msg/s", "cold s", "cold msg/s")
    print(f"{head[0]:<10} {head[1]:>8} {head[2]:>8} {head[3]:>11} {head[4]:>8} {head[5]:>11}")
    for kind, n, size, warm, cold in rows:
        print(f"{kind:<10} {size:8.2f} {warm:8.3f} {n / warm:11,.0f} {cold:8.3f} {n / cold:11,.0f}")
    print("(messages/s counts readings written; warm: ingest() in a running process, cold: the command)")


def _timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


if __name__ == "__main__":
    main()
