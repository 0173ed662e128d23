"""Safe output: a temp file beside the target, renamed over it on success.

Where ``-o`` points decides how it is written:

- a regular file or a new path: a temp file in the same folder, ``os.replace``d
  over it on success, so a failed or killed run leaves no partial file and keeps
  any older output intact;
- a symlink: resolved, its target replaced the same way; the link stays;
- ``-`` (standard output), a FIFO or a device: written straight through, once the
  whole output is made (in a temp file under ``$TMPDIR``), so a failure sends
  nothing; binary output to a terminal is refused (exit 2).

Temp files are named ``.magpipe-<pid>-<host>-<random><suffix>.tmp``; each run sweeps the
folder it writes in of this host's whose process is gone (a SIGKILL'd run's leftovers).
An output path that is one of the inputs is refused.
"""

from __future__ import annotations

import contextlib
import os
import re
import stat
import sys
import tempfile
from pathlib import Path

from .errors import InputError, UsageError

__all__ = ["atomic_path", "check_not_input", "check_outputs", "sweep_stale", "BINARY_SUFFIXES"]

BINARY_SUFFIXES = (".parquet", ".mcap", ".png", ".npz")
_TMP = re.compile(r"^\.magpipe-(\d+)-([A-Za-z0-9_.]*)-[^/]*\.tmp$")


def _host():
    """This machine's name as it goes into temp file names (a pid means nothing elsewhere)."""
    import socket

    return re.sub(r"[^A-Za-z0-9_.]", "_", socket.gethostname())[:40]


def check_not_input(output, inputs):
    """Raise InputError when ``output`` names the same file as one of ``inputs``."""
    if output is None or str(output) == "-":
        return
    out = Path(output)
    for src in inputs:
        if src is None or str(src) == "-":
            continue
        src = Path(src)
        same = False
        try:
            same = out.exists() and src.exists() and os.path.samefile(out, src)
        except OSError:
            same = out.resolve() == src.resolve()
        if same or out.resolve() == src.resolve():
            raise InputError(f"output would overwrite the input {src}; choose another -o", path=out)


def _is_stream(path):
    """True when ``path`` is ``-`` or an existing FIFO, character or block device."""
    if str(path) == "-":
        return True
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return stat.S_ISFIFO(mode) or stat.S_ISCHR(mode) or stat.S_ISBLK(mode)


def _stdout_is_tty():
    try:
        return os.isatty(sys.stdout.fileno())
    except (AttributeError, ValueError, OSError):
        return False


def _refuse_terminal(path, suffix):
    if str(path) == "-" and (suffix or "").lower() in BINARY_SUFFIXES and _stdout_is_tty():
        kind = (suffix or "").lstrip(".").upper() or "binary"
        raise UsageError(
            f"refusing to write binary {kind} output to a terminal; redirect it "
            f"(> out{suffix}) or pipe it into another command",
            path="-",
        )


def check_outputs(outputs):
    """Check every output can be written before any work: raise InputError or UsageError.

    ``outputs`` maps each output path (``None`` skipped) to its suffix (``.parquet``,
    ``.json``, ...; ``None``: the path's own).  A folder output (plots) is given as
    ``(path, "/")``: it may be created, so its nearest existing parent must be writable.
    """
    items = outputs.items() if isinstance(outputs, dict) else outputs
    for path, suffix in items:
        if path is None:
            continue
        if str(path) == "-":
            _refuse_terminal(path, suffix)
            continue
        if suffix == "/":
            folder = Path(path)
            while not folder.exists() and folder != folder.parent:
                folder = folder.parent
            if not folder.is_dir():
                raise InputError(f"cannot create the folder: {folder} is not a folder", path=path)
            if not os.access(folder, os.W_OK | os.X_OK):
                raise InputError(f"cannot write in folder {folder} (permission denied)", path=path)
            continue
        real = Path(os.path.realpath(path))
        if _is_stream(real):
            if not os.access(real, os.W_OK):
                raise InputError("cannot write the output (permission denied)", path=path)
            continue
        if real.is_dir():
            raise InputError("is a folder; expected a file to write", path=path)
        folder = real.parent
        if not folder.is_dir():
            raise InputError(f"output folder {Path(path).parent} does not exist", path=path)
        if not os.access(folder, os.W_OK | os.X_OK):
            raise InputError(f"cannot write in folder {folder} (permission denied)", path=path)


def _alive(pid):
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, OSError):
        return True  # another user's process, or a pid we cannot ask about: keep its file
    return True


def sweep_stale(folder):
    """Remove ``.magpipe-<pid>-*.tmp`` files in ``folder`` whose process is gone; return them."""
    removed = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for name in names:
        m = _TMP.match(name)
        if m is None or m.group(2) != _host() or _alive(int(m.group(1))):
            continue  # not ours, another machine's (a shared folder), or its run goes on
        with contextlib.suppress(OSError):
            os.unlink(os.path.join(folder, name))
            removed.append(name)
    return removed


def _copy_to(tmp, path):
    """Copy the finished temp file's bytes to stdout, a FIFO or a device."""
    with open(tmp, "rb") as fh:
        if str(path) == "-":
            out = sys.stdout.buffer
            while chunk := fh.read(1 << 20):
                out.write(chunk)
            out.flush()
            return
        with open(path, "wb") as out:
            while chunk := fh.read(1 << 20):
                out.write(chunk)


@contextlib.contextmanager
def atomic_path(path, suffix=None):
    """Yield a temporary path to write; on success it becomes ``path``.

    A regular file or new path gets the temp file renamed over it (a symlink's
    target, the link kept); ``-``, a FIFO or a device gets its bytes copied in.
    On any exception the temporary file is removed and the exception propagates;
    a broken pipe (the reader went away) propagates as ``BrokenPipeError``.
    """
    stream = _is_stream(path)
    if stream:
        folder = None
        suffix = suffix if suffix is not None else ("" if str(path) == "-" else Path(path).suffix)
        _refuse_terminal(path, suffix)
        target = path
    else:
        target = Path(os.path.realpath(path))  # a symlink's target is replaced, not the link
        folder = target.parent
        if not folder.is_dir():
            raise InputError(f"output folder {Path(path).parent} does not exist", path=path)
        if target.is_dir():
            raise InputError("is a folder; expected a file to write", path=path)
        suffix = suffix if suffix is not None else target.suffix
    sweep_stale(folder if folder is not None else tempfile.gettempdir())
    try:
        fd, tmp = tempfile.mkstemp(
            prefix=f".magpipe-{os.getpid()}-{_host()}-", suffix=(suffix or "") + ".tmp", dir=folder
        )
    except OSError as exc:
        raise InputError(f"cannot write the output ({exc.strerror})", path=path) from None
    os.close(fd)
    # mkstemp makes the file 0600: keep an existing file's mode, else an ordinary new file's
    try:
        mode = stat.S_IMODE(os.stat(target).st_mode) if not stream else None
    except OSError:
        mode = None
    if mode is None:
        umask = os.umask(0)
        os.umask(umask)
        mode = 0o666 & ~umask
    os.chmod(tmp, mode)
    try:
        yield Path(tmp)
        if stream:
            _copy_to(tmp, path)
            os.unlink(tmp)
        else:
            os.replace(tmp, target)
    except BrokenPipeError:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, InputError):
            raise
        raise InputError(f"cannot write the output ({exc.strerror or exc})", path=path) from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
