"""Disk cache of lowered kernel lists, keyed by graph hash + dims + runtime + precision + code.

Tracing a 7B-scale graph set takes seconds; emulating a step takes microseconds, so kernels are
cached across runs. Entries are JSON (no pickle: a cache directory must never execute code),
written atomically (temp file + ``os.replace``) with their key and a SHA-256 of their value.
The key includes a hash of the tracing/lowering source, so changing the cost model invalidates
old entries by itself.

Nothing is priced from a damaged entry: on read it must parse, carry its own key and checksum,
and pass the value's schema (types and ranges: a kernel's FLOPs and bytes are finite numbers
>= 0, its pipe and launch class known, ...). A damaged entry is a miss with a one-line
``EmuWarning`` naming the file, and is rebuilt and overwritten; a missing one is a plain miss.

Location: ``$ORIN_EMU_CACHE`` if set, else ``~/.cache/orin_emu``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

from orin_emu.atomic import atomic_write
from orin_emu.errors import warn
from orin_emu.hardware import LAUNCH_CLASSES
from orin_emu.ir import Kernel, TensorUse
from orin_emu.profile import COMPUTE_DTYPES

_SOURCES = ("ops/*.py", "onnx_trace.py", "lowering.py", "formats.py", "runtime.py", "cache.py",
            "ir.py")  # fmt: skip


@cache
def code_version() -> str:
    """Hash of the modules whose logic shapes a cached kernel list."""
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for pattern in _SOURCES:
        for path in sorted(here.glob(pattern)):
            digest.update(path.read_bytes())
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


def checksum(value: Any) -> str:
    """SHA-256 of a JSON value (as ``json.dumps`` writes it, keys sorted)."""
    return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()


# ---- schema of a cached value: each check raises ValueError naming the field
def _number(value: Any, what: str) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if not (ok and math.isfinite(value) and value >= 0):
        raise ValueError(f"{what}={value!r} is not a finite number >= 0")
    return value


def count(value: Any, what: str = "value") -> int:
    """An integer >= 0 (not a bool)."""
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise ValueError(f"{what}={value!r} is not an integer >= 0")
    return value


def _of_type(value: Any, kind: type, what: str) -> Any:
    if not isinstance(value, kind):
        raise ValueError(f"{what}={value!r} is not a {kind.__name__}")
    return value


def _choice(value: Any, allowed: tuple[str, ...], what: str) -> str:
    if value not in allowed:
        raise ValueError(f"{what}={value!r} is not one of {', '.join(allowed)}")
    return value


def _fields(d: Any, cls: type, what: str) -> dict:
    names = {f.name for f in dataclasses.fields(cls)}
    if not isinstance(d, dict) or set(d) != names:
        raise ValueError(f"{what} is not an object with the fields of {cls.__name__}")
    return d


def _tensor(d: Any, what: str) -> TensorUse:
    d = _fields(d, TensorUse, what)
    shape = _of_type(d["shape"], list, f"{what}.shape")
    return TensorUse(
        _of_type(d["name"], str, f"{what}.name"),
        tuple(count(s, f"{what}.shape") for s in shape),
        _of_type(d["dtype"], str, f"{what}.dtype"),
        count(d["nbytes"], f"{what}.nbytes"),
        _of_type(d["is_weight"], bool, f"{what}.is_weight"),
    )


def _kernel(d: Any, what: str) -> Kernel:
    d = _fields(d, Kernel, what)
    mnk, layer = d["gemm_mnk"], d["layer"]
    if mnk is not None and not (isinstance(mnk, list) and len(mnk) == 3):
        raise ValueError(f"{what}.gemm_mnk={mnk!r} is not null or [M, N, K]")
    costs = ("flops", "bytes_read", "bytes_written", "weight_bytes")
    return Kernel(
        **{k: _of_type(d[k], str, f"{what}.{k}") for k in ("name", "kind", "segment")},
        **{k: _number(d[k], f"{what}.{k}") for k in costs},
        compute_dtype=_choice(d["compute_dtype"], COMPUTE_DTYPES, f"{what}.compute_dtype"),
        gemm_mnk=None if mnk is None else tuple(count(v, f"{what}.gemm_mnk") for v in mnk),
        launch_class=_choice(d["launch_class"], LAUNCH_CLASSES, f"{what}.launch_class"),
        nodes=tuple(_of_type(n, str, f"{what}.nodes") for n in _of_type(d["nodes"], list, what)),
        layer=None if layer is None else count(layer, f"{what}.layer"),
        outputs=tuple(_tensor(t, f"{what}.outputs") for t in _of_type(d["outputs"], list, what)),
        inputs=tuple(_tensor(t, f"{what}.inputs") for t in _of_type(d["inputs"], list, what)),
    )


def kernels_from_json(items: Any) -> list[Kernel]:
    """Kernels from their JSON form; ValueError naming the field when one is malformed."""
    items = _of_type(items, list, "kernels")
    return [_kernel(d, f"kernel {i}") for i, d in enumerate(items)]


class DiskCache:
    """JSON values under ``directory/<key[:2]>/<key>.json``."""

    def __init__(self, directory: str | Path | None = None):
        self.directory = Path(directory) if directory is not None else default_dir()

    def path(self, key: str) -> Path:
        return self.directory / key[:2] / f"{key}.json"

    def get(self, key: str, parse: Callable[[Any], Any] | None = None) -> Any | None:
        """The stored value (through ``parse``, which raises ValueError on a bad one), or None
        when absent or damaged (see the module docstring: damage also warns)."""
        path = self.path(key)
        try:
            entry = json.loads(path.read_bytes())
            if not isinstance(entry, dict) or entry.get("key") != key:
                raise ValueError("it was written under another key")
            if entry.get("sha256") != checksum(entry.get("value")):
                raise ValueError("its checksum does not match its value")
            return entry["value"] if parse is None else parse(entry["value"])
        except FileNotFoundError:
            return None
        except (OSError, ValueError, RecursionError) as err:  # JSON errors are ValueErrors
            warn(f"orin_emu cache entry {path} is damaged ({err}); rebuilding it")
            return None

    def put(self, key: str, value: Any) -> None:
        """Write atomically; a read-only or full cache directory only costs the cache."""
        target = self.path(key)
        text = json.dumps({"key": key, "value": value, "sha256": checksum(value)})
        with contextlib.suppress(OSError):
            target.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(target, text, prefix=".tmp-", suffix=".json")

    def kernels(self, key: str) -> list[Kernel] | None:
        return self.get(key, kernels_from_json)
