"""`magpipe ingest` of MCAP as robots write it: messages per second, ROS 2 CDR and JSON.

    make bench                       # (this is part of it)
    python benchmarks/ingest.py --messages 48000 --repeat 3

The files: ``--messages`` readings on /hall at 1 kHz (``std_msgs/Header`` + ``float64[] data``
of the six kawato3 channels; ROS 2 written by mcap_ros2's writer, JSON by mcap's with the same
fields) and a reference on /reference at a third of the rate at other times (a
``PoseStamped``-like message: header, pose.position, theta), zstd chunks of 1 MB as the writers
make them (``--encodings`` adds protobuf, by mcap_protobuf's writer, and ROS 1, by
mcap_ros1's).  Ingested with ``--map A_x=/hall:data[0] ... x_mm=/reference:pose.position.x``,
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


def write_protobuf(path, n):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
    from mcap_protobuf.writer import Writer

    pool = descriptor_pool.DescriptorPool()
    pool.AddSerializedFile(timestamp_pb2.DESCRIPTOR.serialized_pb)
    fd = descriptor_pb2.FileDescriptorProto(name="bench.proto", package="bench", syntax="proto3")
    fd.dependency.append("google/protobuf/timestamp.proto")
    F = descriptor_pb2.FieldDescriptorProto
    ts = ".google.protobuf.Timestamp"
    hall = fd.message_type.add(name="Hall")
    hall.field.add(name="stamp", number=1, type=F.TYPE_MESSAGE, type_name=ts)
    hall.field.add(name="data", number=2, type=F.TYPE_DOUBLE, label=F.LABEL_REPEATED)
    point = fd.message_type.add(name="Point")
    for k, name in enumerate("xyz"):
        point.field.add(name=name, number=k + 1, type=F.TYPE_DOUBLE)
    pose = fd.message_type.add(name="Pose")
    pose.field.add(name="position", number=1, type=F.TYPE_MESSAGE, type_name=".bench.Point")
    ref = fd.message_type.add(name="StagePose")
    ref.field.add(name="header", number=1, type=F.TYPE_MESSAGE, type_name=".bench.Hall")
    ref.field.add(name="pose", number=2, type=F.TYPE_MESSAGE, type_name=".bench.Pose")
    ref.field.add(name="theta", number=3, type=F.TYPE_DOUBLE)
    pool.Add(fd)
    Hall = message_factory.GetMessageClass(pool.FindMessageTypeByName("bench.Hall"))
    Ref = message_factory.GetMessageClass(pool.FindMessageTypeByName("bench.StagePose"))
    with open(path, "wb") as fh, Writer(fh) as w:
        for log_time, topic, msg in sorted(_messages(n), key=lambda m: m[0]):
            st = msg["header"]["stamp"]
            if topic == "/hall":
                m = Hall(data=msg["data"])
                m.stamp.seconds, m.stamp.nanos = st["sec"], st["nanosec"]
            else:
                m = Ref(theta=msg["theta"])
                m.header.stamp.seconds, m.header.stamp.nanos = st["sec"], st["nanosec"]
                m.pose.position.x, m.pose.position.y = (
                    msg["pose"]["position"]["x"],
                    msg["pose"]["position"]["y"],
                )
            w.write_message(topic, m, log_time=log_time, publish_time=log_time)


def write_ros1(path, n):
    from mcap_ros1._vendor.genpy import Time, dynamic
    from mcap_ros1.writer import Writer

    header = "=" * 80 + "\nMSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n"
    Hall = dynamic.generate_dynamic("hall_msgs/Hall", "Header header\nfloat64[] data\n" + header)
    text = "Header header\ngeometry_msgs/Pose pose\nfloat64 theta\n" + header + "=" * 80
    text += "\nMSG: geometry_msgs/Pose\ngeometry_msgs/Point position\n" + "=" * 80
    text += "\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
    Ref = dynamic.generate_dynamic("stage_msgs/StagePose", text)
    Hall, Ref = Hall["hall_msgs/Hall"], Ref["stage_msgs/StagePose"]
    with open(path, "wb") as fh:
        w = Writer(fh)
        for log_time, topic, msg in sorted(_messages(n), key=lambda m: m[0]):
            st = msg["header"]["stamp"]
            if topic == "/hall":
                m = Hall(data=msg["data"])
            else:
                m = Ref(theta=msg["theta"])
                m.pose.position.x, m.pose.position.y = (
                    msg["pose"]["position"]["x"],
                    msg["pose"]["position"]["y"],
                )
            m.header.stamp = Time(st["sec"], st["nanosec"])
            w.write_message(topic, m, log_time=log_time)
        w.finish()


WRITERS = {"ros2": ("ROS 2 CDR", write_ros2), "json": ("JSON", write_json)}
WRITERS.update(protobuf=("protobuf", write_protobuf), ros1=("ROS 1", write_ros1))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=48_000, help="readings on /hall")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--encodings", default="ros2,json", help="of ros2, json, protobuf, ros1")
    args = ap.parse_args()
    magpipe = Path(sys.executable).parent / "magpipe"
    with tempfile.TemporaryDirectory(prefix="magpipe-bench-ingest-") as tmp:
        rows = []
        for name in args.encodings.split(","):
            kind, writer = WRITERS[name]
            raw = Path(tmp) / f"{name}.mcap"
            writer(raw, args.messages)
            out = Path(tmp) / "log.parquet"
            kw = {"mapping": MAP, "time_col": "header.stamp"}
            if name == "protobuf":  # its Hall message has the stamp at the top
                kw["time_col"] = ["/hall:stamp", "/reference:header.stamp"]
            ingest(raw, "kawato3", out, **kw)  # imports and first use
            warm = min(
                _timed(lambda raw=raw, out=out, kw=kw: ingest(raw, "kawato3", out, **kw))
                for _ in range(args.repeat)
            )
            cmd = [str(magpipe), "ingest", str(raw), "--layout", "kawato3", "-o", str(out)]
            cmd += [a for m in MAP for a in ("--map", m)]
            cmd += [a for t in _list(kw["time_col"]) for a in ("--time-col", t)]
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


def _list(x):
    return [x] if isinstance(x, str) else list(x)


def _timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


if __name__ == "__main__":
    main()
