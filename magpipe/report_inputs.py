"""The report's inputs: the trajectories (as :class:`RunData`), the reference log and the
model for the Cramer-Rao bound, as the estimate used it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .io.trajectory import TRAJ_COLUMNS

__all__ = ["RunData", "load_run", "load_reference", "same_file", "find_model", "bound_model"]

TRAJ_READ = tuple(c for c in TRAJ_COLUMNS if c not in ("periods_x", "periods_y", "flags"))
OPTIONAL_READ = ("flags",)  # bitmask of magpipe.flags F_*; absent in older files read as 0


@dataclass
class RunData:
    """One trajectory of the report: its columns, metadata and (with a reference) errors.

    ``ref_idx`` (N,) indexes the reference log's samples at the trajectory's t_s;
    ``err`` maps ``x``, ``y``, ``theta`` to (N,) errors in um / urad.
    """

    index: int
    path: str
    label: str
    meta: dict
    cols: dict
    ref_idx: np.ndarray | None = None
    err: dict | None = None

    @property
    def dof(self):
        return int(self.meta.get("settings", {}).get("dof", 2))

    @property
    def solver(self):
        return str(self.meta.get("solver", "?"))


def load_run(path, index):
    from .io.table import iter_batches, open_table
    from .io.trajectory import TRAJ_FORMAT

    pf, meta = open_table(path, TRAJ_FORMAT)
    names = set(pf.schema_arrow.names)
    read = TRAJ_READ + tuple(c for c in OPTIONAL_READ if c in names)
    parts = list(iter_batches(pf, read, path))
    if not parts or not sum(len(p["t_s"]) for p in parts):
        raise InputError("the trajectory has no samples", path=path)
    cols = {c: np.concatenate([p[c] for p in parts]) for c in read}
    cols["valid"] = cols["valid"].astype(bool)
    if "flags" not in cols:
        cols["flags"] = np.zeros(len(cols["t_s"]), np.int64)
    cols["flags"] = np.nan_to_num(cols["flags"], nan=0.0).astype(np.int64)  # nulls (read as NaN): none set
    return RunData(index, str(path), Path(str(path)).stem, meta, cols)


def load_reference(path):
    from .io.log import read_log

    lg = read_log(path)
    if not lg.has_reference:
        raise InputError(
            "the log has no reference columns x_mm, y_mm; a report's accuracy "
            "needs a log with the true positions",
            path=path,
        )
    ref = {"t_s": lg.t_s, **lg.reference}
    ref["channels_ok"] = np.isfinite(lg.readings_v)
    return lg, ref


def same_file(logged, reference, traj_path):
    """Whether the log a trajectory names is the reference (unknown counts as the same)."""
    if not logged:
        return True
    cands = [Path(logged)] if Path(logged).is_absolute() else [Path(logged), Path(traj_path).parent / logged]
    for c in cands:
        if c.is_file():
            try:
                return c.samefile(reference)
            except OSError:
                return False
    return Path(logged).name == Path(reference).name


def find_model(run, model_path):
    """The model for the bound (``model_path``, else the trajectory's), or None and why not."""
    from .field.model import load_model

    if model_path is None:
        p = run.meta.get("model_path")
        if not p:
            return None, (f"{run.label}: no Cramer-Rao bound: the trajectory names no model (give --model)")
        cands = [Path(p)] if Path(p).is_absolute() else [Path(p), Path(run.path).parent / p]
        found = next((c for c in cands if c.is_file()), None)
        if found is None:
            return None, f"{run.label}: no Cramer-Rao bound: model {p} not found (give --model)"
        model_path = found
    model = load_model(model_path)
    return model, None


def bound_model(model, run, model_path):
    """The model as the estimate used it: its gap and assumed noise; checked against the layout."""
    from .layout import Layout

    if run.meta.get("layout"):
        model.check_fits(Layout.from_dict(run.meta["layout"]), run.path, str(model_path))
    used = run.meta.get("model") or {}
    # the same preparation as estimate's: its gap, then its noise (the fingerprint covers both)
    if used.get("gap_mm") is not None:
        model = model.with_gap(float(used["gap_mm"]))
    noise = run.meta.get("noise_v")
    if isinstance(noise, dict) and all(ch in noise for ch in model.channels):
        model = model.with_noise([noise[ch] for ch in model.channels])
    fp = used.get("fingerprint")
    note = None
    if fp and fp != model.fingerprint():
        note = (
            f"{run.label}: the model for the Cramer-Rao bound ({model_path}) is not the one the estimate used"
        )
    return model, note
