"""Where magpipe keeps what it can recompute: ``$MAGPIPE_CACHE_DIR``, else ``~/.cache/magpipe``
(the Halbach field's tables, the record of documents that passed their schema)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir"]


def cache_dir(folder=None):
    """``folder`` if given, else magpipe's cache folder (not created here)."""
    if folder is None:
        folder = os.environ.get("MAGPIPE_CACHE_DIR") or Path.home() / ".cache" / "magpipe"
    return Path(folder).expanduser()
