"""Simulated Hall logs: a trajectory, a field, sensor imperfections and noise.

The field is either a Fourier model (the seeds' form, or any basis and harmonics)
or the physical Halbach matrix of :mod:`magpipe.field.halbach`.  Reference columns
carry the truth.  Everything random comes from one ``np.random.Generator`` seeded
by ``seed``: the same seed gives the same bytes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from .errors import InputError
from .field.basis import basis_matrix
from .field.model import FieldModel, make_terms, world_components
from .io.log import LogWriter
from .layout import load_layout
from .trajectories import read_trajectory_file, trajectory_poses

__all__ = ["Imperfections", "realistic_head", "SimResult", "simulate", "default_truth_model", "FIELDS"]

FIELDS = ("fourier", "halbach")


@dataclass(frozen=True)
class Imperfections:
    """Sensor imperfections, each a 1-sigma spread drawn once per sensor or channel.

    noise_v : white reading noise, V rms
    offset_v : channel offsets, V
    gain : relative gain error of each channel
    misalign_rad : in-plane rotation of each sensor's axes
    position_mm : error of each sensor's position on the platen (x and y)
    axis_rad : in-plane error of each channel's own axis (on top of its sensor's rotation)
    tilt_rad : out-of-plane tilt of each channel's axis: an in-plane axis leans towards z,
        a z axis towards its sensor's x axis turned by the channel's in-plane error
    uniform : draw each imperfection uniformly within +-spread (a tolerance: "+-20 mV
        offsets, +-2 % gains") instead of as a normal of that sigma

    :func:`realistic_head` gives a head built to ordinary tolerances.
    """

    noise_v: float = 1e-3
    offset_v: float = 0.0
    gain: float = 0.0
    misalign_rad: float = 0.0
    position_mm: float = 0.0
    axis_rad: float = 0.0
    tilt_rad: float = 0.0
    uniform: bool = False


def realistic_head(noise_v=1e-3):
    """A head to ordinary tolerances: +-20 mV offsets, +-2 % gains, +-0.1 mm positions,
    channel axes up to 1 deg off in and out of plane (uniform draws)."""
    one = np.deg2rad(1.0)
    return Imperfections(
        noise_v=noise_v, offset_v=0.02, gain=0.02, position_mm=0.1, axis_rad=one, tilt_rad=one, uniform=True
    )


@dataclass
class SimResult:
    output: str
    samples: int
    duration_s: float
    field: str

    def summary(self):
        return (
            f"simulated {self.samples} samples ({self.duration_s:g} s) of the "
            f"{self.field} field -> {self.output}"
        )


def default_truth_model(layout, basis="separable", harmonics=(1, 5), amplitude_v=0.4, seed=0):
    """A plausible true Fourier field for a layout (Halbach-like, per-sensor variations).

    In-plane components follow Kawato-Kim's eq. (1): ``Fx ~ A sin(kX) + A/h^2 sin(h kX)``
    plus small cross terms in Y; ``Fy`` the same with X and Y swapped; ``Fz`` follows the
    patent, ``A cos(kX) + A cos(kY)``.  With ``full``, product terms
    ``trig(m kX) trig(n kY)`` of amplitude ``0.3 A / (m n)`` join them.
    """
    rng = np.random.default_rng(seed)
    terms = make_terms(basis, harmonics)
    coef = np.zeros((len(layout.sensors), 3, len(terms)))
    for si, s in enumerate(layout.sensors):
        for j in world_components(s.axes):
            for t, (m, sx, n, sy) in enumerate(terms):
                h = max(m, n)
                a = amplitude_v / h**2
                if j == 0:  # Fx: sin in X, cross terms in Y
                    v = a if (n == 0 and sx == 1) else (0.03 * a if (m == 0 and sy == 1) else 0)
                elif j == 1:
                    v = a if (m == 0 and sy == 1) else (0.03 * a if (n == 0 and sx == 1) else 0)
                else:
                    v = a if ((n == 0 and sx == 0) or (m == 0 and sy == 0)) else 0
                if m and n:
                    v = 0.3 * amplitude_v / (m * n) * (1 if (sx + sy + j) % 2 else 0.5)
                coef[si, j, t] = v * (1 + 0.05 * rng.standard_normal()) if v else 0.0
    return FieldModel(
        layout=layout,
        basis=basis,
        harmonics=tuple(sorted(harmonics)),
        coef=coef,
        offset_v=np.zeros(len(layout.channels)),
        noise_v=np.full(len(layout.channels), 1e-3),
        gap_mm=layout.gap_mm,
    )


class _FourierSource:
    def __init__(self, model):
        self.model = model
        self.terms = model.terms
        self.k = 2 * np.pi / model.pitch_mm

    def world_field_v(self, si, px, py):
        f = basis_matrix(self.terms, self.k, px, py) @ self.model.coef[si].T
        if self.model.residual_map is not None:  # a truth with a non-periodic distortion
            from .fieldmap import residual_field_v

            f = f + residual_field_v(self.model.residual_map, si, px, py)[0]
        return f


class _HalbachSource:
    def __init__(self, field, layout):
        self.field = field
        self.sens = [s.sensitivity_v_per_t for s in layout.sensors]

    def world_field_v(self, si, px, py):
        return self.field.field_t(px, py) * self.sens[si]


def _draw(rng, layout, imp):
    """Draw the run's imperfections once; returns a dict of arrays."""
    n_s, n_c = len(layout.sensors), len(layout.channels)

    def draw(shape):
        return rng.uniform(-1.0, 1.0, shape) if imp.uniform else rng.standard_normal(shape)

    # the first four in this order whatever else is drawn: old seeds give the same heads
    drawn = {
        "position_mm": draw((n_s, 2)) * imp.position_mm,
        "misalign_rad": draw(n_s) * imp.misalign_rad,
        "gain": 1.0 + draw(n_c) * imp.gain,
        "offset_v": draw(n_c) * imp.offset_v,
    }
    if imp.axis_rad or imp.tilt_rad:
        drawn["axis_rad"] = draw(n_c) * imp.axis_rad
        drawn["tilt_rad"] = draw(n_c) * imp.tilt_rad
    return drawn


def _readings(source, layout, poses, drawn):
    """Noise-free readings (N, C) in V at true poses (N, 3)."""
    out = np.empty((len(poses), len(layout.channels)))
    c0, s0 = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    col = 0
    for si, s in enumerate(layout.sensors):
        dx = s.x_mm + drawn["position_mm"][si, 0]
        dy = s.y_mm + drawn["position_mm"][si, 1]
        px = poses[:, 0] + c0 * dx - s0 * dy
        py = poses[:, 1] + s0 * dx + c0 * dy
        f = source.world_field_v(si, px, py)
        for a in s.axes:
            # the channel's axis in the world: in-plane angle phi, tilt tau out of the plane
            phi = poses[:, 2] + drawn["misalign_rad"][si] + {"x": 0.0, "y": np.pi / 2, "z": 0.0}[a]
            phi = phi + drawn["axis_rad"][col] if "axis_rad" in drawn else phi
            tau = drawn["tilt_rad"][col] if "tilt_rad" in drawn else 0.0
            inplane = np.cos(phi) * f[:, 0] + np.sin(phi) * f[:, 1]
            if a == "z":
                out[:, col] = np.cos(tau) * f[:, 2] + np.sin(tau) * inplane
            else:
                out[:, col] = np.cos(tau) * inplane + np.sin(tau) * f[:, 2]
            col += 1
    return out * drawn["gain"] + drawn["offset_v"]


def simulate(
    layout,
    output,
    *,
    trajectory="zigzag",
    rate_hz=800.0,
    duration_s=20.0,
    seed=1,
    field="fourier",
    basis="separable",
    harmonics=(1, 5),
    amplitude_v=0.4,
    imperfections=None,
    halbach=None,
    truth_model=None,
    field_seed=0,
    sensor_seed=0,
    gap_mm=None,
    batch_samples=500_000,
):
    """Simulate a Hall log and write it to ``output``; return a :class:`SimResult`.

    Parameters
    ----------
    layout : Layout, path or built-in name
    trajectory : a profile name (see ``magpipe.trajectories.TRAJECTORIES``) or a CSV/Parquet
        file of ``t_s, x_mm, y_mm[, theta_rad]`` (then rate and duration come from the file)
    rate_hz, duration_s : sampling rate (Hz) and length (s) of a named profile
    seed : int, seeds the run's random draws (noise, sensor imperfections)
    field_seed : int, seeds the true Fourier field's per-sensor variations (the same array
        across runs unless changed)
    sensor_seed : int, seeds the sensors' offsets, gains, misalignments and position errors
        (the same platen across runs unless changed)
    field : ``fourier`` or ``halbach``
    basis, harmonics, amplitude_v : the true Fourier field (``field="fourier"``)
    imperfections : Imperfections
    halbach : magpipe.field.halbach.HalbachConfig for ``field="halbach"``
    truth_model : FieldModel, overrides the default Fourier truth
    gap_mm : float, the sensors' air gap, mm.  Fourier: the truth moved there by
        ``FieldModel.with_gap`` (Laplace decay) and a ``z_mm`` reference column added
        (none when None: the truth's own gap).  Halbach: the config's gap (default the
        layout's); its logs always carry ``z_mm``.
    """
    layout = load_layout(layout)
    imp = imperfections or Imperfections()
    if field not in FIELDS:
        raise InputError(f"field must be one of {', '.join(FIELDS)}; got {field!r}")
    if rate_hz <= 0 or duration_s <= 0:
        raise InputError(f"rate and duration must be positive; got {rate_hz} Hz, {duration_s} s")
    if gap_mm is not None and not (isinstance(gap_mm, (int, float)) and 0 < gap_mm < np.inf):
        raise InputError(f"gap_mm must be a positive number; got {gap_mm!r}")
    rng = np.random.default_rng(seed)
    # the sensors' imperfections belong to the hardware, not to the run: their own seed
    drawn = _draw(np.random.default_rng(sensor_seed), layout, imp)
    meta = {
        "simulation": {
            "field": field,
            "seed": seed,
            "sensor_seed": sensor_seed,
            "imperfections": asdict(imp),
            "drawn": {k: np.asarray(v).tolist() for k, v in drawn.items()},
        }
    }
    if field == "fourier":
        truth = truth_model or default_truth_model(layout, basis, harmonics, amplitude_v, field_seed)
        truth = replace(truth, noise_v=np.full(len(layout.channels), max(imp.noise_v, 1e-9)))
        truth = truth.with_gap(gap_mm)  # the log's truth, at the log's gap
        z_mm = None if gap_mm is None else truth.gap_mm
        source = _FourierSource(truth)
        meta["simulation"]["truth_model"] = truth.to_dict()
    else:
        from .field.halbach import HalbachConfig, HalbachField

        cfg = halbach or HalbachConfig(gap_mm=layout.gap_mm if gap_mm is None else gap_mm)
        if gap_mm is not None and abs(float(gap_mm) - cfg.gap_mm) > 1e-12:
            raise InputError(
                f"gap_mm {gap_mm} differs from the Halbach config's gap_mm {cfg.gap_mm}; give one of them"
            )
        z_mm = cfg.gap_mm
        source = _HalbachSource(HalbachField(cfg), layout)
        meta["simulation"]["halbach"] = asdict(cfg)
    if str(trajectory) in _profile_names():
        n = int(round(duration_s * rate_hz))
        t_all = None
        meta["simulation"].update(trajectory=str(trajectory), rate_hz=rate_hz, duration_s=duration_s)
    else:
        t_all, poses_all = read_trajectory_file(trajectory)
        n = len(t_all)
        duration_s = float(t_all[-1] - t_all[0]) if n > 1 else 0.0
        meta["simulation"].update(trajectory=str(trajectory))
    with LogWriter(output, layout, meta) as w:
        for i0 in range(0, n, batch_samples):
            i1 = min(n, i0 + batch_samples)
            if t_all is None:
                t = np.arange(i0, i1) / rate_hz
                poses = trajectory_poses(str(trajectory), t, duration_s, layout.pitch_mm, rate_hz)
            else:
                t, poses = t_all[i0:i1], poses_all[i0:i1]
            v = _readings(source, layout, poses, drawn)
            v += rng.standard_normal(v.shape) * imp.noise_v
            ref = {"x_mm": poses[:, 0], "y_mm": poses[:, 1], "theta_rad": poses[:, 2]}
            if z_mm is not None:
                ref["z_mm"] = np.full(len(t), z_mm)
            w.write_batch(t, v, ref)
    return SimResult(str(output), n, duration_s, field)


def _profile_names():
    from .trajectories import TRAJECTORIES

    return set(TRAJECTORIES)
