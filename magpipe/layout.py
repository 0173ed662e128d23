"""Sensor layouts: where the Hall sensors sit on the platen and which axes they read.

Positions are in the platen's body frame, relative to its centre, in mm.  The
channel of sensor ``A``, axis ``x`` is named ``A_x``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from .errors import FormatError
from .schema import read_json, validate

__all__ = ["Sensor", "Layout", "load_layout", "BUILTIN_LAYOUTS", "AXES"]

AXES = ("x", "y", "z")
_BUILTIN_DIR = Path(__file__).parent / "layouts"
BUILTIN_LAYOUTS = ("kawato3", "linear4")


@dataclass(frozen=True)
class Sensor:
    """One Hall sensor: body-frame position (mm), axes read, sensitivity (V/T)."""

    id: str
    x_mm: float
    y_mm: float
    axes: tuple[str, ...]
    sensitivity_v_per_t: float = 8.4


@dataclass(frozen=True)
class Layout:
    """A platen's sensors, the array pitch and the mechanical zero."""

    pitch_mm: float
    sensors: tuple[Sensor, ...]
    name: str = "custom"
    gap_mm: float = 2.0
    zero_x_mm: float = 0.0
    zero_y_mm: float = 0.0
    channels: tuple[str, ...] = field(init=False)

    def __post_init__(self):
        names = tuple(f"{s.id}_{a}" for s in self.sensors for a in s.axes)
        object.__setattr__(self, "channels", names)

    @property
    def channel_sensor(self):
        """Index of the sensor of each channel, list of int."""
        return [i for i, s in enumerate(self.sensors) for _ in s.axes]

    @property
    def channel_axis(self):
        """Axis index (0=x, 1=y, 2=z) of each channel, list of int."""
        return [AXES.index(a) for s in self.sensors for a in s.axes]

    def to_dict(self):
        """Return the layout as its JSON document (``magpipe.layout/1``)."""
        return {
            "format": "magpipe.layout/1",
            "name": self.name,
            "pitch_mm": self.pitch_mm,
            "gap_mm": self.gap_mm,
            "sensors": [
                {
                    "id": s.id,
                    "x_mm": s.x_mm,
                    "y_mm": s.y_mm,
                    "axes": list(s.axes),
                    "sensitivity_v_per_t": s.sensitivity_v_per_t,
                }
                for s in self.sensors
            ],
            "zero": {"x_mm": self.zero_x_mm, "y_mm": self.zero_y_mm},
        }

    def to_json(self):
        """Return the layout's JSON text."""
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, doc, path="<layout>"):
        """Build a Layout from a validated JSON document."""
        validate(doc, "layout", path)
        ids = [s["id"] for s in doc["sensors"]]
        dup = {i for i in ids if ids.count(i) > 1}
        if dup:
            raise FormatError(f"sensors: duplicate id {sorted(dup)[0]!r}", path=path)
        sensors = tuple(
            Sensor(
                s["id"],
                float(s["x_mm"]),
                float(s["y_mm"]),
                tuple(s["axes"]),
                float(s.get("sensitivity_v_per_t", 8.4)),
            )
            for s in doc["sensors"]
        )
        zero = doc.get("zero", {"x_mm": 0.0, "y_mm": 0.0})
        return cls(
            pitch_mm=float(doc["pitch_mm"]),
            sensors=sensors,
            name=doc.get("name", Path(str(path)).stem),
            gap_mm=float(doc.get("gap_mm", 2.0)),
            zero_x_mm=float(zero["x_mm"]),
            zero_y_mm=float(zero["y_mm"]),
        )


def load_layout(path_or_name):
    """Return the Layout in a JSON file, or a built-in one by name (``kawato3``, ``linear4``)."""
    if isinstance(path_or_name, Layout):
        return path_or_name
    name = str(path_or_name)
    if name in BUILTIN_LAYOUTS and not Path(name).exists():
        path = _BUILTIN_DIR / f"{name}.json"
    else:
        path = Path(name)
    doc = read_json(path, "layout")
    return Layout.from_dict(doc, path=str(path_or_name))
