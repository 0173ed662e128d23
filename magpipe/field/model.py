"""The Fourier field model: terms, coefficients per sensor, offsets, noise, JSON I/O.

See :mod:`magpipe.field.kernels` for the model's equations.  Coefficients are in
volts (the sensor's sensitivity folded in), positions in mm, angles in rad.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np

from ..errors import FormatError, ModelError
from ..layout import AXES, Layout
from ..schema import read_json, validate

__all__ = [
    "FieldModel",
    "ModelArrays",
    "make_terms",
    "load_model",
    "model_fingerprint",
    "check_model_fits_log",
    "world_components",
    "BASES",
]

BASES = ("separable", "full")
FORMAT = "magpipe.model/1"


def make_terms(basis, harmonics):
    """Return the basis terms (T, 4) int64 rows ``(m, sx, n, sy)``; see kernels' docstring.

    ``separable``: cos/sin of h k X and of h k Y for each harmonic h.
    ``full``: every product trig(m k X) trig(n k Y) with m, n in {0} + harmonics.
    """
    hs = sorted({int(h) for h in harmonics})
    if not hs or hs[0] < 1:
        raise ModelError(f"harmonics must be positive integers; got {list(harmonics)}")
    rows = []
    if basis == "separable":
        for h in hs:
            rows += [(h, 0, 0, 0), (h, 1, 0, 0), (0, 0, h, 0), (0, 0, h, 1)]
    elif basis == "full":
        ms = [0, *hs]
        for m in ms:
            for sx in (0, 1) if m else (0,):
                for n in ms:
                    for sy in (0, 1) if n else (0,):
                        if m == 0 and n == 0:
                            continue
                        rows.append((m, sx, n, sy))
    else:
        raise ModelError(f"basis must be one of {', '.join(BASES)}; got {basis!r}")
    return np.array(rows, dtype=np.int64)


class ModelArrays(NamedTuple):
    """The model as fixed-shape arrays, in the argument order of the kernels."""

    sensor_xy: np.ndarray  # (S, 2) mm, body frame
    terms: np.ndarray  # (T, 4) int64, or the dense product form's header (full basis)
    coef: np.ndarray  # (S, 3, T) V
    offset: np.ndarray  # (C,) V
    ch_sensor: np.ndarray  # (C,) int64
    ch_axis: np.ndarray  # (C,) int64
    k: float  # rad/mm
    hmax: int
    map_coef: np.ndarray  # (S, 3, Gx, Gy) V, or (S, 3, 0, 0) without maps
    map_origin: np.ndarray  # (S, 2) mm
    map_step: float  # mm
    map_shape: np.ndarray  # (S, 2) int64, the fitted grid (map_coef's, less a taper band a side)
    gain: np.ndarray  # (C, 3) channel gain times sensing axis (magpipe.field.sensor_axes)


@dataclass(frozen=True)
class ResidualMap:
    """Per-sensor cubic B-spline maps of the field left over by the Fourier model."""

    step_mm: float
    origin_mm: np.ndarray  # (S, 2) world position of coefficient [0, 0]'s knot
    coef: np.ndarray  # (S, 3, Gx, Gy) V
    info: dict = field(default_factory=dict)
    holes: np.ndarray | None = None  # (S, Gx, Gy) bool: cells too far from the run's samples
    # (S, 2 Gx, 2 Gy) mm: each cell's quarters' distance to the run's samples, and (C,) V/mm:
    # how the maps' error grows with it (magpipe.fieldmap_trust); the solvers weigh by both
    distance_mm: np.ndarray | None = None
    error_slope_v_per_mm: np.ndarray | None = None


@dataclass(frozen=True)
class FieldModel:
    """A fitted field model for one sensor layout.

    Attributes
    ----------
    layout : Layout
    basis : str
        ``separable`` or ``full``.
    harmonics : tuple of int
    coef : ndarray, shape (S, 3, T)
        Coefficients of each sensor's world field components, V.
    offset_v : ndarray, shape (C,)
        Offset of each channel, V.
    noise_v : ndarray, shape (C,)
        Reading noise of each channel (rms), V; the fit's residual unless set.
    gap_mm : float
        Air gap the coefficients hold at.
    fit_info : dict
        Fit statistics (``residual_rms_v``, ``condition_number``, ...).
    residual_map : ResidualMap or None
    gain : ndarray, shape (C,), or None
        Relative gain of each channel (None: all 1); field-map calibration sets the
        ratio of a two-axis sensor's x and y gains.
    axis_rad : ndarray, shape (C, 2), or None
        In-plane error and tilt of each channel's sensing axis (None: nominal axes); see
        :mod:`magpipe.field.sensor_axes`.  A tilted in-plane axis reads the vertical field,
        taken from the in-plane coefficients by Laplace's equation.
    sensor_offset_mm : ndarray, shape (S, 2), or None
        Each sensor's position error in the platen frame (added to the layout's).
    symmetry : Symmetry or None
        The translations under which the readings repeat, as ``fit`` found them
        (:mod:`magpipe.field.symmetry`); None: found when first asked for
        (:meth:`lattice`).
    """

    layout: Layout
    basis: str
    harmonics: tuple
    coef: np.ndarray
    offset_v: np.ndarray
    noise_v: np.ndarray
    gap_mm: float = 2.0
    fit_info: dict = field(default_factory=dict)
    residual_map: ResidualMap | None = None
    gain: np.ndarray | None = None
    symmetry: object = None
    axis_rad: np.ndarray | None = None
    sensor_offset_mm: np.ndarray | None = None

    def lattice(self):
        """The :class:`~magpipe.field.symmetry.Symmetry` of the readings: stored, or found
        once per model (the model is frozen)."""
        if self.symmetry is not None:
            return self.symmetry
        cached = self.__dict__.get("_symmetry")
        if cached is None:
            from .symmetry import find_symmetry

            cached = find_symmetry(self)
            object.__setattr__(self, "_symmetry", cached)
        return cached

    def with_symmetry(self):
        """The model with its symmetry found and stored (written to its JSON)."""
        from .symmetry import find_symmetry

        return replace(self, symmetry=find_symmetry(self))

    @property
    def terms(self):
        """Basis terms (T, 4)."""
        return make_terms(self.basis, self.harmonics)

    @property
    def channels(self):
        return self.layout.channels

    @property
    def pitch_mm(self):
        return self.layout.pitch_mm

    def arrays(self):
        """Return the model as :class:`ModelArrays` for the kernels (built once per model:
        the model is frozen, and the kernels only read them)."""
        cached = self.__dict__.get("_arrays")
        if cached is None:
            cached = self._build_arrays()
            object.__setattr__(self, "_arrays", cached)
        return cached

    def _build_arrays(self):
        lay = self.layout
        n_s = len(lay.sensors)
        if self.residual_map is None:
            mc = np.zeros((n_s, 3, 0, 0))
            mo = np.zeros((n_s, 2))
            step = 1.0
            shape = np.zeros((n_s, 2), dtype=np.int64)
        else:
            rm = self.residual_map
            mc = np.ascontiguousarray(rm.coef, dtype=np.float64)
            trust = rm.distance_mm is not None and rm.error_slope_v_per_mm is not None
            if trust or (rm.holes is not None and np.any(rm.holes)):  # a 4th plane: cells flagged outside
                holes = (
                    np.zeros(mc[:, :1].shape)
                    if rm.holes is None
                    else np.asarray(rm.holes, np.float64)[:, None]
                )
                mc = np.concatenate([mc, holes], axis=1)
            if trust:  # planes 4-7: the distances at quarter (a, b) of cell (i, j) in plane 4 + 2 a + b
                d = np.asarray(rm.distance_mm, np.float64)
                d = d.reshape(n_s, mc.shape[2], 2, mc.shape[3], 2).transpose(0, 2, 4, 1, 3)
                mc = np.concatenate([mc, d.reshape(n_s, 4, mc.shape[2], mc.shape[3])], axis=1)
            mc = np.ascontiguousarray(mc)
            mo = np.ascontiguousarray(rm.origin_mm, dtype=np.float64)
            step = float(rm.step_mm)
            # the fitted grid inside the taper band (see magpipe.fieldmap): flagged outside it
            pad = int(rm.info.get("margin_knots", 0))
            shape = np.tile(np.array(mc.shape[2:], dtype=np.int64) - 2 * pad, (n_s, 1))
        from .sensor_axes import channel_vectors, laplace_z

        terms, coef = self.terms, self.coef
        gmat = channel_vectors(lay, self.gain, self.axis_rad)
        sxy = np.array([[s.x_mm, s.y_mm] for s in lay.sensors], dtype=np.float64)
        if self.sensor_offset_mm is not None:
            sxy = sxy + np.asarray(self.sensor_offset_mm, float)
        for si, s in enumerate(lay.sensors):  # tilted in-plane axes read Fz: from Laplace
            chans = np.asarray(lay.channel_sensor) == si
            if "z" not in s.axes and np.any(gmat[chans, 2] != 0.0):
                coef = coef.copy() if coef is self.coef else coef
                coef[si, 2] = laplace_z(terms, coef[si, 0], coef[si, 1], 2.0 * np.pi / lay.pitch_mm)
        if self.basis == "full":
            terms, coef = _dense_form(terms, coef, self.harmonics)
        return ModelArrays(
            sensor_xy=sxy,
            terms=terms,
            coef=np.ascontiguousarray(coef, dtype=np.float64),
            offset=np.ascontiguousarray(self.offset_v, dtype=np.float64),
            ch_sensor=np.array(lay.channel_sensor, dtype=np.int64),
            ch_axis=np.array(lay.channel_axis, dtype=np.int64),
            k=2.0 * np.pi / lay.pitch_mm,
            hmax=int(max(self.harmonics)),
            map_coef=mc,
            map_origin=mo,
            map_step=step,
            map_shape=shape,
            gain=np.ascontiguousarray(gmat, dtype=np.float64),
        )

    def predict(self, x_mm, y_mm, theta_rad=0.0):
        """Return readings (N, C) in V and the Jacobian (N, C, 3) at poses.

        Parameters
        ----------
        x_mm, y_mm, theta_rad : array_like, broadcast to shape (N,)
        """
        from .kernels import predict_many

        x, y, th = np.broadcast_arrays(
            np.asarray(x_mm, float), np.asarray(y_mm, float), np.asarray(theta_rad, float)
        )
        poses = np.ascontiguousarray(np.stack([x.ravel(), y.ravel(), th.ravel()], axis=1))
        n, c = poses.shape[0], len(self.channels)
        h = np.empty((n, c))
        jac = np.empty((n, c, 3))
        outside = np.zeros((n, len(self.layout.sensors)), dtype=np.int64)
        predict_many(poses, *self.arrays(), h, jac, outside)
        return h, jac

    def with_gap(self, gap_mm):
        """Return the model at another air gap: each term decays as exp(-|k_mn| dz) (Laplace)."""
        if gap_mm is None or float(gap_mm) == self.gap_mm:
            return self
        if self.residual_map is not None:
            raise ModelError(
                f"this model's residual maps were calibrated at a {self.gap_mm} mm "
                f"gap and do not move to {gap_mm} mm; calibrate at that gap, or use "
                "the model without maps"
            )
        k = 2.0 * np.pi / self.pitch_mm
        t = self.terms
        decay = np.exp(-k * np.hypot(t[:, 0], t[:, 2]) * (float(gap_mm) - self.gap_mm))
        return replace(self, coef=self.coef * decay, gap_mm=float(gap_mm), residual_map=None)

    def with_noise(self, noise_v):
        """Return the model with another reading noise per channel (scalar or (C,)) in V."""
        noise = np.broadcast_to(np.asarray(noise_v, float), (len(self.channels),)).copy()
        if np.any(~np.isfinite(noise)) or np.any(noise <= 0):
            raise ModelError(f"noise must be positive and finite; got {noise_v}")
        return replace(self, noise_v=noise)

    def fingerprint(self):
        """A short hash of the model's coefficients, to tell models apart in metadata."""
        import hashlib

        cached = self.__dict__.get("_fingerprint")  # models are frozen: hash once
        if cached is None:
            doc = self.to_dict()
            for key in ("fit", "noise_v", "symmetry"):  # statistics and what follows from the field
                doc.pop(key, None)
            cached = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]
            object.__setattr__(self, "_fingerprint", cached)
        return cached

    def check_fits(self, layout, log_path="<log>", model_path="<model>"):
        """Raise ModelError when the model was fitted for another layout than ``layout`` (a log's)."""
        ml = self.layout
        if tuple(ml.channels) != tuple(layout.channels):
            missing = [c for c in ml.channels if c not in layout.channels]
            extra = [c for c in layout.channels if c not in ml.channels]
            what = (
                f"channel {missing[0]} is not in the log"
                if missing
                else f"the log has channel {extra[0]} the model does not know"
                if extra
                else "the channels are in another order"
            )
            raise ModelError(
                f"model {model_path} was fitted for layout {ml.name} "
                f"({', '.join(ml.channels)}); log {log_path} has layout {layout.name} "
                f"({', '.join(layout.channels)}): {what}",
                path=model_path,
            )
        for a, b in zip(ml.sensors, layout.sensors, strict=True):
            if abs(a.x_mm - b.x_mm) > 1e-6 or abs(a.y_mm - b.y_mm) > 1e-6:
                raise ModelError(
                    f"sensor {a.id} sits at ({b.x_mm}, {b.y_mm}) mm in log {log_path} "
                    f"but at ({a.x_mm}, {a.y_mm}) mm in the model's layout",
                    path=model_path,
                )
        if abs(ml.pitch_mm - layout.pitch_mm) > 1e-9:
            raise ModelError(
                f"pitch {layout.pitch_mm} mm in the log, {ml.pitch_mm} mm in the model", path=model_path
            )

    # -- JSON -----------------------------------------------------------------
    def to_dict(self):
        """Return the model's JSON document (``magpipe.model/1``)."""
        lay = self.layout
        sensors = {}
        for si, s in enumerate(lay.sensors):
            comps = world_components(s.axes)
            sensors[s.id] = {AXES[j]: self.coef[si, j].tolist() for j in comps}
        doc = {
            "format": FORMAT,
            "layout": lay.to_dict(),
            "basis": self.basis,
            "harmonics": list(self.harmonics),
            "gap_mm": self.gap_mm,
            "terms": self.terms.tolist(),
            "coefficients_v": sensors,
            "offset_v": dict(zip(lay.channels, self.offset_v.tolist(), strict=True)),
            "noise_v": dict(zip(lay.channels, self.noise_v.tolist(), strict=True)),
            "fit": self.fit_info,
        }
        if self.symmetry is not None:
            doc["symmetry"] = self.symmetry.to_dict()
        if self.gain is not None and np.any(np.asarray(self.gain) != 1.0):
            doc["gain"] = dict(zip(lay.channels, np.asarray(self.gain, float).tolist(), strict=True))
        if self.axis_rad is not None:
            doc["axis_rad"] = dict(zip(lay.channels, np.asarray(self.axis_rad, float).tolist(), strict=True))
        if self.sensor_offset_mm is not None:
            off = np.asarray(self.sensor_offset_mm, float)
            doc["sensor_offset_mm"] = {s.id: off[si].tolist() for si, s in enumerate(lay.sensors)}
        if self.residual_map is not None:
            rm = self.residual_map
            doc["residual_map"] = {
                "step_mm": rm.step_mm,
                "info": rm.info,
                "sensors": {
                    s.id: {
                        "origin_mm": rm.origin_mm[si].tolist(),
                        "coef_v": {AXES[j]: rm.coef[si, j].tolist() for j in world_components(s.axes)},
                    }
                    | (
                        {"holes": np.argwhere(rm.holes[si]).tolist()}
                        if rm.holes is not None and np.any(rm.holes)
                        else {}
                    )
                    | (
                        {"sample_distance_mm": np.round(rm.distance_mm[si], 3).tolist()}
                        if rm.distance_mm is not None
                        else {}
                    )
                    for si, s in enumerate(lay.sensors)
                },
            }
            if rm.error_slope_v_per_mm is not None:
                slopes = np.asarray(rm.error_slope_v_per_mm, float).tolist()
                doc["residual_map"]["error_slope_v_per_mm"] = dict(zip(lay.channels, slopes, strict=True))
        return doc

    def save(self, path):
        """Write the model JSON atomically to ``path``, with its symmetry (found if not yet)."""
        from ..atomic import atomic_path

        doc = self.to_dict()
        if self.residual_map is not None:  # whether the maps tell twins apart: theirs to say
            from .symmetry import find_symmetry

            doc["symmetry"] = find_symmetry(self).to_dict()
        doc.setdefault("symmetry", self.lattice().to_dict())
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")

    @classmethod
    def from_dict(cls, doc, path="<model>", *, validated=False):
        """Build a FieldModel from its JSON document, checking it is consistent (``validated``:
        the document has passed the model schema already, as :func:`load_model`'s has)."""
        if not validated:
            validate(doc, "model", path)
        lay = Layout.from_dict(doc["layout"], path=f"{path} layout")
        basis, harmonics = doc["basis"], tuple(int(h) for h in doc["harmonics"])
        terms = make_terms(basis, harmonics)
        if np.asarray(doc["terms"]).tolist() != terms.tolist():
            raise FormatError("terms do not match basis and harmonics", path=path)
        n_t = len(terms)
        coef = np.zeros((len(lay.sensors), 3, n_t))
        for si, s in enumerate(lay.sensors):
            entry = doc["coefficients_v"].get(s.id)
            if entry is None:
                raise FormatError(f"coefficients_v: no entry for sensor {s.id}", path=path)
            for j in world_components(s.axes):
                vals = entry.get(AXES[j])
                if vals is None or len(vals) != n_t:
                    raise FormatError(f"coefficients_v.{s.id}.{AXES[j]}: expected {n_t} numbers", path=path)
                coef[si, j] = vals
        offset = _per_channel(doc, "offset_v", lay, path)
        noise = _per_channel(doc, "noise_v", lay, path)
        try:
            rmap = _residual_map(doc, lay, path)
        except (KeyError, StopIteration, TypeError, ValueError) as exc:
            if isinstance(exc, FormatError):
                raise
            raise FormatError(f"residual_map: damaged ({type(exc).__name__}: {exc})", path=path) from None
        return cls(
            layout=lay,
            basis=basis,
            harmonics=harmonics,
            coef=coef,
            offset_v=offset,
            noise_v=noise,
            gap_mm=float(doc.get("gap_mm", lay.gap_mm)),
            fit_info=doc.get("fit", {}),
            residual_map=rmap,
            gain=_per_channel(doc, "gain", lay, path) if "gain" in doc else None,
            axis_rad=_per_item(doc, "axis_rad", lay.channels, path),
            sensor_offset_mm=_per_item(doc, "sensor_offset_mm", [s.id for s in lay.sensors], path),
            symmetry=_symmetry(doc, lay, path),
        )


