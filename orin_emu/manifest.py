"""The exporter-emulator contract: a folder of segment graphs plus manifest.json.

``orin_emu`` never imports ``edgenav``; it reads what any exporter writes in this layout::

    DIR/manifest.json
    DIR/<segment>.onnx ...

manifest.json (format ``FORMAT``, "orin-emu-segments/1")::

    {
      "format": "orin-emu-segments/1",
      "model": "openvla-7b",            # free text, echoed in reports
      "variant": "edgenav-qe",          # free text
      "precision": "nf4",               # how the weights in these graphs are stored
      "num_layers": 32,                 # decoder depth
      "exit_layers": [6, 12, 18],       # exit heads sit after these layers (1-based)
      "tokens": {"vision": 256, "prompt": 24},   # tokens each pass feeds the backbone
      "segments": [
        {"name": "vision", "role": "vision", "onnx": "vision.onnx", "params": 0},
        {"name": "embed", "role": "embed", "onnx": "embed.onnx", "params": 0},
        {"name": "decoder", "role": "decoder", "onnx": "decoder.onnx",
         "layers": [1, 2, ..., 32], "params": 0},     # one layer template run once per layer
        {"name": "exit_6", "role": "exit_head", "onnx": "exit_head.onnx", "after_layer": 6,
         "params": 0},
        {"name": "final", "role": "final_head", "onnx": "final_head.onnx", "params": 0},
        {"name": "lm_head", "role": "lm_head", "onnx": "lm_head.onnx", "params": 0}
      ],
      "graphs": {"vision.onnx": "<sha256 hex>", ...}   # every graph file named above
    }

Roles: vision (image -> projected patch tokens), embed (token ids -> hidden), decoder (one
transformer layer; ``layers`` lists which layer indices it stands for), exit_head (hidden of the
last token -> action logits, ``after_layer``), final_head (final norm + action head), lm_head
(final norm + vocabulary projection, for token decoding). A decoder with ``kv_window: W``
attends to the last W keys only (sliding-window attention, Mistral / Gemma 2): its cache is a
rolling buffer of W - 1 past entries, so the emulator binds its ``past`` to at most W - 1 and
attention cost and KV cache stop growing there. Several segments may share one ONNX
file. Segment graphs may have symbolic dims named ``seq`` (tokens in this pass) and ``past``
(tokens already in the KV cache); the emulator binds them per pass. ``params`` is the parameter
count of one instance of the segment (the exporter's count, for cross-checks). A segment may
carry its own ``precision`` (e.g. FP16 vision and heads beside an NF4 decoder); the emulator
prices it in that format unless the user asks for another.

A folder is complete only when its last write lands: an exporter writes the graphs first and
manifest.json once, last, with the SHA-256 of every graph (``graphs``). ``Manifest.read``
refuses a manifest without them and a graph whose bytes no longer match (a half-finished,
killed or damaged export), so no number is ever computed from one.

Here the contract is code: ``Manifest`` / ``SegmentSpec`` are parsed and validated once
(``Manifest.read``; every error is one line naming the file and the key), exporters write
through ``Manifest.write`` (or ``write_manifest`` for a JSON object of their own, which adds
the hashes), and ``SimModel`` is what the simulator needs of a model
(``orin_emu.segments.SegmentedModel`` implements it from the graphs; tests use a fake).
Keys beyond the format (an exporter's own notes) are kept in ``extra`` and written back.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from orin_emu.atomic import atomic_write
from orin_emu.cache import file_sha256
from orin_emu.errors import EmuError
from orin_emu.formats import FORMATS

if TYPE_CHECKING:
    from orin_emu.formats import WeightFormat
    from orin_emu.ir import Kernel
    from orin_emu.runtime import Runtime

FORMAT = "orin-emu-segments/1"
MAX_TOKENS = 131072  # Llama 3.1's context window (128k tokens): per pass, per token kind
MAX_LAYERS = 1024  # assumption: 8x the deepest published decoder (Llama 3.1 405B: 126 layers)
MAX_MANIFEST_BYTES = 16 << 20  # assumption: 1024 layers of segments take ~200 kB of JSON
# Segment role -> the part of a model it holds (reports name parts by these words).
ROLES = {
    "vision": "vision towers + projectors",
    "embed": "embeddings",
    "decoder": "decoder linears",
    "exit_head": "exit heads",
    "final_head": "final head",
    "lm_head": "lm head",
    "single": "graph",
}
_SEGMENT_KEYS = ("name", "role", "onnx", "layers", "after_layer", "precision",
                 "shares_weights_with", "kv_window", "params")  # fmt: skip
MAX_WINDOW = 1 << 24  # assumption: as the longest context a config may declare
_MANIFEST_KEYS = ("format", "model", "variant", "precision", "num_layers", "exit_layers",
                  "exit_mix", "tokens", "segments", "graphs")  # fmt: skip
MANIFEST = "manifest.json"
_SHA256 = re.compile(r"[0-9a-f]{64}")


@dataclass(frozen=True)
class SegmentSpec:
    """One segment: a graph file, its role, and the role's fields."""

    name: str
    role: str
    onnx: str
    params: int = 0
    layers: tuple[int, ...] = ()  # decoder: the layer indices this template stands for
    after_layer: int | None = None  # exit_head: the layer it reads
    precision: str | None = None  # how this segment's weights are stored, if not the model's
    shares_weights_with: str | None = None  # tied weights (lm_head = embedding), stored once
    kv_window: int | None = None  # decoder: attends to the last kv_window keys only
    extra: dict[str, Any] = field(default_factory=dict)

    def cached(self, past: int) -> int:
        """KV entries a pass after ``past`` tokens reads: a sliding window keeps W - 1."""
        return past if self.kv_window is None else min(past, self.kv_window - 1)

    @property
    def copies(self) -> int:
        """Instances the model runs (a decoder template once per layer)."""
        return max(len(self.layers), 1) if self.role == "decoder" else 1

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "role": self.role, "onnx": self.onnx}
        if self.role == "decoder":
            out["layers"] = list(self.layers)
        optional = ("after_layer", "precision", "shares_weights_with", "kv_window")
        out |= {k: getattr(self, k) for k in optional if getattr(self, k) is not None}
        return out | self.extra | {"params": self.params}


