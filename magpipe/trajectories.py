"""Platen trajectories for the simulator: named motion profiles and trajectory files.

Each profile maps sample times (s) to poses: x_mm, y_mm, theta_rad.  The extents are
in pitches so a profile covers the same phases on any array; every profile starts
within a quarter pitch of the origin (the mechanical zero), as a logged run would.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["TRAJECTORIES", "trajectory_poses", "read_trajectory_file"]


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def zigzag(t, duration, pitch, rate):
    """Kawato-Kim's zigzag: x sweeps two pitches back and forth while y steps along.

    1.2 legs a second, 8 to 24: legs at most ~130 mm/s, and from 20 s on (simulate's
    default) lines pitch/12 apart, which determine every model fit offers (harmonics to 9,
    full basis); a short run keeps 8 legs."""
    n_legs = int(np.clip(round(1.2 * duration), 8, 24))
    u = t / duration * n_legs
    leg = np.floor(u)
    frac = u - leg
    x = 2 * pitch * np.where(leg % 2 == 0, frac, 1 - frac)
    y = 2 * pitch * (u / n_legs)
    return x, y, np.zeros_like(t)


def steps(t, duration, pitch, rate):
    """4 mm steps with standstill between them (Kawato-Kim Fig. 6), and 10 um steps."""
    n = 10
    k = np.minimum((t / duration * n).astype(int), n - 1)
    frac = t / duration * n - k
    big = 4.0 * np.minimum(k, 5) + 4.0 * _smoothstep((frac - 0.1) / 0.1) * (k < 5)
    small = 0.010 * np.maximum(k - 5, 0)
    x = big + small
    y = 0.5 * big
    return x, y, np.zeros_like(t)


def _approach(t, duration, start, poses):
    """From the origin to the profile's first pose in the first tenth of the run, then the profile."""
    u = _smoothstep(t / (0.1 * duration))
    x, y, th = poses
    return (
        np.where(t < 0.1 * duration, u * start[0], x),
        np.where(t < 0.1 * duration, u * start[1], y),
        np.where(t < 0.1 * duration, u * start[2], th),
    )


def circle(t, duration, pitch, rate):
    """Two turns of a circle of radius 0.5 pitch about (1, 1) pitch with +-5 deg rotation,
    reached from the origin (so it stays inside a two-pitch calibration raster)."""
    tc = np.maximum(t - 0.1 * duration, 0.0)
    w = 2 * np.pi * 2 / (0.9 * duration)
    r = 0.5 * pitch
    poses = (pitch + r * np.cos(w * tc), pitch + r * np.sin(w * tc), np.deg2rad(5.0) * np.sin(0.5 * w * tc))
    return _approach(t, duration, (pitch + r, pitch, 0.0), poses)


def fast(t, duration, pitch, rate):
    """Along x with a speed that rises to 0.4 pitch per sample and falls back."""
    vmax = 0.4 * pitch * rate  # mm/s
    u = t / duration
    # v = vmax sin^2(pi u): x = vmax T (u/2 - sin(2 pi u)/(4 pi))
    x = vmax * duration * (u / 2 - np.sin(2 * np.pi * u) / (4 * np.pi))
    y = 0.25 * pitch * np.sin(2 * np.pi * u)
    return x, y, np.zeros_like(t)


def sweeps(t, duration, pitch, rate):
    """Fast sweeps over +-2.4 pitches in x, at up to 0.4 pitch per sample (speed ~ sin^2),
    back and forth, with a slow wave in y: hard moves that stay over a 12-pitch array. The
    first sweep starts at the origin, half way."""
    span = 4.8 * pitch
    vmax = 0.4 * pitch * rate
    period = 2 * span / vmax  # one sweep: the mean speed is vmax / 2
    u = t / period + 0.5
    k = np.floor(u)
    f = u - k
    s = span * (f - np.sin(2 * np.pi * f) / (2 * np.pi))
    x = np.where(k % 2 == 0, -span / 2 + s, span / 2 - s)
    y = 0.2 * pitch * np.sin(2 * np.pi * t / (4 * period))
    return x, y, np.zeros_like(t)


