"""Where edgenav keeps what it can rebuild (weightless exports, default datasets), and how a
free-text name becomes a file name."""

import os
import re
from pathlib import Path

from edgenav.errors import EdgeNavError

NAME_LIMIT = 64  # characters of a name kept in a file name (the content hash follows it)
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def cache_root() -> Path:
    """``$EDGENAV_CACHE``, else ``~/.cache/edgenav``: everything in it can be deleted."""
    return Path(os.environ.get("EDGENAV_CACHE") or Path.home() / ".cache" / "edgenav")


def cache_dir(*parts: str) -> Path:
    """``cache_root() / parts``, created; a one-line error naming $EDGENAV_CACHE when it is a
    file or cannot be written."""
    root = cache_root()
    path = root.joinpath(*parts)
    try:
        path.mkdir(parents=True, exist_ok=True)
        writable = os.access(path, os.W_OK | os.X_OK)
    except OSError as err:
        writable, why = False, err.strerror
    else:
        why = "not writable"
    if not writable:
        raise EdgeNavError(
            f"$EDGENAV_CACHE={root}: cannot use {path} ({why}); set EDGENAV_CACHE to a "
            "writable folder"
        )
    return path


def safe_name(name: str) -> str:
    """``name`` as one path component: runs of characters other than letters, digits, '.',
    '_' and '-' become '_', leading dots go (no '..', no hidden file), at most NAME_LIMIT
    characters, never empty. A config's ``name`` is free text: '../x' must not leave a folder."""
    return _UNSAFE.sub("_", name).lstrip(".")[:NAME_LIMIT] or "unnamed"
