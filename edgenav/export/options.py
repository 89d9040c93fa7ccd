"""What an export is asked for (``ExportOptions``) and its content key, without torch.

The key hashes the config, the options, the torch version and the exporter's source, so a
cached export can be found (``cached_manifest``) before torch is imported: ``edgenav emulate
--arch`` with a warm cache never pays for it. A folder counts as an export only through
``orin_emu.manifest.Manifest.read`` (its manifest, written last, and the hashes of its graphs):
one a kill, a full disk or a stray edit damaged is exported again, with a one-line warning.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path
from typing import Any

from edgenav.arch.config import ArchConfig, LlamaConfig, VLAConfig, to_dict
from edgenav.errors import EdgeNavError, EdgeNavWarning
from orin_emu.errors import EmuError, warn
from orin_emu.formats import FORMATS  # the stored weight formats orin_emu prices
from orin_emu.manifest import MANIFEST, MAX_TOKENS, Manifest

DEFAULT_PROMPT = {"vla": 24, "llm": 128}  # example prompt lengths (the emulator rebinds seq)
KEY_FILE = ".export-key"
_HERE = Path(__file__).resolve().parent
_CODE = [_HERE / "segments.py", *_HERE.parent.joinpath("arch").glob("*.py")]


@dataclass(frozen=True)
class ExportOptions:
    """Everything ``export_segments`` takes besides the config and the folder.

    ``dtype`` (a torch dtype) defaults to float16 when weightless (what a Jetson runs) and
    float32 otherwise (onnxruntime's CPU kernels). ``precision`` is the stored weight format the
    manifest declares. Hooks (``model``, ``extra_segments``, ``post_process``,
    ``finish_manifest``) cannot be hashed: an export with any of them is cached only under an
    explicit ``cache_key``.
    """

    precision: str = "fp16"
    weightless: bool = True
    tokens: dict[str, int] | None = None
    model: Any = None  # an nn.Module to export instead of a freshly built one
    dtype: Any = None
    variant: str = "base"
    exit_layers: tuple[int, ...] = ()
    lm_head: bool = True
    extra_segments: Callable | None = None  # ExportContext -> list[Segment]
    post_process: Callable | None = None  # (onnx.ModelProto, Segment) -> onnx.ModelProto
    finish_manifest: Callable | None = None  # Manifest -> Manifest, before its one write
    cache_key: str | None = None
    seed: int = 0

    @property
    def dtype_name(self) -> str:
        if self.dtype is not None:
            return str(self.dtype)
        return "torch.float16" if self.weightless else "torch.float32"

    @property
    def hooked(self) -> bool:
        hooks = (self.model, self.extra_segments, self.post_process, self.finish_manifest)
        return any(h is not None for h in hooks)

    def check(self, cfg: ArchConfig) -> None:
        """One-line errors for a precision orin_emu cannot price or exits outside the depth."""
        if self.precision not in FORMATS:
            names = ", ".join(FORMATS.names())
            raise EdgeNavError(f"precision {self.precision!r} is not one of {names}")
        n_layers = text_config(cfg).num_hidden_layers
        bad = [e for e in self.exit_layers if not 1 <= e < n_layers]
        if bad:
            raise EdgeNavError(f"exit layer {bad[0]} outside 1..{n_layers - 1}")


def text_config(cfg: ArchConfig) -> LlamaConfig:
    return cfg if isinstance(cfg, LlamaConfig) else cfg.text


def export_tokens(cfg: ArchConfig, tokens: dict | None) -> dict[str, int]:
    """Tokens each pass feeds the backbone: the VLA's patches and a prompt (overridable)."""
    kind = "vla" if isinstance(cfg, VLAConfig) else "llm"
    out = {"vision": cfg.vision_tokens} if kind == "vla" else {}
    out["prompt"] = DEFAULT_PROMPT[kind]
    for name, n in (tokens or {}).items():
        if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= MAX_TOKENS:
            raise EdgeNavError(f"tokens[{name!r}]={n!r} must be an integer in 1..{MAX_TOKENS}")
        if name == "vision" and n != out.get("vision"):
            raise EdgeNavError(f"tokens['vision']={n}: this arch makes {out.get('vision', 0)}")
        out[name] = n
    return out


def export_key(cfg: ArchConfig, opts: ExportOptions) -> str | None:
    """Content key of the export (None: hooks without a ``cache_key``, never cached)."""
    if opts.cache_key is None and opts.hooked:
        return None
    options = {"precision": opts.precision, "weightless": opts.weightless, "seed": opts.seed,
               "tokens": export_tokens(cfg, opts.tokens), "dtype": opts.dtype_name,
               "variant": opts.variant, "exit_layers": list(opts.exit_layers),
               "lm_head": opts.lm_head, "cache_key": opts.cache_key}  # fmt: skip
    code = hashlib.sha256(b"".join(p.read_bytes() for p in sorted(_CODE)))
    blob = json.dumps({"config": to_dict(cfg), "options": options, "torch": version("torch"),
                       "code": code.hexdigest()}, sort_keys=True, default=str)  # fmt: skip
    return hashlib.sha256(blob.encode()).hexdigest()


def is_cached(out: Path, key: str | None, what: str = "export") -> bool:
    """``out`` holds a complete export under ``key``: a manifest that ``Manifest.read`` takes
    (graphs all there, hashes matching) and the key file. A damaged one loses its manifest
    (nothing reads it as an export again), warns naming ``what`` and the folder, and counts as
    absent: the caller exports it again."""
    if key is None or not (out / MANIFEST).exists():
        return False
    try:
        Manifest.read(out)
        held = (out / KEY_FILE).read_text().strip()
    except (EmuError, OSError, UnicodeDecodeError) as err:
        with contextlib.suppress(OSError):
            (out / MANIFEST).unlink()
        warn(f"{what} {out} is damaged ({err}); exporting it again", EdgeNavWarning)
        return False
    return held == key


def cached_manifest(
    cfg: ArchConfig, out: Path, opts: ExportOptions, what: str = "export"
) -> Path | None:
    """The manifest of an up-to-date export of ``cfg`` in ``out``, if there is one."""
    return out / MANIFEST if is_cached(out, export_key(cfg, opts), what) else None
