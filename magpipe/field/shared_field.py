"""The field of a shared fit: one field map of the array and each sensor's calibration.

:func:`magpipe.shared.fit_shared` finds it; :meth:`SharedField.field_model` turns it into
an ordinary :class:`~magpipe.field.model.FieldModel` for any layout over the same array.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import ModelError
from ..layout import AXES
from .basis import basis_matrix
from .model import FieldModel, make_terms

__all__ = ["SharedField", "mixing", "shift_matrix"]


@dataclass(frozen=True)
class SharedField:
    """The array's field map and the sensors' calibration: what a shared fit found.

    Attributes
    ----------
    basis, harmonics : the Fourier terms (as in FieldModel)
    pitch_mm, gap_mm : the array's pitch and the gap ``coef_v`` holds at, mm
    coef_v : ndarray (3, T), world field (Fx, Fy, Fz) at unit gain, V; zero rows unfitted
    components : tuple of int, world components fitted (0 x, 1 y, 2 z)
    gain, offset_v : dict channel -> relative gain, offset (V)
    misalign_rad : dict sensor id -> in-plane axis misalignment, rad (in-plane sensors)
    position_mm : dict sensor id -> (dx, dy) body-frame position error, mm (empty unless fitted)
    """

    basis: str
    harmonics: tuple
    pitch_mm: float
    gap_mm: float
    coef_v: np.ndarray
    components: tuple
    gain: dict
    offset_v: dict
    misalign_rad: dict
    position_mm: dict = field(default_factory=dict)

    @property
    def terms(self):
        return make_terms(self.basis, self.harmonics)

    def to_dict(self):
        """Return the JSON form (stored as ``fit_info["shared"]`` of a model)."""
        return {
            "basis": self.basis,
            "harmonics": list(self.harmonics),
            "pitch_mm": self.pitch_mm,
            "gap_mm": self.gap_mm,
            "coef_v": {AXES[j]: self.coef_v[j].tolist() for j in self.components},
            "gain": dict(self.gain),
            "offset_v": dict(self.offset_v),
            "misalign_rad": dict(self.misalign_rad),
            "position_mm": {k: list(v) for k, v in self.position_mm.items()},
        }

    @classmethod
    def from_dict(cls, doc):
        terms = make_terms(doc["basis"], doc["harmonics"])
        coef = np.zeros((3, len(terms)))
        comps = tuple(AXES.index(a) for a in AXES if a in doc["coef_v"])
        for j in comps:
            coef[j] = doc["coef_v"][AXES[j]]
        return cls(
            doc["basis"],
            tuple(int(h) for h in doc["harmonics"]),
            float(doc["pitch_mm"]),
            float(doc["gap_mm"]),
            coef,
            comps,
            {k: float(v) for k, v in doc["gain"].items()},
            {k: float(v) for k, v in doc["offset_v"].items()},
            {k: float(v) for k, v in doc["misalign_rad"].items()},
            {k: tuple(map(float, v)) for k, v in doc.get("position_mm", {}).items()},
        )

    @classmethod
    def from_model(cls, model):
        """The shared field behind a model from :func:`magpipe.shared.fit_shared` (or ``transfer``)."""
        doc = model.fit_info.get("shared")
        if not doc:
            raise ModelError(
                "the model is not a shared fit (fit it with shared=True, "
                "`magpipe fit --shared`): it has no shared field map to transfer"
            )
        return cls.from_dict(doc)

    def field_model(self, layout, noise_v):
        """Return the FieldModel of ``layout`` (sensors found by id in gain/offset/... maps)."""
        terms, k = self.terms, 2 * np.pi / self.pitch_mm
        coef = np.zeros((len(layout.sensors), 3, len(terms)))
        for si, s in enumerate(layout.sensors):
            mix = mixing(s, {a: self.gain[f"{s.id}_{a}"] for a in s.axes}, self.misalign_rad.get(s.id, 0.0))
            a = self.coef_v
            e = self.position_mm.get(s.id)
            if e is not None and np.any(e):
                a = a @ shift_matrix(terms, k, e[0], e[1]).T
            coef[si] = mix @ a
        offset = np.array([self.offset_v[c] for c in layout.channels])
        return FieldModel(
            layout=layout,
            basis=self.basis,
            harmonics=tuple(self.harmonics),
            coef=coef,
            offset_v=offset,
            noise_v=np.asarray(noise_v, float),
            gap_mm=self.gap_mm,
        )


def mixing(sensor, gains, delta):
    """(3, 3) map from the array's field to the sensor's FieldModel components (theta = 0)."""
    m = np.zeros((3, 3))
    if {"x", "y"} & set(sensor.axes):
        gx = gains.get("x", gains.get("y"))
        gy = gains.get("y", gx)
        c, s = np.cos(delta), np.sin(delta)
        m[0, :2] = gx * c, gx * s
        m[1, :2] = -gy * s, gy * c
    if "z" in sensor.axes:
        m[2, 2] = gains["z"]
    return m


def shift_matrix(terms, k, dx_mm, dy_mm):
    """(T, T) matrix S with basis(P + (dx, dy)) = basis(P) @ S (the basis is shift-closed)."""
    key = (terms.tobytes(), float(k))
    if key not in _GRID_CACHE:  # a grid over one pitch fine enough to resolve every term
        n = 2 * int(terms[:, [0, 2]].max()) + 2
        g = np.arange(n) * (2 * np.pi / k) / n
        gx, gy = (a.ravel() for a in np.meshgrid(g, g, indexing="ij"))
        _GRID_CACHE.clear()
        _GRID_CACHE[key] = gx, gy, np.linalg.pinv(basis_matrix(terms, k, gx, gy))
    gx, gy, pinv = _GRID_CACHE[key]
    return pinv @ basis_matrix(terms, k, gx + dx_mm, gy + dy_mm)


_GRID_CACHE = {}
