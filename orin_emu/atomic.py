"""Atomic file writes for every output of the toolkit (orin_emu and edgenav).

A writer fills a temp file beside the target, then ``os.replace`` swaps it in, so a crash or an
error never leaves a half file and the old file stays intact until the new one is complete.
The temp file is created like ``tempfile.mkstemp`` but with mode 0o666, so the kernel applies
the umask: mkstemp's 0o600 would make every output private, and computing the mode ourselves
needs ``os.umask()``, which is process-wide and racy under threads.

Replacing is right for regular files only. A symlink is followed (the file it points to is
replaced, the link stays), and a target that is not a regular file - a device such as
/dev/null or /dev/full, a FIFO, a socket - is written through, in place: replacing it would
turn /dev/null into a regular file (as root) and hide a full disk behind a rename. An OSError
while writing names the target (``filename``), whatever temp file it happened on.
"""

from __future__ import annotations

import os
import secrets
import shutil
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

TEMP_SUFFIX = ".tmp"


def _create_temp(folder: Path, prefix: str, suffix: str) -> Path:
    """A new empty file in ``folder`` (O_EXCL: never one that already exists)."""
    while True:
        tmp = folder / f"{prefix}{secrets.token_hex(6)}{suffix}"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return tmp
        except FileExistsError:
            continue


def resolve_target(path: str | Path) -> tuple[Path, bool]:
    """(where the bytes go, whether they are written through rather than swapped in): symlinks
    are followed; an existing target that is neither a regular file nor a folder is written
    through."""
    real = Path(os.path.realpath(path))
    try:
        mode = real.stat().st_mode
    except FileNotFoundError:
        return real, False
    return real, not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


@contextmanager
def _naming(target: Path, temps: str) -> Iterator[None]:
    """Re-raise an OSError that names no file, or a temp file (a path starting with ``temps``),
    as one about ``target``."""
    try:
        yield
    except OSError as err:
        named = err.filename is not None and not str(err.filename).startswith(temps)
        if err.errno is None or named:
            raise
        raise OSError(err.errno, err.strerror, str(target)) from None  # keeps the subclass


def _write_through(src: Path, target: Path) -> None:
    with open(src, "rb") as data, open(target, "wb") as out:
        shutil.copyfileobj(data, out)


@contextmanager
def atomic_path(
    path: str | Path, suffix: str = TEMP_SUFFIX, prefix: str | None = None
) -> Iterator[Path]:
    """A temp path to write to; on success its bytes land in ``path`` (replacing a regular file
    in one step, or written through to a device, FIFO or socket), on failure it is removed.
    ``suffix`` keeps the real extension where a writer infers the format from it (numpy
    ``.npz``, imageio ``.gif``); ``prefix`` defaults to ``.<name>.``."""
    target, through = resolve_target(path)
    if through:
        with tempfile.TemporaryDirectory() as folder, _naming(target, folder):
            tmp = Path(folder) / f"out{suffix}"
            yield tmp
            _write_through(tmp, target)
        return
    start = temp_prefix(target.name, prefix)
    with _naming(target, str(target.parent / start)):
        tmp = _create_temp(target.parent, start, suffix)
        try:
            yield tmp
            os.replace(tmp, target)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise


def temp_prefix(name: str, prefix: str | None = None) -> str:
    """The prefix of ``atomic_path``'s temp files for a target called ``name``."""
    return f".{name}." if prefix is None else prefix


def remove_stale_temps(folder: Path, names) -> None:
    """Delete temp files a killed writer left in ``folder`` for the targets ``names`` (the
    default prefix and suffix: ``.<name>.<12 hex>.tmp``)."""
    for name in names:
        for stale in folder.glob(f"{temp_prefix(name)}{'[0-9a-f]' * 12}{TEMP_SUFFIX}"):
            stale.unlink(missing_ok=True)


def atomic_write(path: str | Path, data: str | bytes, **temp_name) -> Path:
    """Write ``data`` (text as UTF-8) to ``path`` atomically; ``temp_name``: see atomic_path."""
    path = Path(path)
    with atomic_path(path, **temp_name) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


@contextmanager
def atomic_dir(out: Path, marker: str) -> Iterator[Path]:
    """A temp folder beside ``out``, renamed onto it when the block ends without error: a killed
    or failed writer never leaves a half-written ``out``. A concurrent writer that got there
    first (``out/marker`` exists) wins the race; this one's copy is dropped."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
        try:
            os.rename(tmp, out)
        except OSError:
            if not (out / marker).is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
