"""ingest of MCAP as robots write it: files made by each encoding's own writer (mcap_ros2,
mcap_protobuf, mcap_ros1, plain mcap JSON), readings on /hall with header stamps and the
reference on /reference at other times, checked against the values written and the true pose."""

from __future__ import annotations

import json

import numpy as np
import pytest

from magpipe.errors import InputError
from magpipe.ingest import ingest
from magpipe.io.log import read_log
from magpipe.layout import load_layout

CHANNELS = load_layout("kawato3").channels
EPOCH_NS = 1_765_000_000 * 10**9
MAP = [f"{c}=/hall:data[{j}]" for j, c in enumerate(CHANNELS)] + [
    "x_mm=/reference:pose.position.x",
    "y_mm=/reference:pose.position.y",
    "theta_rad=/reference:theta",
]

HALL_MSG = """std_msgs/Header header
float64[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
"""
POSE_MSG = """std_msgs/Header header
geometry_msgs/Pose pose
float64 theta
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
"""
HALL_IDL = """================================================================================
IDL: hall_msgs/msg/Hall
// generated from rosidl_adapter
#include "std_msgs/msg/Header.idl"
module hall_msgs {
  module msg {
    @verbatim (language="comment", text="Hall readings, volts")
    struct Hall {
      std_msgs::msg::Header header;
      sequence<double> data;
    };
  };
};
================================================================================
IDL: std_msgs/msg/Header
#include "builtin_interfaces/msg/Time.idl"
module std_msgs { module msg {
  struct Header {
    builtin_interfaces::msg::Time stamp;
    @default (value="")
    string frame_id;
  };
}; };
================================================================================
IDL: builtin_interfaces/msg/Time
module builtin_interfaces { module msg {
  struct Time { int32 sec; uint32 nanosec; };
}; };
"""


