"""Disk cache of lowered kernel lists, keyed by graph hash + dims + runtime + precision + code.

Tracing a 7B-scale graph set takes seconds; emulating a step takes microseconds, so kernels are
cached across runs. Entries are JSON (no pickle: a cache directory must never execute code),
written atomically (temp file + ``os.replace``); an unreadable or mismatched entry is treated as
a miss and rebuilt, never as an error. The key includes a hash of the tracing/lowering source,
so changing the cost model invalidates old entries by itself.

Location: ``$ORIN_EMU_CACHE`` if set, else ``~/.cache/orin_emu``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
from functools import cache
from pathlib import Path
from typing import Any

from orin_emu.atomic import atomic_write
from orin_emu.ir import Kernel, TensorUse

_SOURCES = ("ops.py", "onnx_trace.py", "lowering.py", "formats.py", "runtime.py", "cache.py",
            "ir.py")  # fmt: skip


@cache
def code_version() -> str:
    """Hash of the modules whose logic shapes a cached kernel list."""
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for name in _SOURCES:
        digest.update((here / name).read_bytes())
    return digest.hexdigest()[:16]


def default_dir() -> Path:
    env = os.environ.get("ORIN_EMU_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "orin_emu"


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def make_key(**parts: Any) -> str:
    """Stable key of the given parts (graph hash, dims, runtime, ...) plus the code version."""
    blob = json.dumps({**parts, "code": code_version()}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def kernels_to_json(kernels: list[Kernel]) -> list[dict]:
    return [dataclasses.asdict(k) for k in kernels]


def _tensor(d: dict) -> TensorUse:
    return TensorUse(d["name"], tuple(d["shape"]), d["dtype"], int(d["nbytes"]), d["is_weight"])


def kernels_from_json(items: list[dict]) -> list[Kernel]:
    out = []
    for d in items:
        mnk = d["gemm_mnk"]
        out.append(
            Kernel(
                **{
                    **d,
                    "gemm_mnk": tuple(mnk) if mnk is not None else None,
                    "nodes": tuple(d["nodes"]),
                    "outputs": tuple(_tensor(t) for t in d["outputs"]),
                    "inputs": tuple(_tensor(t) for t in d["inputs"]),
                }
            )
        )
    return out


class DiskCache:
    """JSON values under ``directory/<key[:2]>/<key>.json``."""

    def __init__(self, directory: str | Path | None = None):
        self.directory = Path(directory) if directory is not None else default_dir()

    def path(self, key: str) -> Path:
        return self.directory / key[:2] / f"{key}.json"

    def get(self, key: str) -> Any | None:
        """The stored value, or None when absent, corrupt or written under another key."""
        try:
            entry = json.loads(self.path(key).read_text())
            return entry["value"] if entry.get("key") == key else None
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None

    def put(self, key: str, value: Any) -> None:
        """Write atomically; a read-only or full cache directory only costs the cache."""
        target = self.path(key)
        text = json.dumps({"key": key, "value": value})
        with contextlib.suppress(OSError):
            target.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(target, text, prefix=".tmp-", suffix=".json")

    def kernels(self, key: str) -> list[Kernel] | None:
        items = self.get(key)
        if items is None:
            return None
        try:
            return kernels_from_json(items)
        except (KeyError, TypeError, ValueError):
            return None
