"""A model as the emulator sees it: segment graphs + manifest.json, lowered to kernels on demand.

``SegmentedModel.load`` validates the manifest (format, paths inside the folder, roles, layer
and exit indices; see ``orin_emu/manifest.py``). ``kernels`` traces a segment with its dims
bound (``seq``, ``past``; ``batch``/``batch_size`` = 1), re-prices its weights and lowers it for
a runtime; results are cached in memory and on disk (``orin_emu.cache``). ``weight_bytes`` is
the stored size of one instance of each segment in a precision. Both keep the roles a runtime
stores FP16 (``Runtime.fp16_roles``: lm_head, except under MLC) in FP16 whatever the precision.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import onnx

from orin_emu.cache import DiskCache, file_sha256, kernels_to_json, make_key
from orin_emu.errors import EmuError
from orin_emu.ir import Kernel, OpNode
from orin_emu.lowering import NF4_KERNELS, PRECISIONS, RUNTIMES, lower, reprice_weights
from orin_emu.onnx_trace import stored_weight_bytes, trace_onnx
from orin_emu.runtime import FP16_ROLES, get_runtime

FORMAT = "orin-emu-segments/1"
ROLES = ("vision", "embed", "decoder", "exit_head", "final_head", "lm_head", "single")
WEIGHT_DIMS = {"seq": 1, "past": 1}  # weights do not depend on dims; any small binding works


class SegmentedModel:
    """Segment graphs of one model; see the module docstring."""

    def __init__(self, manifest: dict, root: Path, cache: DiskCache | None = None):
        self.manifest, self.root = manifest, root
        self.cache = cache if cache is not None else DiskCache()
        self._by_name = {s["name"]: s for s in manifest["segments"]}
        self._files = [s["onnx"] for s in manifest["segments"]]
        self._sha: dict[str, str] = {}
        self._dim_names: dict[str, set[str]] = {}
        self._traces: dict[tuple, list[OpNode]] = {}
        self._kernels: dict[tuple, list[Kernel]] = {}

    # ---- construction
    @classmethod
    def load(cls, manifest_path_or_dir: str | Path, cache: DiskCache | None = None):
        path = Path(manifest_path_or_dir)
        path = path / "manifest.json" if path.is_dir() else path
        if not path.is_file():
            raise EmuError(f"manifest not found: {path}")
        try:
            manifest = json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise EmuError(f"{path}: not valid JSON ({exc})") from None
        root = path.resolve().parent
        validate_manifest(manifest, root, str(path))
        return cls(manifest, root, cache)

    @classmethod
    def from_onnx(cls, path: str | Path, cache: DiskCache | None = None) -> SegmentedModel:
        """A single graph as one segment named "single" (priced as stored unless asked)."""
        path = Path(path)
        if not path.is_file():
            raise EmuError(f"ONNX file not found: {path}")
        manifest = {
            "format": FORMAT,
            "model": path.stem,
            "variant": "onnx",
            "precision": None,
            "num_layers": 0,
            "exit_layers": [],
            "tokens": {},
            "segments": [{"name": "single", "role": "single", "onnx": path.name, "params": 0}],
        }
        return cls(manifest, path.resolve().parent, cache)

    # ---- manifest views
    @property
    def num_layers(self) -> int:
        return int(self.manifest["num_layers"])

    @property
    def exit_layers(self) -> list[int]:
        return list(self.manifest.get("exit_layers", []))

    @property
    def segments(self) -> list[dict]:
        return self.manifest["segments"]

    def segment(self, name: str) -> dict:
        if name not in self._by_name:
            raise EmuError(f"unknown segment {name!r}; the manifest has {', '.join(self._by_name)}")
        return self._by_name[name]

    # ---- traces and kernels
    def trace(self, segment_name: str, *, seq: int, past: int = 0) -> list[OpNode]:
        """Per-node trace of a segment with ``seq``/``past`` bound (in-memory cached)."""
        seg = self.segment(segment_name)
        dims = self._dims(seg, seq, past)
        key = (seg["onnx"], *sorted(dims.items()))
        if key not in self._traces:
            self._traces[key] = trace_onnx(self.root / seg["onnx"], dims, segment=seg["name"])
        return self._traces[key]

    def _dims(self, seg: dict, seq: int, past: int) -> dict[str, int]:
        """The bindings this segment's graph uses (a vision graph ignores seq and past)."""
        _check_dims(seq, past)
        if seg["onnx"] not in self._dim_names:
            self._dim_names[seg["onnx"]] = graph_dim_names(self.root / seg["onnx"])
        dims = {"seq": seq, "past": past, "batch": 1, "batch_size": 1}
        return {k: v for k, v in dims.items() if k in self._dim_names[seg["onnx"]]}

    def kernels(
        self,
        segment_name: str,
        *,
        seq: int,
        past: int = 0,
        runtime: str,
        precision: str | None = None,
        nf4_kernel: str = "bnb",
    ) -> list[Kernel]:
        """Kernels of one pass of a segment (memory + disk cached)."""
        seg = self.segment(segment_name)
        _check_options(runtime, nf4_kernel)
        precision = self._precision(precision, seg, runtime)
        dims = self._dims(seg, seq, past)
        mem_key = (segment_name, *sorted(dims.items()), runtime, precision, nf4_kernel)
        if mem_key in self._kernels:
            return self._kernels[mem_key]
        disk_key = make_key(
            kind="kernels",
            graph=self._graph_sha(seg),
            segment=segment_name,
            dims=dims,
            runtime=runtime,
            weight_precision=precision,
            nf4_kernel=nf4_kernel,
        )
        kernels = self.cache.kernels(disk_key)
        if kernels is None:
            nodes = self.trace(segment_name, seq=seq, past=past)
            repriced = _reprice(nodes, precision)
            kernels = self._relabel(lower(repriced, runtime, nf4_kernel), seg)
            self.cache.put(disk_key, kernels_to_json(kernels))
        self._kernels[mem_key] = kernels
        return kernels

    def weight_bytes(
        self, precision: str | None = None, runtime: str | None = None
    ) -> dict[str, int]:
        """Stored weight bytes of one instance of each segment (with scales/absmax), as
        ``runtime`` stores them (no runtime: the FP16-kept roles of bitsandbytes/TensorRT)."""
        out = {}
        for seg in self.segments:
            seg_precision = self._precision(precision, seg, runtime)
            key = make_key(
                kind="weights", graph=self._graph_sha(seg), weight_precision=seg_precision
            )
            value = self.cache.get(key)
            if not isinstance(value, int):
                nodes = self.trace(seg["name"], **WEIGHT_DIMS)
                value = stored_weight_bytes(_reprice(nodes, seg_precision))
                self.cache.put(key, value)
            out[seg["name"]] = value
        return out

    # ---- helpers
    def _precision(self, precision: str | None, seg: dict, runtime: str | None) -> str | None:
        """The format to price ``seg``'s weights in: the caller's, else the segment's own stored
        precision (an exporter may keep vision or heads FP16 beside an NF4 decoder), else the
        manifest's; FP16 for the roles ``runtime`` keeps FP16 (None: the default roles)."""
        if precision is None:
            precision = seg.get("precision") or self.manifest.get("precision")
        if precision is not None and precision not in PRECISIONS:
            raise EmuError(f"unknown precision {precision!r}; allowed: {', '.join(PRECISIONS)}")
        kept = FP16_ROLES if runtime is None else get_runtime(runtime, fitted=False).fp16_roles
        return "fp16" if precision is not None and seg["role"] in kept else precision

    def _graph_sha(self, seg: dict) -> str:
        if seg["onnx"] not in self._sha:
            self._sha[seg["onnx"]] = file_sha256(self.root / seg["onnx"])
        return self._sha[seg["onnx"]]

    def _relabel(self, kernels: list[Kernel], seg: dict) -> list[Kernel]:
        """Segments sharing one graph file get their own name on its kernels."""
        if self._files.count(seg["onnx"]) == 1:
            return kernels
        return [dataclasses.replace(k, segment=seg["name"]) for k in kernels]