def pose(t_s):
    """The true pose at t_s: a smooth path whose heading crosses +-pi."""
    x = 20 * np.sin(2 * np.pi * 0.7 * t_s)
    y = 15 * np.cos(2 * np.pi * 0.4 * t_s)
    th = np.pi - 0.05 + 0.3 * np.sin(2 * np.pi * 0.5 * t_s)
    return x, y, (th + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture(scope="module")
def truth():
    """Readings at ~1 kHz with jitter, reference messages at 400 Hz at other times."""
    rng = np.random.default_rng(18)
    n = 600
    t_ns = EPOCH_NS + np.cumsum(rng.integers(900_000, 1_100_000, n))
    readings = rng.normal(0, 0.4, (n, len(CHANNELS)))
    ref_ns = np.arange(t_ns[0] - 3_000_000, t_ns[-1] + 5_000_000, 2_500_000) + 370_000
    return t_ns, readings, ref_ns


def rel_s(ns):
    return (ns - EPOCH_NS) / 1e9


def stamp(ns):
    return {"sec": int(ns) // 10**9, "nanosec": int(ns) % 10**9}


def header(ns, frame_id):
    return {"stamp": stamp(ns), "frame_id": frame_id}


def events(truth, drop=None):
    """(log_time, topic, i) in log-time order; each message logged 50 us after its stamp."""
    t_ns, _, ref_ns = truth
    out = [(int(t) + 50_000, "/hall", i) for i, t in enumerate(t_ns)]
    out += [(int(t) + 50_000, "/reference", i) for i, t in enumerate(ref_ns) if drop is None or not drop[i]]
    return sorted(out)


def write_ros2(path, truth, idl=False, drop=None, hall=None):
    from mcap.writer import Writer as McapWriter
    from mcap_ros2._dynamic import serialize_dynamic
    from mcap_ros2.writer import Writer

    t_ns, readings, ref_ns = truth
    x, y, th = pose(rel_s(ref_ns))
    hall = hall or (
        lambda i: {"header": {"stamp": stamp(t_ns[i]), "frame_id": "head"}, "data": readings[i].tolist()}
    )
    ref = {
        "header": None,
        "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {}},
        "theta": 0.0,
    }
    with open(path, "wb") as fh:
        if not idl:
            w = Writer(fh)
            hs = w.register_msgdef("hall_msgs/msg/Hall", HALL_MSG)
            ps = w.register_msgdef("stage_msgs/msg/StagePose", POSE_MSG)
        else:  # the bytes from mcap_ros2's encoder, the schema in IDL as rosbag2 writes it
            w = McapWriter(fh)
            w.start(profile="ros2")
            enc = serialize_dynamic("hall_msgs/msg/Hall", HALL_MSG)["hall_msgs/msg/Hall"]
            sid = w.register_schema("hall_msgs/msg/Hall", "ros2idl", HALL_IDL.encode())
            cid = w.register_channel("/hall", "cdr", sid)
        for log_time, topic, i in events(truth, drop):
            if topic == "/hall" and idl:
                w.add_message(cid, log_time=log_time, data=enc(hall(i)), publish_time=log_time)
            elif topic == "/hall":
                w.write_message("/hall", hs, hall(i), log_time=log_time)
            elif not idl:
                ref["header"] = {"stamp": stamp(ref_ns[i]), "frame_id": "world"}
                ref["pose"]["position"].update(x=float(x[i]), y=float(y[i]))
                ref["theta"] = float(th[i])
                w.write_message("/reference", ps, ref, log_time=log_time)
        w.finish()
    return path


def _proto_classes():
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

    pool = descriptor_pool.DescriptorPool()
    pool.AddSerializedFile(timestamp_pb2.DESCRIPTOR.serialized_pb)
    fd = descriptor_pb2.FileDescriptorProto(
        name="stage/hall.proto",
        package="stage",
        syntax="proto3",
        dependency=["google/protobuf/timestamp.proto"],
    )
    F = descriptor_pb2.FieldDescriptorProto
    hall = fd.message_type.add(name="Hall")
    hall.field.add(name="stamp", number=1, type=F.TYPE_MESSAGE, type_name=".google.protobuf.Timestamp")
    hall.field.add(name="data", number=2, type=F.TYPE_DOUBLE, label=F.LABEL_REPEATED)
    point = fd.message_type.add(name="Point")
    for k, name in enumerate("xyz"):
        point.field.add(name=name, number=k + 1, type=F.TYPE_DOUBLE)
    p = fd.message_type.add(name="Pose")
    p.field.add(name="position", number=1, type=F.TYPE_MESSAGE, type_name=".stage.Point")
    ref = fd.message_type.add(name="StagePose")
    ref.field.add(name="stamp", number=1, type=F.TYPE_MESSAGE, type_name=".google.protobuf.Timestamp")
    ref.field.add(name="pose", number=2, type=F.TYPE_MESSAGE, type_name=".stage.Pose")
    ref.field.add(name="theta", number=3, type=F.TYPE_DOUBLE)
    pool.Add(fd)
    get = message_factory.GetMessageClass
    return get(pool.FindMessageTypeByName("stage.Hall")), get(pool.FindMessageTypeByName("stage.StagePose"))


def write_protobuf(path, truth):
    from mcap_protobuf.writer import Writer

    t_ns, readings, ref_ns = truth
    x, y, th = pose(rel_s(ref_ns))
    Hall, StagePose = _proto_classes()
    with open(path, "wb") as fh, Writer(fh) as w:
        for log_time, topic, i in events(truth):
            if topic == "/hall":
                m = Hall(data=readings[i].tolist())
                m.stamp.seconds, m.stamp.nanos = divmod(int(t_ns[i]), 10**9)
            else:
                m = StagePose(theta=float(th[i]))
                m.stamp.seconds, m.stamp.nanos = divmod(int(ref_ns[i]), 10**9)
                m.pose.position.x, m.pose.position.y = float(x[i]), float(y[i])
            w.write_message(topic, m, log_time=log_time, publish_time=log_time)
    return path


def write_ros1(path, truth):
    from mcap_ros1._vendor.genpy import Time, dynamic
    from mcap_ros1.writer import Writer

    header = "================================================================================\n"
    header += "MSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n"
    Hall = dynamic.generate_dynamic("hall_msgs/Hall", "Header header\nfloat64[] data\n" + header)[
        "hall_msgs/Hall"
    ]
    text = "Header header\ngeometry_msgs/Point position\nfloat64 theta\n" + header
    text += "================================================================================\n"
    text += "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
    Pose = dynamic.generate_dynamic("stage_msgs/Pose", text)["stage_msgs/Pose"]
    t_ns, readings, ref_ns = truth
    x, y, th = pose(rel_s(ref_ns))
    with open(path, "wb") as fh:
        w = Writer(fh)
        for log_time, topic, i in events(truth):
            if topic == "/hall":
                m = Hall(data=readings[i].tolist())
                m.header.stamp = Time(*divmod(int(t_ns[i]), 10**9))
            else:
                m = Pose(theta=float(th[i]))
                m.header.stamp = Time(*divmod(int(ref_ns[i]), 10**9))
                m.position.x, m.position.y = float(x[i]), float(y[i])
            w.write_message(topic, m, log_time=log_time)
        w.finish()
    return path


def write_json(path, truth):
    from mcap.writer import Writer

    t_ns, readings, ref_ns = truth
    x, y, th = pose(rel_s(ref_ns))
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("hall", "jsonschema", b"{}")
        ids = {t: w.register_channel(t, "json", sid) for t in ("/hall", "/reference")}
        for log_time, topic, i in events(truth):
            if topic == "/hall":
                doc = {"header": {"stamp": stamp(t_ns[i])}, "data": readings[i].tolist()}
            else:
                pos = {"x": float(x[i]), "y": float(y[i])}
                doc = {
                    "header": {"stamp": stamp(ref_ns[i])},
                    "pose": {"position": pos},
                    "theta": float(th[i]),
                }
            w.add_message(ids[topic], log_time=log_time, data=json.dumps(doc).encode(), publish_time=log_time)
        w.finish()
    return path


WRITERS = {
    "ros2": write_ros2,
    "protobuf": write_protobuf,
    "ros1": write_ros1,
    "json": write_json,
}
TIME = {"ros2": "header.stamp", "protobuf": "stamp", "ros1": "header.stamp", "json": "header.stamp"}


def check_against_truth(out, truth, lost=None):
    t_ns, readings, _ = truth
    log = read_log(out)
    assert log.meta["epoch_offset_s"] == EPOCH_NS // 10**9
    np.testing.assert_array_equal(log.t_s, (t_ns - EPOCH_NS) / 1e9)
    np.testing.assert_array_equal(log.readings_v, readings)
    x, y, th = pose(log.t_s)
    ok = np.ones(len(t_ns), bool) if lost is None else ~lost
    assert np.isnan(log.reference["x_mm"][~ok]).all()
    assert np.abs(log.reference["x_mm"][ok] - x[ok]).max() < 1e-3  # 1 um
    assert np.abs(log.reference["y_mm"][ok] - y[ok]).max() < 1e-3
    dth = (log.reference["theta_rad"][ok] - th[ok] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(dth).max() < 1e-5
    return log


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_each_encoding_round_trips(tmp_path, truth, kind):
    raw = WRITERS[kind](tmp_path / f"{kind}.mcap", truth)
    out = tmp_path / "log.parquet"
    mapping = [m.replace("pose.position", "position") if kind == "ros1" else m for m in MAP]
    result = ingest(raw, "kawato3", out, mapping=mapping, time_col=TIME[kind], batch_rows=128)
    check_against_truth(out, truth)
    assert result.rows == len(truth[0])
    assert result.columns["A_x"] == "data[0]"
    assert result.columns["x_mm"].startswith("/reference:")
    assert read_log(out).meta["source"]["topic"] == "/hall"
    assert any("0 samples farther than" in n for n in result.notes)


def test_ros2idl_schema(tmp_path, truth):
    raw = write_ros2(tmp_path / "idl.mcap", truth, idl=True)
    out = tmp_path / "log.parquet"
    ingest(raw, "kawato3", out, mapping=MAP[:6], time_col="/hall:header.stamp")
    log = read_log(out)
    np.testing.assert_array_equal(log.readings_v, truth[1])
    np.testing.assert_array_equal(log.t_s, rel_s(truth[0]))


def test_log_time_by_default_and_gap(tmp_path, truth):
    t_ns, _, ref_ns = truth
    drop = (ref_ns > t_ns[200]) & (ref_ns < t_ns[200] + 40_000_000)  # a 40 ms dropout
    raw = write_ros2(tmp_path / "gap.mcap", truth, drop=drop)
    out = tmp_path / "log.parquet"
    result = ingest(raw, "kawato3", out, mapping=MAP, time_col="header.stamp", max_ref_gap_ms=5)
    kept = ref_ns[~drop]
    k = np.searchsorted(kept, t_ns)  # the reference messages either side of each reading
    lost = (t_ns - kept[k - 1] > 5_000_000) | (kept[k] - t_ns > 5_000_000)
    assert 35 <= lost.sum() <= 45
    check_against_truth(out, truth, lost)
    assert (
        "reference x_mm, y_mm, theta_rad from /reference, interpolated to the readings' times: "
        f"{lost.sum()} samples farther than 5 ms from the reference messages either side (or "
        "outside their span) left without (NaN)" in result.notes
    )
    # the log time, 50 us after each stamp, by default
    ingest(raw, "kawato3", out, mapping=MAP)
    log = read_log(out)
    np.testing.assert_allclose(log.t_s, rel_s(t_ns + 50_000), rtol=0, atol=1e-9)
    assert log.meta["source"]["time"] == {
        "column": "log_time",
        "unit": "ns",
        "epoch_offset_s": EPOCH_NS // 10**9,
    }


def test_topic_named_like_the_channels_maps_itself(tmp_path, truth):
    from mcap_ros2.writer import Writer

    t_ns, readings, _ = truth
    fields = "\n".join(f"float64 {c.lower()}" for c in CHANNELS)  # ROS 2 names are lower case
    with open(tmp_path / "self.mcap", "wb") as fh:
        w = Writer(fh)
        other = w.register_msgdef("std_msgs/msg/Float64", "float64 data")
        hs = w.register_msgdef("hall_msgs/msg/Kawato3", fields)
        for i, t in enumerate(t_ns):
            w.write_message("/temperature", other, {"data": 25.0}, log_time=int(t) - 1)
            w.write_message(
                "/hall",
                hs,
                dict(zip([c.lower() for c in CHANNELS], readings[i].tolist(), strict=True)),
                log_time=int(t),
            )
        w.finish()
    result = ingest(tmp_path / "self.mcap", "kawato3", tmp_path / "log.parquet")
    log = read_log(tmp_path / "log.parquet")
    np.testing.assert_array_equal(log.readings_v, readings)
    assert result.notes == (f"skipped {len(t_ns)} MCAP messages of other topics",)


def test_layouts_that_vary_fall_back_per_message(tmp_path, truth):
    t_ns, readings, _ = truth

    def hall(i):  # frame ids of 12 lengths, and every 7th message one reading short
        data = readings[i].tolist() if i % 7 != 3 else readings[i][:5].tolist()
        return {"header": {"stamp": stamp(t_ns[i]), "frame_id": "h" * (i % 12)}, "data": data}

    raw = write_ros2(tmp_path / "vary.mcap", truth, hall=hall)
    out = tmp_path / "log.parquet"
    result = ingest(raw, "kawato3", out, mapping=MAP, time_col="header.stamp", batch_rows=50)
    want = readings.copy()
    want[3::7, 5] = np.nan
    np.testing.assert_array_equal(read_log(out).readings_v, want)
    assert result.nan_counts["C_y"] == len(want[3::7])


def test_errors_name_topic_path_and_fields(tmp_path, truth):
    raw = write_ros2(tmp_path / "r.mcap", truth)
    out = tmp_path / "log.parquet"

    def err(**kw):
        with pytest.raises(InputError) as e:
            ingest(raw, "kawato3", out, **kw)
        assert "\n" not in str(e.value)
        return str(e.value)

    fields = (
        "header.stamp.sec, header.stamp.nanosec, header.frame_id (string), data[0..5]"  # in message order
    )
    bad = ["A_x=/hall:data[9]", *MAP[1:6]]
    assert err(mapping=bad) == (
        f"{raw} column data[9]: topic /hall has no field data[9] (from --map A_x=/hall:data[9]); "
        f"its fields: {fields}"
    )
    bad = [*MAP[:6], "x_mm=/reference:pose.x"]
    assert err(mapping=bad).startswith(
        f"{raw} column pose.x: topic /reference has no field pose.x (from --map x_mm=/reference:pose.x); "
        "its fields: header.stamp.sec, header.stamp.nanosec, header.frame_id (string), pose.position.x, "
    )
    assert err(mapping=["A_x=/nowhere:data[0]", *MAP[1:6]]) == (
        f"{raw}: channels mapped from several topics (/hall, /nowhere); the readings come from one topic"
    )
    assert err(mapping=[m.replace("/hall", "/nowhere") for m in MAP[:6]]) == (
        f"{raw}: no messages on topic /nowhere; topics: /reference (cdr), /hall (cdr)"
    )
    assert err(mapping=[*MAP[:5], "C_y=/hall:header.frame_id"]) == (
        f"{raw} column header.frame_id: field header.frame_id of topic /hall is string; expected a number "
        "(from --map C_y=/hall:header.frame_id)"
    )
    assert err(mapping=MAP[:6], time_col="header.time") == (
        f"{raw} column header.time: topic /hall has no field header.time (--time-col); its fields: {fields}"
    )
    assert err(mapping=MAP[:6], time_col=["/hall:header.stamp", "/odom:header.stamp"]) == (
        f"{raw}: --time-col /odom:header.stamp: topic /odom is not read"
    )
    assert err(mapping=MAP, max_ref_gap_ms=0) == "--max-ref-gap-ms: expected a positive number; got 0"
    assert not out.exists()


def _copy(raw, out, change):
    """Copy an MCAP message by message, ``change(topic, k, data)`` giving each one's new data."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    count = {}
    with open(raw, "rb") as fh, open(out, "wb") as dst:
        w = Writer(dst, compression=CompressionType.NONE)
        w.start()
        ids = {}
        for schema, channel, msg in make_reader(fh).iter_messages():
            if channel.topic not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.topic] = w.register_channel(channel.topic, channel.message_encoding, sid)
            k = count[channel.topic] = count.get(channel.topic, 0) + 1
            data = change(channel.topic, k, msg.data)
            w.add_message(ids[channel.topic], log_time=msg.log_time, data=data, publish_time=msg.log_time)
        w.finish()
    return out


def test_cli_undecodable_encoding_and_damaged_messages(cli, tmp_path, truth):
    from mcap.writer import Writer

    with open(tmp_path / "fb.mcap", "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("stage.Hall", "flatbuffer", b"\x00")
        cid = w.register_channel("/hall", "flatbuffer", sid)
        w.add_message(cid, log_time=1, data=b"\x00\x01", publish_time=1)
        w.finish()
    out = tmp_path / "log.parquet"

    def fails(raw, *args):
        r = cli("ingest", raw, "--layout", "kawato3", *args, "-o", out)
        assert r.exit_code == 1, r.stderr
        assert not out.exists()
        return r.stderr

    assert fails(tmp_path / "fb.mcap") == (
        f"Error: {tmp_path / 'fb.mcap'}: topic /hall: cannot decode messages of encoding 'flatbuffer' with "
        "schema stage.Hall (flatbuffer); magpipe reads json, cdr (ros2msg, ros2idl), ros1 (ros1msg) and "
        "protobuf\n"
    )
    raw = write_ros2(tmp_path / "ok.mcap", truth)
    maps = [a for m in MAP for a in ("--map", m)]
    cut = _copy(
        raw, tmp_path / "cut.mcap", lambda topic, k, d: d[:-12] if (topic, k) == ("/hall", 300) else d
    )
    assert fails(cut, *maps) == (
        f"Error: {cut} row 300: message shorter than its schema hall_msgs/msg/Hall says (64 bytes)\n"
    )
    size = {}
    cut = _copy(
        raw,
        tmp_path / "cut_ref.mcap",
        lambda t, k, d: size.setdefault(k, d[:-12]) if (t, k) == ("/reference", 50) else d,
    )
    assert fails(cut, *maps) == (
        f"Error: {cut}: topic /reference message 50: message shorter than its schema "
        f"stage_msgs/msg/StagePose says ({len(size[50])} bytes)\n"
    )
    # the reference's stamps out of order: its 40th message stamped as its 39th
    stamps = {}

    def swap(topic, k, d):
        if topic == "/reference" and k in (39, 40):
            stamps[k] = d[4:12]
            if k == 40:
                return d[:4] + stamps[39] + d[12:]
        return d

    bad = _copy(raw, tmp_path / "order.mcap", swap)
    got = fails(bad, *maps, "--time-col", "header.stamp")
    t39 = float((truth[2][38] - truth[0][0]) / 1e9)  # from the first reading
    assert got == (
        f"Error: {bad}: topic /reference message 40: header.stamp must increase to interpolate the "
        f"reference; got {t39!r} s after {t39!r} s (from the first reading)\n"
    )


def test_reference_topic_named_like_the_reference_maps_itself(tmp_path, truth):
    """A JSON reference topic with x_mm, y_mm, theta_rad fields, stopping before the readings do."""
    from mcap.writer import Writer

    t_ns, readings, ref_ns = truth
    ref_ns = ref_ns[ref_ns < t_ns[400]]
    x, y, th = pose(rel_s(ref_ns))
    with open(tmp_path / "named.mcap", "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("any", "jsonschema", b"{}")
        hall, ref = w.register_channel("/hall", "json", sid), w.register_channel("/ref", "json", sid)
        msgs = [
            (int(t), hall, dict(zip(CHANNELS, readings[i].tolist(), strict=True))) for i, t in enumerate(t_ns)
        ]
        msgs += [
            (int(t), ref, {"x_mm": float(x[i]), "y_mm": float(y[i]), "theta_rad": float(th[i])})
            for i, t in enumerate(ref_ns)
        ]
        for log_time, cid, doc in sorted(msgs, key=lambda m: m[0]):
            w.add_message(cid, log_time=log_time, data=json.dumps(doc).encode(), publish_time=log_time)
        w.finish()
    out = tmp_path / "log.parquet"
    result = ingest(tmp_path / "named.mcap", "kawato3", out, batch_rows=40)
    lost = t_ns > ref_ns[-1]
    check_against_truth(out, truth, lost)
    assert result.reference == ("x_mm", "y_mm", "theta_rad")
    assert result.columns["x_mm"] == "/ref:x_mm"
    assert f"{lost.sum()} samples farther than" in result.notes[-1]


# -- through the command line ----------------------------------------------------------------


def test_cli_ros2_example(cli, tmp_path, truth):
    raw = write_ros2(tmp_path / "run.mcap", truth)
    out = tmp_path / "log.parquet"
    maps = [a for m in MAP for a in ("--map", m)]
    r = cli("ingest", raw, "--layout", "kawato3", *maps, "--time-col", "header.stamp", "-o", out)
    assert r.exit_code == 0, r.stderr
    check_against_truth(out, truth)
    assert "reference x_mm, y_mm, theta_rad from /reference, interpolated" in r.stderr
    # one stamp per topic, the gap given
    r = cli(
        "ingest", raw, "--layout", "kawato3", *maps, "--time-col", "/hall:header.stamp",
        "--time-col", "/reference:header.stamp", "--max-ref-gap-ms", "4", "-o", out,
    )  # fmt: skip
    assert r.exit_code == 0, r.stderr
    check_against_truth(out, truth)
    assert "0 samples farther than 4 ms" in r.stderr


def test_cli_errors(cli, tmp_path, truth):
    raw = write_ros2(tmp_path / "r.mcap", truth)
    out = tmp_path / "log.parquet"
    maps = [a for m in MAP[:6] for a in ("--map", m)]

    def fails(*args, code=1):
        r = cli("ingest", raw, "--layout", "kawato3", *args, "-o", out)
        assert r.exit_code == code, r.stderr
        assert r.stderr.count("\n") == 1 or code == 2
        return r.stderr

    fields = "header.stamp.sec, header.stamp.nanosec, header.frame_id (string), data[0..5]"
    assert fails(*maps[:-2], "--map", "C_y=/hall:data[6]") == (
        f"Error: {raw} column data[6]: topic /hall has no field data[6] (from --map C_y=/hall:data[6]); "
        f"its fields: {fields}\n"
    )
    assert fails(*maps, "--time-col", "/hall:header.time") == (
        f"Error: {raw} column header.time: topic /hall has no field header.time (--time-col); "
        f"its fields: {fields}\n"
    )
    assert fails(*maps, "--map", "x_mm=/odom:pose.x") == (
        f"Error: {raw}: no messages on topic /odom; topics: /reference (cdr), /hall (cdr)\n"
    )
    assert fails(*maps, "--topic", "/reference") == (
        f"Error: {raw}: --topic /reference and the channels' --map (topic /hall) disagree; give one\n"
    )
    assert fails("--topic", "/reference").startswith(
        f"Error: {raw} column A_x: missing channel field A_x (layout kawato3); the fields of topic /reference"
    )
    assert fails().startswith(
        f"Error: {raw}: no topic has fields named like the channels of layout kawato3 (A_x, A_y, B_x, B_y, "
        "C_x, C_y); topics: /reference (cdr), /hall (cdr); give the topic, e.g. --map A_x=TOPIC:FIELD"
    )
    assert "Invalid value for '--max-ref-gap-ms'" in fails(*maps, "--max-ref-gap-ms", "0", code=2)
    assert not out.exists()


def test_damaged_ros2_files_fail_in_one_line(tmp_path_factory):
    """Bytes flipped, overwritten, inserted or cut in an uncompressed ROS 2 MCAP with a reference
    topic: a log or one MagpipeError line, never another exception, never a file left behind."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    from magpipe.errors import MagpipeError

    d = tmp_path_factory.mktemp("fuzz")
    with open(d / "seed.mcap", "wb") as fh:
        w = Writer(fh, compression=CompressionType.NONE, chunk_size=2048, enable_crcs=False)
        hs = w.register_msgdef("hall_msgs/msg/Hall", HALL_MSG)
        ps = w.register_msgdef("stage_msgs/msg/StagePose", POSE_MSG)
        for i in range(60):
            ns = EPOCH_NS + i * 1_000_000
            w.write_message(
                "/hall", hs, {"header": header(ns, "h" * (i % 3)), "data": [i / 10] * 6}, log_time=ns
            )
            if i % 4 == 0:
                pos = {"position": {"x": i / 10, "y": 1.0, "z": 0.0}, "orientation": {}}
                w.write_message(
                    "/reference", ps, {"header": header(ns + 1, "w"), "pose": pos}, log_time=ns + 1
                )
        w.finish()
    seed = (d / "seed.mcap").read_bytes()

    @settings(max_examples=80, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(st.lists(st.tuples(st.integers(0, len(seed)), st.binary(min_size=1, max_size=6), st.booleans()),
                    min_size=1, max_size=3))  # fmt: skip
    def check(ops):
        data = bytearray(seed)
        for pos, chunk, cut in ops:
            if cut:
                del data[pos:]
            else:
                data[pos : pos + len(chunk)] = chunk
        raw, out = d / "raw.mcap", d / "log.parquet"
        raw.write_bytes(bytes(data))
        try:
            ingest(raw, "kawato3", out, mapping=MAP[:8], time_col="header.stamp", batch_rows=16)
        except MagpipeError as exc:
            assert "\n" not in str(exc)
            assert not out.exists()
            return
        assert len(read_log(out)) > 0
        out.unlink()

    check()
