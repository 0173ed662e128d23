"""The batch manifest: a CSV of runs, one a row, read and checked in one pass.

Columns ``label, log, model`` and optionally ``solver, dof, reference, caltable,
start_x_mm, start_y_mm``; relative paths are relative to the manifest's folder.  Every
problem is an :class:`InputError` naming the manifest, the data row (1-based, header
excluded) and the column.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path

from .errors import InputError

__all__ = ["RunSpec", "read_manifest", "MANIFEST_COLUMNS", "REQUIRED_COLUMNS", "SOLVERS"]

REQUIRED_COLUMNS = ("label", "log", "model")
OPTIONAL_COLUMNS = ("solver", "dof", "reference", "caltable", "start_x_mm", "start_y_mm")
MANIFEST_COLUMNS = REQUIRED_COLUMNS + OPTIONAL_COLUMNS
SOLVERS = ("nls", "glsdc", "ekf", "ukf")
FILE_COLUMNS = ("log", "model", "reference", "caltable")
RESERVED_LABELS = ("summary.parquet", "summary.json")  # OUTDIR's own files
# a label names the run's folder: no separators, no leading dot, nothing a shell needs quoted
_LABEL = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9._-]{0,127}$")


@dataclass(frozen=True)
class RunSpec:
    """One run of a batch: absolute input paths and the estimate's options.

    ``row`` is the manifest's data row (1-based).  Paths are strings so a spec pickles
    small: workers read the files themselves.
    """

    row: int
    label: str
    log: str
    model: str
    solver: str = "nls"
    dof: int = 2
    reference: str | None = None
    caltable: str | None = None
    start_x_mm: float | None = None
    start_y_mm: float | None = None

    def files(self):
        """The run's input files: ``{role: path}`` of those given."""
        return {k: getattr(self, k) for k in FILE_COLUMNS if getattr(self, k) is not None}

    def options(self):
        """What, beside the input files' contents, decides the run's outputs."""
        d = asdict(self)
        return {k: d[k] for k in ("solver", "dof", "start_x_mm", "start_y_mm")} | {
            "report": self.reference is not None,
            "caltable": self.caltable is not None,
        }


def _path(value, base, where):
    p = Path(value).expanduser()
    p = p if p.is_absolute() else base / p
    if not p.exists():
        raise InputError(f"no such file: {p}", **where)
    if p.is_dir():
        raise InputError(f"{p} is a folder, expected a file", **where)
    return str(p.resolve())


def _float_mm(value, where):
    try:
        v = float(value)
    except ValueError:
        raise InputError(f"expected a number (mm); got {value!r}", **where) from None
    if not math.isfinite(v):
        raise InputError(f"expected a finite number (mm); got {value!r}", **where)
    return v


def _header(reader, path):
    try:
        header = next(reader)
    except StopIteration:
        raise InputError(
            f"empty manifest; expected a header row with {', '.join(REQUIRED_COLUMNS)}", path=path
        ) from None
    names = [h.strip() for h in header]
    for i, name in enumerate(names):
        if name not in MANIFEST_COLUMNS:
            raise InputError(
                f"unknown column {name!r} (header field {i + 1}); expected {', '.join(MANIFEST_COLUMNS)}",
                path=path,
                column=name or f"#{i + 1}",
            )
        if name in names[:i]:
            raise InputError("the column appears twice in the header", path=path, column=name)
    for name in REQUIRED_COLUMNS:
        if name not in names:
            raise InputError(
                f"missing column; a manifest needs {', '.join(REQUIRED_COLUMNS)}", path=path, column=name
            )
    return names


def _spec(row_no, values, base, path):
    def where(col):
        return {"path": path, "row": row_no, "column": col}

    for col in REQUIRED_COLUMNS:
        if not values.get(col):
            raise InputError("empty; every run needs a label, a log and a model", **where(col))
    label = values["label"]
    if not _LABEL.match(label):
        raise InputError(
            f"a label names the run's folder: letters, digits, '.', '_' and '-', not starting "
            f"with '.' or '-', at most 128; got {label!r}",
            **where("label"),
        )
    if label.casefold() in RESERVED_LABELS:
        raise InputError(
            f"{label!r} is the name of the batch's summary file; choose another label", **where("label")
        )
    solver = values.get("solver") or "nls"
    if solver not in SOLVERS:
        raise InputError(f"expected one of {', '.join(SOLVERS)}; got {solver!r}", **where("solver"))
    dof = values.get("dof") or "2"
    if dof not in ("2", "3"):
        raise InputError(f"expected 2 or 3; got {dof!r}", **where("dof"))
    files = {c: _path(values[c], base, where(c)) for c in FILE_COLUMNS if values.get(c)}
    starts = {c: _float_mm(values[c], where(c)) for c in ("start_x_mm", "start_y_mm") if values.get(c)}
    return RunSpec(row=row_no, label=label, solver=solver, dof=int(dof), **files, **starts)


def read_manifest(path):
    """Read a batch manifest; return its runs as a list of :class:`RunSpec`.

    Raises InputError (file, row, column) on a missing or unknown column, an empty or
    duplicate label, a bad solver, dof or start, an input file that does not exist, or a
    manifest without runs.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError("no such file", path=path) from None
    except IsADirectoryError:
        raise InputError("is a folder, expected a manifest CSV", path=path) from None
    except UnicodeDecodeError:
        raise InputError("not a UTF-8 text file", path=path) from None
    base = path.resolve().parent
    reader = csv.reader(text.splitlines())
    try:
        names = _header(reader, path)
        specs, seen = [], {}
        for row_no, fields in enumerate((f for f in reader if any(v.strip() for v in f)), start=1):
            if len(fields) > len(names):
                raise InputError(
                    f"{len(fields)} fields, the header has {len(names)} columns", path=path, row=row_no
                )
            values = {n: v.strip() for n, v in zip(names, fields, strict=False)}
            spec = _spec(row_no, values, base, path)
            key = spec.label.casefold()  # folders of a case-insensitive file system must differ too
            if key in seen:
                raise InputError(
                    f"label {spec.label!r} is already the label of row {seen[key]}",
                    path=path,
                    row=row_no,
                    column="label",
                )
            seen[key] = row_no
            specs.append(spec)
    except csv.Error as exc:
        raise InputError(f"not a readable CSV ({exc})", path=path) from None
    if not specs:
        raise InputError("no runs: the manifest has a header but no rows", path=path)
    return specs