def _reprice(nodes: list[OpNode], precision: str | None) -> list[OpNode]:
    return nodes if precision is None else reprice_weights(nodes, precision)


def graph_dim_names(path: Path) -> set[str]:
    """Symbolic dim names on a graph's inputs (read without weights)."""
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # protobuf raises its own DecodeError family
        raise EmuError(f"malformed or truncated ONNX file {path}: {exc}") from None
    return {
        d.dim_param for i in proto.graph.input for d in i.type.tensor_type.shape.dim if d.dim_param
    }


def _check_dims(seq: int, past: int) -> None:
    if not isinstance(seq, int) or seq < 1:
        raise EmuError(f"seq must be an integer >= 1, got {seq!r}")
    if not isinstance(past, int) or past < 0:
        raise EmuError(f"past must be an integer >= 0, got {past!r}")


def _check_options(runtime: str, nf4_kernel: str) -> None:
    if runtime not in RUNTIMES:
        raise EmuError(f"unknown runtime {runtime!r}; allowed: {', '.join(RUNTIMES)}")
    if nf4_kernel not in NF4_KERNELS:
        raise EmuError(f"unknown nf4_kernel {nf4_kernel!r}; allowed: {', '.join(NF4_KERNELS)}")


# ---------------------------------------------------------------- manifest validation
def validate_manifest(m: Any, root: Path, where: str) -> None:
    """One-line EmuError naming the key when the manifest breaks the format."""
    if not isinstance(m, dict):
        raise EmuError(f"{where}: the manifest must be a JSON object")
    if m.get("format") != FORMAT:
        raise EmuError(f"{where}: format must be {FORMAT!r}, got {m.get('format')!r}")
    layers = m.get("num_layers")
    if not isinstance(layers, int) or layers < 1:
        raise EmuError(f"{where}: num_layers must be an integer >= 1, got {layers!r}")
    _int_list(m.get("exit_layers", []), 1, layers - 1, f"{where}: exit_layers")
    tokens = m.get("tokens", {})
    if not isinstance(tokens, dict) or not all(
        isinstance(v, int) and v >= 0 for v in tokens.values()
    ):
        raise EmuError(f"{where}: tokens must map names to integers >= 0")
    if m.get("precision") is not None and m["precision"] not in PRECISIONS:
        raise EmuError(
            f"{where}: precision {m['precision']!r} is not one of {', '.join(PRECISIONS)}"
        )
    segs = m.get("segments")
    if not isinstance(segs, list) or not segs:
        raise EmuError(f"{where}: segments must be a non-empty list")
    names = set()
    for i, seg in enumerate(segs):
        at = f"{where}: segments[{i}]"
        if not isinstance(seg, dict) or not isinstance(seg.get("name"), str) or not seg["name"]:
            raise EmuError(f"{at}: each segment needs a non-empty string 'name'")
        if seg["name"] in names:
            raise EmuError(f"{at}: duplicate segment name {seg['name']!r}")
        names.add(seg["name"])
        if seg.get("role") not in ROLES:
            raise EmuError(f"{at}.role: {seg.get('role')!r} is not one of {', '.join(ROLES)}")
        _check_graph_path(seg.get("onnx"), root, f"{at}.onnx")
        if seg["role"] == "decoder":
            _int_list(seg.get("layers"), 1, layers, f"{at}.layers", nonempty=True)
        if seg["role"] == "exit_head":
            _int_list([seg.get("after_layer")], 1, layers - 1, f"{at}.after_layer")


def _int_list(values: Any, lo: int, hi: int, where: str, nonempty: bool = False) -> None:
    ok = isinstance(values, list) and (values or not nonempty)
    if not ok or not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        raise EmuError(f"{where}: must be a list of integers, got {values!r}")
    bad = [v for v in values if not lo <= v <= hi]
    if bad:
        raise EmuError(f"{where}: {bad[0]} outside {lo}..{hi}")


def _check_graph_path(rel: Any, root: Path, where: str) -> None:
    if not isinstance(rel, str) or not rel:
        raise EmuError(f"{where}: must be a file name relative to {root}")
    target = (root / rel).resolve()
    if Path(rel).is_absolute() or not target.is_relative_to(root):
        raise EmuError(f"{where}: {rel!r} leaves the model's folder {root}")
    if not target.is_file():
        raise EmuError(f"{where}: {rel!r} not found in {root}")
