"""The CDR layout decoder against mcap-ros2-support's own encoder and decoder: every primitive,
strings, fixed arrays, sequences of numbers and of messages, bounded sequences; messages whose
layouts vary within a batch; the IDL form of a schema giving the same types as its .msg."""

from __future__ import annotations

import numpy as np

from magpipe.io.cdr import decode
from magpipe.io.mcap_decode import LayoutDecoder
from magpipe.io.mcap_records import Batch, Messages
from magpipe.io.ros_schema import parse_schema

MSG = """int8 a
uint8 b
int16 c
uint16 d
int32 e
uint32 f
int64 g
uint64 h
float32 i
float64 j
bool k
string s
float64[3] fixed
int32[] seq
string[] names
geometry_msgs/Point[] points
geometry_msgs/Point[2] pair
uint8[<=4] bounded
byte z
char y
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
"""


def _message(rng, i):
    def pt():
        return {"x": float(rng.normal()), "y": float(rng.normal()), "z": float(rng.normal())}

    return {
        "a": int(rng.integers(-128, 128)), "b": int(rng.integers(0, 256)),
        "c": int(rng.integers(-(2**15), 2**15)), "d": int(rng.integers(0, 2**16)),
        "e": int(rng.integers(-(2**31), 2**31)), "f": int(rng.integers(0, 2**32)),
        "g": int(rng.integers(-(2**62), 2**62)), "h": int(rng.integers(0, 2**63)),
        "i": float(np.float32(rng.normal())), "j": float(rng.normal()), "k": bool(i % 2),
        "s": "x" * (i % 3), "fixed": rng.normal(size=3).tolist(),
        "seq": rng.integers(-5, 5, size=i % 4).tolist(), "names": ["n" * (i % 2)] * (i % 2),
        "points": [pt() for _ in range(i % 3)], "pair": [pt(), pt()],
        "bounded": list(range(i % 5)), "z": 7, "y": -3,
    }  # fmt: skip


def _batch(datas):
    raw = b"".join(datas)
    sizes = np.array([len(d) for d in datas], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    n = len(datas)
    b = Batch()
    b.add(Messages(raw, np.zeros(n, int), np.arange(n), starts, sizes), np.arange(n))
    return b


def _get(obj, path):
    for step in path:
        obj = obj[step] if isinstance(step, int) else getattr(obj, step)
    return obj


def test_layout_decoder_matches_mcap_ros2():
    from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

    rng = np.random.default_rng(3)
    enc = serialize_dynamic("test_msgs/msg/All", MSG)["test_msgs/msg/All"]
    dec = generate_dynamic("test_msgs/msg/All", MSG)["test_msgs/msg/All"]
    datas = [enc(_message(rng, i)) for i in range(60)]
    schema = parse_schema("test_msgs/msg/All", "ros2msg", MSG.encode())
    decoder = LayoutDecoder(schema)
    # the paths of a message with the most of everything, so every path exists somewhere
    paths = [p for p, kind in decoder.paths(datas[59]).items() if kind == "number"]
    assert ("points", 1, "z") in paths and ("seq", 2) in paths and ("bounded", 3) in paths
    cols = decode(schema, _batch(datas), paths)
    for i, data in enumerate(datas):
        ref = dec(data)
        for p, col in zip(paths, cols, strict=True):
            try:
                want = _get(ref, p)
            except IndexError:  # a shorter sequence in this message: NaN
                assert np.isnan(col[i]), (i, p)
                continue
            assert col[i] == want, (i, p, col[i], want)


def test_idl_and_msg_schemas_agree():
    idl = """
module geometry_msgs { module msg { struct Point { double x; double y; double z; }; }; };
module test_msgs { module msg {
  module All_Constants { const uint8 ONE = 1; };
  typedef double double__3[3];
  typedef geometry_msgs::msg::Point geometry_msgs__msg__Point;
  @verbatim (language="comment", text="a comment; with {braces}")
  struct All {
    int8 a; uint8 b; int16 c; uint16 d; int32 e; uint32 f; int64 g; uint64 h;
    float i; double j; boolean k; string s; double__3 fixed; sequence<int32> seq;
    sequence<string> names; sequence<geometry_msgs::msg::Point> points;
    geometry_msgs::msg::Point pair[2]; sequence<uint8, 4> bounded; octet z; char y;
  };
}; };
"""
    a = parse_schema("test_msgs/msg/All", "ros2idl", idl.encode())
    b = parse_schema("test_msgs/msg/All", "ros2msg", MSG.encode())
    fields_a = [(f.name, f.base.split("/")[-1], f.array) for f in a.fields("test_msgs/msg/All")]
    fields_b = [(f.name, f.base.split("/")[-1], f.array) for f in b.fields("test_msgs/msg/All")]
    assert fields_a == fields_b
