"""Atomic output: write to a temp file in the target's folder, then ``os.replace``.

An interrupted or failed command leaves no partial file and keeps any older
output intact; an output path that is one of the inputs is refused.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from pathlib import Path

from .errors import InputError

__all__ = ["atomic_path", "check_not_input"]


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


@contextlib.contextmanager
def atomic_path(path, suffix=None):
    """Yield a temporary path beside ``path``; rename it over ``path`` on success.

    ``path`` of ``-`` yields a temp path whose bytes are copied to stdout on success.
    On any exception the temporary file is removed and the exception propagates.
    """
    to_stdout = str(path) == "-"
    if to_stdout:
        folder = None
        suffix = suffix or ""
    else:
        target = Path(path)
        folder = target.parent if str(target.parent) else Path(".")
        if not folder.is_dir():
            raise InputError(f"output folder {folder} does not exist", path=path)
        suffix = suffix if suffix is not None else target.suffix
    try:
        fd, tmp = tempfile.mkstemp(prefix=".magpipe-", suffix=(suffix or "") + ".tmp", dir=folder)
    except OSError as exc:
        raise InputError(f"cannot write the output ({exc.strerror})", path=path) from None
    os.close(fd)
    # mkstemp makes the file 0600; give it the permissions an ordinary new file gets
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield Path(tmp)
        if to_stdout:
            with open(tmp, "rb") as fh:
                out = sys.stdout.buffer
                while chunk := fh.read(1 << 20):
                    out.write(chunk)
                out.flush()
            os.unlink(tmp)
        else:
            os.replace(tmp, target)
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