@dataclass(frozen=True)
class ExitMix:
    """How often a step leaves at each exit layer, as measured for the model that was exported
    (``probs[i]`` for ``exit_layers[i]``; the rest run full depth), and where it was measured.
    nav-step uses it when the caller gives no exit mix, so an exported early-exit variant is
    not priced at full depth by default."""

    probs: tuple[float, ...]
    source: str

    def to_json(self) -> dict[str, Any]:
        return {"probs": list(self.probs), "source": self.source}

    @classmethod
    def parse(cls, value: Any, exits: tuple[int, ...], where: str) -> ExitMix | None:
        """``{"probs": [one per exit layer], "source": "..."}``, each in [0, 1], sum <= 1."""
        if value is None:
            return None
        probs = value.get("probs") if isinstance(value, dict) else None
        ok = isinstance(probs, list) and all(
            isinstance(p, int | float) and not isinstance(p, bool) and 0.0 <= p <= 1.0
            for p in probs
        )
        if not ok or len(probs) != len(exits) or sum(probs) > 1.0 + 1e-9:
            raise EmuError(
                f"{where}: needs probs, one in [0, 1] per exit layer {list(exits)}, summing to <= 1"
            )
        return cls(tuple(float(p) for p in probs), str(value.get("source", "not stated")))