def rotation(t, duration, pitch, rate):
    """Rotation sweeps +-16 deg (Kawato-Kim's range) while the platen wanders about (1, 1) pitch."""
    tc = np.maximum(t - 0.1 * duration, 0.0)
    u = tc / (0.9 * duration)
    th = np.deg2rad(16.0) * np.sin(2 * np.pi * u)
    poses = (
        pitch + 0.3 * pitch * np.sin(2 * np.pi * 3 * u),
        pitch + 0.2 * pitch * np.sin(2 * np.pi * 2 * u),
        th,
    )
    return _approach(t, duration, (pitch, pitch, 0.0), poses)


def raster(t, duration, pitch, rate):
    """A calibration raster: 250 serpentine lines over two pitches (~0.4 mm apart), with a
    rotation of +-5 deg that cycles every 7.3 lines, so that each sensor sees every world
    point at several headings (a slow rotation ties the heading to the position: a field
    map then absorbs heading-dependent errors such as an x/y gain mismatch on the raster
    and gets them wrong on any other run)."""
    n_lines = 250
    u = t / duration * n_lines
    line = np.floor(u)
    frac = u - line
    span = 2 * pitch
    x = span * np.where(line % 2 == 0, frac, 1 - frac)
    y = span * (line + frac) / n_lines
    th = np.deg2rad(5.0) * np.sin(2 * np.pi * u / 7.3)
    return x, y, th


def standstill(t, duration, pitch, rate):
    """The platen at rest at (0.2, 0.15) pitch."""
    return np.full_like(t, 0.2 * pitch), np.full_like(t, 0.15 * pitch), np.zeros_like(t)


TRAJECTORIES = {f.__name__: f for f in (zigzag, steps, circle, fast, sweeps, rotation, raster, standstill)}


def trajectory_poses(name, t_s, duration_s, pitch_mm, rate_hz):
    """Poses (N, 3) of a named profile at times t_s."""
    if name not in TRAJECTORIES:
        raise InputError(f"trajectory must be one of {', '.join(TRAJECTORIES)} or a file; got {name!r}")
    x, y, th = TRAJECTORIES[name](np.asarray(t_s, float), float(duration_s), float(pitch_mm), float(rate_hz))
    return np.stack([x, y, th], axis=1)


def read_trajectory_file(path):
    """Read a trajectory CSV/Parquet of t_s, x_mm, y_mm[, theta_rad]: returns (t_s, poses)."""
    import pandas as pd

    p = str(path)
    try:
        if p.endswith(".parquet"):
            df = pd.read_parquet(p)
        else:
            df = pd.read_csv(p, sep=None, engine="python")
    except FileNotFoundError:
        raise InputError("no such file", path=path) from None
    except Exception as exc:  # pandas raises many types for unreadable files
        raise InputError(f"not a readable trajectory table ({type(exc).__name__})", path=path) from None
    for col in ("t_s", "x_mm", "y_mm"):
        if col not in df.columns:
            raise InputError(f"missing column {col}", path=path, column=col)
    cols = ["t_s", "x_mm", "y_mm"] + (["theta_rad"] if "theta_rad" in df.columns else [])
    out = {}
    for col in cols:
        v = pd.to_numeric(df[col], errors="coerce").to_numpy(float)
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise InputError(
                f"expected a number; got {df[col].iloc[bad[0]]!r}", path=path, row=int(bad[0]) + 1, column=col
            )
        out[col] = v
    d = np.diff(out["t_s"])
    if np.any(d <= 0):
        i = int(np.flatnonzero(d <= 0)[0]) + 1
        raise InputError(
            f"t_s must increase; got {out['t_s'][i]!r} after {out['t_s'][i - 1]!r}",
            path=path,
            row=i + 1,
            column="t_s",
        )
    th = out.get("theta_rad", np.zeros_like(out["t_s"]))
    return out["t_s"], np.stack([out["x_mm"], out["y_mm"], th], axis=1)