def _symmetry(doc, lay, path):
    if "symmetry" not in doc:
        return None
    from .symmetry import Symmetry

    sym = Symmetry.from_dict(doc["symmetry"], lay.pitch_mm)
    (ax, ay), (bx, by) = sym.basis_mm
    if not np.all(np.isfinite([ax, ay, bx, by])) or abs(ax * by - ay * bx) < 1e-9:
        raise FormatError("symmetry.lattice_mm: two finite, independent vectors expected", path=path)
    return sym


def _residual_map(doc, lay, path):
    """The ResidualMap in a model document, or None."""
    rd = doc.get("residual_map")
    if not rd:
        return None
    origin = np.zeros((len(lay.sensors), 2))
    grids = []
    for si, s in enumerate(lay.sensors):
        e = rd["sensors"][s.id]
        origin[si] = e["origin_mm"]
        g = np.zeros((3,) + np.shape(next(iter(e["coef_v"].values()))))
        for j in world_components(s.axes):
            g[j] = e["coef_v"][AXES[j]]
        grids.append(g)
    if len({g.shape for g in grids}) != 1:
        raise FormatError("residual_map: sensors' grids differ in shape", path=path)
    coef = np.stack(grids)
    holes = None
    if any(rd["sensors"][s.id].get("holes") for s in lay.sensors):
        holes = np.zeros((len(lay.sensors),) + coef.shape[2:], bool)
        for si, s in enumerate(lay.sensors):
            ij = np.asarray(rd["sensors"][s.id].get("holes") or np.zeros((0, 2)), np.int64).reshape(-1, 2)
            if len(ij) and (ij.min() < 0 or np.any(ij.max(0) >= coef.shape[2:])):
                raise FormatError(f"residual_map: sensor {s.id}'s holes lie off its grid", path=path)
            holes[si, ij[:, 0], ij[:, 1]] = True
    dist, slopes = _map_trust(rd, lay, coef.shape[2:], path)
    return ResidualMap(float(rd["step_mm"]), origin, coef, rd.get("info", {}), holes, dist, slopes)


