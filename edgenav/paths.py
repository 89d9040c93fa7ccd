"""Where edgenav keeps what it can rebuild (weightless exports, default datasets), where it
writes what it is asked to (``--out``, checked before any work), and how a free-text name
becomes a file name."""

import os
import re
from pathlib import Path

from edgenav.errors import EdgeNavError

SHIPPED_LAM = Path(__file__).resolve().parent / "data" / "lam"  # the trained LAM edgenav ships
NAME_LIMIT = 64  # characters of a name kept in a file name (the content hash follows it)
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def cache_root() -> Path:
    """``$EDGENAV_CACHE``, else ``~/.cache/edgenav``: everything in it can be deleted."""
    return Path(os.environ.get("EDGENAV_CACHE") or Path.home() / ".cache" / "edgenav")


def _make_dir(path: Path) -> str | None:
    """Create the folder ``path`` (and its parents): None when it is a writable folder, else
    why not."""
    if path.exists() and not path.is_dir():
        return "it exists and is not a folder"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        return err.strerror or str(err)
    return None if os.access(path, os.W_OK | os.X_OK) else "not writable"


def cache_dir(*parts: str) -> Path:
    """``cache_root() / parts``, created; a one-line error naming $EDGENAV_CACHE when it is a
    file or cannot be written."""
    root = cache_root()
    path = root.joinpath(*parts)
    why = _make_dir(path)
    if why:
        raise EdgeNavError(
            f"$EDGENAV_CACHE={root}: cannot use {path} ({why}); set EDGENAV_CACHE to a "
            "writable folder"
        )
    return path


def output_folder(path: Path, flag: str = "--out") -> Path:
    """``path`` as an output folder, created; a one-line error naming ``flag`` when it is a
    file or cannot be created or written."""
    why = _make_dir(path)
    if why:
        raise EdgeNavError(f"{flag} {path}: cannot write there ({why})")
    return path


def output_file(path: Path, flag: str = "--out") -> Path:
    """``path`` as an output file whose folder is created; a one-line error naming ``flag`` when
    it is a folder or its folder cannot be created or written."""
    if path.is_dir():
        raise EdgeNavError(f"{flag} {path}: is a folder; give a file path")
    why = _make_dir(path.parent)
    if why:
        raise EdgeNavError(f"{flag} {path}: cannot write in {path.parent} ({why})")
    return path


def safe_name(name: str) -> str:
    """``name`` as one path component: runs of characters other than letters, digits, '.',
    '_' and '-' become '_', leading dots go (no '..', no hidden file), at most NAME_LIMIT
    characters, never empty. A config's ``name`` is free text: '../x' must not leave a folder."""
    return _UNSAFE.sub("_", name).lstrip(".")[:NAME_LIMIT] or "unnamed"
