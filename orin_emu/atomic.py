"""Atomic file writes for every output of the toolkit (orin_emu and edgenav).

A writer fills a temp file beside the target, then ``os.replace`` swaps it in, so a crash or an
error never leaves a half file and the old file stays intact until the new one is complete.
The temp file is created like ``tempfile.mkstemp`` but with mode 0o666, so the kernel applies
the umask: mkstemp's 0o600 would make every output private, and computing the mode ourselves
needs ``os.umask()``, which is process-wide and racy under threads.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def _create_temp(folder: Path, prefix: str, suffix: str) -> Path:
    """A new empty file in ``folder`` (O_EXCL: never one that already exists)."""
    while True:
        tmp = folder / f"{prefix}{secrets.token_hex(6)}{suffix}"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return tmp
        except FileExistsError:
            continue


@contextmanager
def atomic_path(
    path: str | Path, suffix: str = ".tmp", prefix: str | None = None
) -> Iterator[Path]:
    """A temp path beside ``path`` to write to; on success it replaces ``path`` in one step,
    on failure it is removed. ``suffix`` keeps the real extension where a writer infers the
    format from it (numpy ``.npz``, imageio ``.gif``); ``prefix`` defaults to ``.<name>.``."""
    path = Path(path)
    tmp = _create_temp(path.parent, f".{path.name}." if prefix is None else prefix, suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write(path: str | Path, data: str | bytes, **temp_name) -> Path:
    """Write ``data`` (text as UTF-8) to ``path`` atomically; ``temp_name``: see atomic_path."""
    path = Path(path)
    with atomic_path(path, **temp_name) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    return path