def _map_trust(rd, lay, grid, path):
    """The residual map's distances to the samples and error slopes, or (None, None)."""
    if "error_slope_v_per_mm" not in rd or not all(
        "sample_distance_mm" in rd["sensors"][s.id] for s in lay.sensors
    ):
        return None, None
    want = (2 * grid[0], 2 * grid[1])
    dist = np.zeros((len(lay.sensors),) + want)
    for si, s in enumerate(lay.sensors):
        d = np.asarray(rd["sensors"][s.id]["sample_distance_mm"], float)
        if d.shape != want:
            raise FormatError(
                f"residual_map: sensor {s.id}'s sample_distance_mm is {d.shape}, its grid needs {want}",
                path=path,
            )
        dist[si] = d
    slopes = np.array([float(rd["error_slope_v_per_mm"].get(c, 0.0)) for c in lay.channels])
    return dist, slopes


def _dense_form(terms, coef, harmonics):
    """The full basis as the kernels' dense product form (see kernels' docstring)."""
    funcs = [(0, 0)] + [(h, sx) for h in sorted(harmonics) for sx in (0, 1)]
    index = {f: i for i, f in enumerate(funcs)}
    nl = len(funcs)
    nlp = -(-nl // 4) * 4  # rows padded with zeros to a multiple of 4
    dense = np.zeros(coef.shape[:2] + (nl * nlp,))
    for t, (m, sx, n, sy) in enumerate(terms):
        dense[:, :, index[(m, sx)] * nlp + index[(n, sy)]] = coef[:, :, t]
    odd = int(all(h % 2 == 1 for h in harmonics))  # the kernel then steps over odd harmonics
    head = np.array([[-1, nl, nlp, odd]] + [[m, sx, m, sx] for m, sx in funcs], dtype=np.int64)
    return head, dense


def world_components(axes):
    """World field components a sensor's axes need: x/y channels mix Fx, Fy; z needs Fz."""
    comps = set()
    for a in axes:
        comps |= {0, 1} if a in ("x", "y") else {2}
    return sorted(comps)


def _per_item(doc, key, names, path):
    """(len(names), 2) pairs of numbers under doc[key] by name, or None without the key."""
    if key not in doc:
        return None
    vals = doc[key]
    out = np.zeros((len(names), 2))
    for i, n in enumerate(names):
        v = vals.get(n)
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v)):
            raise FormatError(f"{key}.{n}: expected two numbers; got {v!r}", path=path)
        out[i] = v
    if not np.all(np.isfinite(out)):
        raise FormatError(f"{key}: numbers must be finite", path=path)
    return out


def _per_channel(doc, key, lay, path):
    vals = doc[key]
    missing = [c for c in lay.channels if c not in vals]
    if missing:
        raise FormatError(f"{key}: no value for channel {missing[0]}", path=path)
    return np.array([float(vals[c]) for c in lay.channels])


def model_fingerprint(model):
    """``model.fingerprint()``, as a function."""
    return model.fingerprint()


def check_model_fits_log(model, layout, log_path="<log>", model_path="<model>"):
    """``model.check_fits(layout, ...)``, as a function."""
    model.check_fits(layout, log_path, model_path)


def load_model(path):
    """Return the FieldModel in a model JSON file."""
    if isinstance(path, FieldModel):
        return path
    doc = read_json(path, "model")
    return FieldModel.from_dict(doc, path=str(path), validated=True)
