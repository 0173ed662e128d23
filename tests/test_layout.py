import json

import pytest

from magpipe.errors import FormatError
from magpipe.layout import Layout, load_layout


def test_builtin_layouts_have_the_papers_sensors():
    lay = load_layout("kawato3")
    assert lay.pitch_mm == 50.8
    assert lay.channels == ("A_x", "A_y", "B_x", "B_y", "C_x", "C_y")
    assert [(s.x_mm, s.y_mm) for s in lay.sensors] == [(89.7, -123.1), (-97.1, -136.7), (129.8, 11.7)]
    lin = load_layout("linear4")
    assert lin.channels == ("S1_z", "S2_z", "S3_z", "S4_z")
    phases = {(round(s.x_mm % 50.8, 3), round(s.y_mm % 50.8, 3)) for s in lin.sensors}
    assert len(phases) == 4  # distinct phases, as the patent asks


def test_layout_round_trips_through_json(tmp_path):
    lay = load_layout("kawato3")
    p = tmp_path / "l.json"
    p.write_text(lay.to_json())
    assert load_layout(p) == lay


@pytest.mark.parametrize(
    "mutate, msg",
    [
        (lambda d: d["sensors"][1].pop("x_mm"), "sensors[1]: 'x_mm' is a required property"),
        (lambda d: d.update(pitch_mm=-1), "pitch_mm: -1 is less than or equal to the minimum of 0"),
        (lambda d: d["sensors"][0].update(axes=["q"]), "sensors[0].axes[0]: 'q' is not one of"),
        (lambda d: d["sensors"][2].update(id="A"), "duplicate id 'A'"),
    ],
)
def test_bad_layout_names_the_file_and_field(tmp_path, mutate, msg):
    doc = load_layout("kawato3").to_dict()
    mutate(doc)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(FormatError) as exc:
        load_layout(p)
    assert str(exc.value).startswith(f"{p}: ")
    assert msg in str(exc.value)


def test_not_json(tmp_path):
    p = tmp_path / "x.json"
    p.write_text("{nope")
    with pytest.raises(FormatError, match=r"x.json: not valid JSON \(line 1, column 2"):
        load_layout(p)


def test_channel_maps():
    lay = Layout.from_dict(load_layout("kawato3").to_dict())
    assert lay.channel_sensor == [0, 0, 1, 1, 2, 2]
    assert lay.channel_axis == [0, 1, 0, 1, 0, 1]
