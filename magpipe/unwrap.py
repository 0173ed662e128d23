"""Period counting for trajectories that hold only within-pitch phases or positions.

The patent's rule: the absolute phase is ``X_r = N_x 2 pi + X``, with each jump
between samples taken as the wrapped phase difference in (-pi, pi].  A jump whose
size is near pi cannot say which way the platen went: such jumps are counted as
ambiguous.  The solvers track poses continuously themselves; this serves logs
from other tools (columns ``phase_x_rad, phase_y_rad``, or wrapped ``x_mm, y_mm``).

Wrapped positions repeat on the readings' symmetry lattice, which on a crossed magnet
matrix is finer than the pitch (every (p/2, p/2), :mod:`magpipe.field.symmetry`): given
the lattice, each jump is taken as the step left after the nearest lattice vector, and a
jump near half the look-alike distance is ambiguous.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .io.trajectory import TRAJ_FORMAT

__all__ = ["unwrap_phase", "unwrap_lattice", "unwrap", "UnwrapResult"]

TWO_PI = 2.0 * np.pi


def unwrap_phase(phase_rad, ambiguous_rad=0.9 * np.pi):
    """Return (continuous phase (N,), periods (N,) int64, ambiguous (N,) bool).

    NaN phases stay NaN and are bridged: the jump across them is taken from the
    last finite phase.  ``periods[i]`` is the number of whole periods crossed, so
    ``continuous = periods * 2 pi + phase mod 2 pi``.
    """
    p = np.asarray(phase_rad, float)
    out = np.full_like(p, np.nan)
    amb = np.zeros(p.shape, bool)
    fin = np.flatnonzero(np.isfinite(p))
    if fin.size:
        q = p[fin]
        d = np.diff(q)
        dw = -np.mod(-d + np.pi, TWO_PI) + np.pi  # in (-pi, pi]
        amb_f = np.concatenate([[False], np.abs(dw) >= ambiguous_rad])
        cont = np.concatenate([[q[0]], q[0] + np.cumsum(dw)])
        out[fin] = cont
        amb[fin] = amb_f
    with np.errstate(invalid="ignore"):
        periods = np.floor(out / TWO_PI)
    periods = np.where(np.isfinite(periods), periods, -(2**62)).astype(np.int64)
    return out, periods, amb


def unwrap_lattice(x_mm, y_mm, lattice_mm, ambiguous_frac=0.45):
    """Return (x (N,), y (N,), ambiguous (N,) bool): wrapped positions made continuous.

    Each jump between finite samples loses its nearest vector of ``lattice_mm``
    (((ax, ay), (bx, by)) mm, a reduced basis); a jump left longer than ``ambiguous_frac``
    times the shortest lattice vector cannot say which way the platen went.
    """
    from .field.symmetry import Symmetry

    sym = Symmetry(tuple(map(tuple, lattice_mm)), 0.0)
    x, y = np.asarray(x_mm, float), np.asarray(y_mm, float)
    ox, oy = np.full_like(x, np.nan), np.full_like(y, np.nan)
    amb = np.zeros(x.shape, bool)
    fin = np.flatnonzero(np.isfinite(x) & np.isfinite(y))
    if fin.size:
        dx, dy = np.diff(x[fin]), np.diff(y[fin])
        sx, sy = sym.fold(dx, dy)
        dx, dy = dx - sx, dy - sy
        amb[fin[1:]] = np.hypot(dx, dy) >= ambiguous_frac * sym.lookalike_mm
        ox[fin] = x[fin[0]] + np.concatenate([[0.0], np.cumsum(dx)])
        oy[fin] = y[fin[0]] + np.concatenate([[0.0], np.cumsum(dy)])
    return ox, oy, amb


@dataclass
class UnwrapResult:
    output: str
    samples: int
    ambiguous_x: int
    ambiguous_y: int
    source: str

    def summary(self):
        return (
            f"unwrapped {self.samples} samples from {self.source}: "
            f"{self.ambiguous_x} ambiguous jumps in x, {self.ambiguous_y} in y -> {self.output}"
        )


def _read_any(path):
    """Read a Parquet (any) or CSV table: (dict of columns, magpipe meta or {})."""
    p = str(path)
    if p.endswith(".csv") or p.endswith(".txt"):
        import pandas as pd

        try:
            df = pd.read_csv(p, sep=None, engine="python")
        except FileNotFoundError:
            raise InputError("no such file", path=path) from None
        except Exception as exc:
            raise InputError(f"not a readable CSV table ({type(exc).__name__})", path=path) from None
        return {c: df[c].to_numpy() for c in df.columns}, {}
    from .io.table import iter_batches, open_table

    pf, meta = open_table(path)
    names = pf.schema_arrow.names
    parts = list(iter_batches(pf, names, path))
    return ({c: np.concatenate([b[c] for b in parts]) for c in names} if parts else {}), meta


def unwrap(
    path, output, *, pitch_mm=None, zero_x_mm=None, zero_y_mm=None, ambiguous_rad=0.9 * np.pi, lattice_mm=None
):
    """Count periods in a trajectory of within-pitch phases or positions; write absolute x, y.

    Reads ``phase_x_rad, phase_y_rad`` (phase 0 at the zero) or wrapped ``x_mm, y_mm``;
    writes the table with ``x_mm, y_mm`` made absolute, ``periods_x, periods_y`` and
    ``ambiguous_x, ambiguous_y`` (bool) columns.  The pitch comes from ``pitch_mm`` or
    the file's magpipe metadata (its layout).  Wrapped positions are counted on
    ``lattice_mm`` (the readings' symmetry lattice, ((ax, ay), (bx, by)) mm), else the one
    in the file's metadata (``model.symmetry``), else every pitch.
    """
    from .atomic import check_not_input
    from .io.table import write_table

    check_not_input(output, [path])
    cols, meta = _read_any(path)
    layout = meta.get("layout") or {}
    pitch = pitch_mm if pitch_mm is not None else layout.get("pitch_mm")
    if pitch is None:
        raise InputError("no pitch: the file has no magpipe layout; give --pitch-mm", path=path)
    zero = layout.get("zero", {})
    zx = zero_x_mm if zero_x_mm is not None else zero.get("x_mm", 0.0)
    zy = zero_y_mm if zero_y_mm is not None else zero.get("y_mm", 0.0)
    if "phase_x_rad" in cols and "phase_y_rad" in cols:
        ph = {a: np.asarray(cols[f"phase_{a}_rad"], float) for a in "xy"}
        source = "phase_x_rad, phase_y_rad"
    elif "x_mm" in cols and "y_mm" in cols:
        ph = {
            "x": TWO_PI * (np.asarray(cols["x_mm"], float) - zx) / pitch,
            "y": TWO_PI * (np.asarray(cols["y_mm"], float) - zy) / pitch,
        }
        source = "wrapped x_mm, y_mm"
    else:
        raise InputError("expected columns phase_x_rad, phase_y_rad or x_mm, y_mm", path=path)
    out = {k: np.asarray(v) for k, v in cols.items() if np.asarray(v).dtype.kind in "fiub"}
    counts = {}
    if lattice_mm is None:
        lattice_mm = ((meta.get("model") or {}).get("symmetry") or {}).get("lattice_mm")
    if lattice_mm is not None and source.startswith("wrapped"):
        x, y, amb = unwrap_lattice(cols["x_mm"], cols["y_mm"], lattice_mm, ambiguous_rad / TWO_PI)
        source += f" on the lattice {[list(map(float, v)) for v in lattice_mm]} mm"
        for a, z, c in (("x", zx, x), ("y", zy, y)):
            with np.errstate(invalid="ignore"):
                per = np.floor((c - z) / pitch)
            out[f"{a}_mm"] = c
            out[f"periods_{a}"] = np.where(np.isfinite(per), per, -(2**62)).astype(np.int64)
            out[f"ambiguous_{a}"] = amb
            counts[a] = int(amb.sum())
    for a, z in (("x", zx), ("y", zy)) if not counts else ():
        cont, periods, amb = unwrap_phase(ph[a], ambiguous_rad)
        out[f"{a}_mm"] = z + cont / TWO_PI * pitch
        out[f"periods_{a}"] = periods
        out[f"ambiguous_{a}"] = amb
        counts[a] = int(amb.sum())
    if "t_s" not in out:
        raise InputError("missing column t_s", path=path, column="t_s")
    new_meta = {
        **meta,
        "format": meta.get("format", TRAJ_FORMAT),
        "unwrap": {
            "source": source,
            "pitch_mm": pitch,
            "zero_mm": [zx, zy],
            "ambiguous_rad": ambiguous_rad,
            "ambiguous_x": counts["x"],
            "ambiguous_y": counts["y"],
            "input": str(path),
        },
    }
    write_table(output, out, new_meta)
    return UnwrapResult(str(output), len(out["t_s"]), counts["x"], counts["y"], source)