@dataclass(frozen=True)
class Manifest:
    """A validated manifest.json (see the module docstring)."""

    model: str
    num_layers: int
    segments: tuple[SegmentSpec, ...]
    variant: str = ""
    precision: str | None = None
    exit_layers: tuple[int, ...] = ()
    exit_mix: ExitMix | None = None
    tokens: dict[str, int] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    graphs: dict[str, str] = field(default_factory=dict)  # graph file -> SHA-256 (hex)

    @classmethod
    def read(cls, path: str | Path) -> tuple[Manifest, Path]:
        """(manifest, folder holding its graphs) from a manifest.json or its folder; the graphs
        must still hash as the manifest says."""
        path = Path(path)
        path = path / MANIFEST if path.is_dir() else path
        if not path.is_file():
            raise EmuError(f"manifest not found: {path}")
        if path.stat().st_size > MAX_MANIFEST_BYTES:
            raise EmuError(f"{path}: {path.stat().st_size} bytes, a manifest has at most "
                           f"{MAX_MANIFEST_BYTES}")  # fmt: skip
        try:
            data = json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise EmuError(f"{path}: not valid JSON ({exc})") from None
        root = path.resolve().parent
        manifest = cls.parse(data, root, str(path))
        for name, digest in manifest.graphs.items():
            if file_sha256(root / name) != digest:
                raise EmuError(
                    f"{path}: graphs[{name!r}]: {root / name} is not the graph this manifest "
                    "was written with (changed or damaged since): export it again"
                )
        return manifest, root

    @classmethod
    def parse(cls, m: Any, root: Path, where: str) -> Manifest:
        """Validate ``m`` (the JSON object); one-line EmuError naming the key when it is wrong."""
        if not isinstance(m, dict):
            raise EmuError(f"{where}: the manifest must be a JSON object")
        if m.get("format") != FORMAT:
            raise EmuError(f"{where}: format must be {FORMAT!r}, got {m.get('format')!r}")
        layers = m.get("num_layers")
        if not isinstance(layers, int) or isinstance(layers, bool) or not 1 <= layers <= MAX_LAYERS:
            raise EmuError(f"{where}: num_layers must be an integer in 1..{MAX_LAYERS}, "
                           f"got {layers!r}")  # fmt: skip
        exits = _int_list(m.get("exit_layers", []), 1, layers - 1, f"{where}: exit_layers")
        tokens = m.get("tokens", {})
        if not isinstance(tokens, dict) or not all(
            isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= MAX_TOKENS
            for v in tokens.values()
        ):
            raise EmuError(f"{where}: tokens must map names to integers in 0..{MAX_TOKENS}")
        _check_precision(m.get("precision"), f"{where}: precision")
        segs = m.get("segments")
        if not isinstance(segs, list) or not segs:
            raise EmuError(f"{where}: segments must be a non-empty list")
        specs: list[SegmentSpec] = []
        for i, seg in enumerate(segs):
            spec = _segment(seg, root, layers, f"{where}: segments[{i}]")
            if any(s.name == spec.name for s in specs):
                raise EmuError(f"{where}: segments[{i}]: duplicate segment name {spec.name!r}")
            specs.append(spec)
        graphs = _graph_hashes(m.get("graphs"), {s.onnx for s in specs}, where)
        return cls(
            model=str(m.get("model", "?")),
            num_layers=layers,
            segments=tuple(specs),
            variant=str(m.get("variant", "")),
            precision=m.get("precision"),
            exit_layers=exits,
            exit_mix=ExitMix.parse(m.get("exit_mix"), exits, f"{where}: exit_mix"),
            tokens=dict(tokens),
            extra={k: v for k, v in m.items() if k not in _MANIFEST_KEYS},
            graphs=graphs,
        )

    def to_json(self) -> dict[str, Any]:
        """The manifest.json object (what ``parse`` reads back)."""
        return {
            "format": FORMAT,
            "model": self.model,
            "variant": self.variant,
            "precision": self.precision,
            "num_layers": self.num_layers,
            "exit_layers": list(self.exit_layers),
            **({"exit_mix": self.exit_mix.to_json()} if self.exit_mix else {}),
            "tokens": dict(self.tokens),
            "segments": [s.to_json() for s in self.segments],
            **self.extra,
        }

    def write(self, folder: str | Path) -> Path:
        """Write ``folder/manifest.json`` with the hashes of the graphs now in ``folder``."""
        return write_manifest(folder, self.to_json())

    def by_role(self, role: str) -> list[SegmentSpec]:
        return [s for s in self.segments if s.role == role]

    def segment(self, name: str) -> SegmentSpec:
        for s in self.segments:
            if s.name == name:
                return s
        names = ", ".join(s.name for s in self.segments)
        raise EmuError(f"unknown segment {name!r}; the manifest has {names}")


@runtime_checkable
class SimModel(Protocol):
    """What the simulator needs of a model: its manifest, kernels per pass, stored weights."""

    @property
    def manifest(self) -> Manifest: ...

    def kernels(
        self,
        segment: str,
        *,
        seq: int,
        past: int = 0,
        runtime: Runtime,
        precision: WeightFormat | None = None,
        nf4_kernel: str = "bnb",
    ) -> list[Kernel]:
        """Kernels of one pass of ``segment`` with ``seq``/``past`` bound, lowered for
        ``runtime`` with plain weights stored in ``precision`` (None: as the graph stores them)."""
        ...

    def weight_bytes(
        self, precision: WeightFormat | None = None, runtime: Runtime | None = None
    ) -> dict[str, int]:
        """Stored weight bytes of one instance of each segment, as ``runtime`` stores them."""
        ...


def write_manifest(folder: str | Path, data: dict[str, Any]) -> Path:
    """Write ``data`` (a manifest object) as ``folder/manifest.json`` in one atomic write, with
    ``graphs``: the SHA-256 of every graph file its segments name that is in ``folder``. This
    is an export's last write: the folder is complete once it lands."""
    folder = Path(folder)
    files = sorted({s.get("onnx") for s in data.get("segments", []) if isinstance(s, dict)}
                   - {None})  # fmt: skip
    graphs = {f: file_sha256(folder / f) for f in files if (folder / f).is_file()}
    text = json.dumps({**data, "graphs": graphs}, indent=2) + "\n"
    return atomic_write(folder / MANIFEST, text)


def _graph_hashes(value: Any, files: set[str], where: str) -> dict[str, str]:
    """The manifest's ``graphs``: a SHA-256 for exactly the graph files its segments name."""
    if value is None:
        raise EmuError(
            f"{where}: no 'graphs' (the hashes an exporter writes last, with the manifest): "
            "an unfinished, killed or pre-hash export; export it again"
        )
    if not isinstance(value, dict) or set(value) != files:
        raise EmuError(f"{where}: graphs must give a SHA-256 for each of {sorted(files)}")
    bad = [k for k, v in value.items() if not (isinstance(v, str) and _SHA256.fullmatch(v))]
    if bad:
        raise EmuError(f"{where}: graphs[{bad[0]!r}] is not a SHA-256 hex digest")
    return dict(value)


def _check_precision(value: Any, where: str) -> None:
    if value is not None and (not isinstance(value, str) or value not in FORMATS):
        raise EmuError(f"{where} {value!r} is not one of {', '.join(FORMATS.names())}")


def _segment(seg: Any, root: Path, layers: int, at: str) -> SegmentSpec:
    if not isinstance(seg, dict) or not isinstance(seg.get("name"), str) or not seg["name"]:
        raise EmuError(f"{at}: each segment needs a non-empty string 'name'")
    role = seg.get("role")
    if role not in ROLES:
        raise EmuError(f"{at}.role: {role!r} is not one of {', '.join(ROLES)}")
    _check_graph_path(seg.get("onnx"), root, f"{at}.onnx")
    _check_precision(seg.get("precision"), f"{at}.precision")
    decoder_layers: tuple[int, ...] = ()
    if role == "decoder":
        decoder_layers = _int_list(seg.get("layers"), 1, layers, f"{at}.layers", nonempty=True)
    after = window = None
    if role == "exit_head":
        after = _int_list([seg.get("after_layer")], 1, layers - 1, f"{at}.after_layer")[0]
    if role == "decoder" and seg.get("kv_window") is not None:
        window = _int_list([seg["kv_window"]], 1, MAX_WINDOW, f"{at}.kv_window")[0]
    params = seg.get("params", 0)
    if not isinstance(params, int) or isinstance(params, bool) or params < 0:
        raise EmuError(f"{at}.params: must be an integer >= 0, got {params!r}")
    tied = seg.get("shares_weights_with")
    return SegmentSpec(
        name=seg["name"],
        role=role,
        onnx=seg["onnx"],
        params=params,
        layers=decoder_layers,
        after_layer=after,
        precision=seg.get("precision"),
        shares_weights_with=tied if isinstance(tied, str) else None,
        kv_window=window,
        extra={k: v for k, v in seg.items() if k not in _SEGMENT_KEYS},
    )


def _int_list(values: Any, lo: int, hi: int, where: str, nonempty: bool = False) -> tuple[int, ...]:
    ok = isinstance(values, list) and (values or not nonempty)
    if not ok or not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        raise EmuError(f"{where}: must be a list of integers, got {values!r}")
    bad = [v for v in values if not lo <= v <= hi]
    if bad:
        raise EmuError(f"{where}: {bad[0]} outside {lo}..{hi}")
    return tuple(values)


def _check_graph_path(rel: Any, root: Path, where: str) -> None:
    if not isinstance(rel, str) or not rel:
        raise EmuError(f"{where}: must be a file name relative to {root}")
    target = (root / rel).resolve()
    if Path(rel).is_absolute() or not target.is_relative_to(root):
        raise EmuError(f"{where}: {rel!r} leaves the model's folder {root}")
    if not target.is_file():
        raise EmuError(f"{where}: {rel!r} not found in {root}")
