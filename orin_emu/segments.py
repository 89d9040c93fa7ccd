"""A model as the emulator sees it: segment graphs + manifest.json, lowered to kernels on demand.

``SegmentedModel.load`` reads the manifest through ``orin_emu.manifest.Manifest`` (format,
paths inside the folder, roles, layer and exit indices, validated once). ``kernels`` traces a
segment with its dims bound (``seq``, ``past``; ``batch``/``batch_size`` = 1), re-prices its
weights and lowers it for a runtime; results are cached in memory and on disk
(``orin_emu.cache``). ``weight_bytes`` is the stored size of one instance of each segment in a
precision. Both keep the roles a runtime stores FP16 (``Runtime.fp16_roles``: lm_head, except
under MLC) in FP16 whatever the precision.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

import onnx

from orin_emu.cache import DiskCache, count, file_sha256, kernels_to_json, make_key
from orin_emu.errors import EmuError
from orin_emu.formats import WeightFormat, get_format
from orin_emu.ir import Kernel, OpNode
from orin_emu.lowering import lower, reprice_weights
from orin_emu.manifest import ExitMix, Manifest, SegmentSpec
from orin_emu.onnx_trace import fallback_ops, stored_weight_bytes, trace_onnx
from orin_emu.runtime import FP16_ROLES, Runtime

if TYPE_CHECKING:
    from orin_emu.precision_map import PrecisionMap

WEIGHT_DIMS = {"seq": 1, "past": 1}  # weights do not depend on dims; any small binding works


class SegmentedModel:
    """Segment graphs of one model (an ``orin_emu.manifest.SimModel``); see the docstring."""

    def __init__(self, manifest: Manifest, root: Path, cache: DiskCache | None = None):
        self.manifest, self.root = manifest, root
        self.cache = cache if cache is not None else DiskCache()
        self._files = [s.onnx for s in manifest.segments]
        self._sha: dict[str, str] = dict(manifest.graphs)  # checked by Manifest.read
        self._dim_names: dict[str, set[str]] = {}
        self._traces: dict[tuple, list[OpNode]] = {}
        self._kernels: dict[tuple, list[Kernel]] = {}

    # ---- construction
    @classmethod
    def load(cls, manifest_path_or_dir: str | Path, cache: DiskCache | None = None):
        manifest, root = Manifest.read(manifest_path_or_dir)
        return cls(manifest, root, cache)

    @classmethod
    def from_onnx(cls, path: str | Path, cache: DiskCache | None = None) -> SegmentedModel:
        """A single graph as one segment named "single" (priced as stored unless asked)."""
        path = Path(path)
        if not path.is_file():
            raise EmuError(f"ONNX file not found: {path}")
        single = SegmentSpec(name="single", role="single", onnx=path.name)
        manifest = Manifest(model=path.stem, num_layers=0, segments=(single,), variant="onnx")
        return cls(manifest, path.resolve().parent, cache)

    def with_precisions(self, precisions: PrecisionMap) -> SegmentedModel:
        """The same graphs with every segment stored as ``precisions`` says (what an exporter
        writing that map into manifest.json gives)."""
        return SegmentedModel(precisions.apply(self.manifest), self.root, self.cache)

    def with_exit_mix(self, mix: ExitMix | None) -> SegmentedModel:
        """The same graphs with ``mix`` as the default exit mix (what an exporter writing it
        into manifest.json gives)."""
        manifest = dataclasses.replace(self.manifest, exit_mix=mix)
        return SegmentedModel(manifest, self.root, self.cache)

    def formats(
        self, precision: WeightFormat | None = None, runtime: Runtime | None = None
    ) -> dict[str, str | None]:
        """Segment name -> the format its weights are priced in (None: as the graph stores
        them), as ``kernels`` and ``weight_bytes`` resolve it."""
        out = {}
        for seg in self.manifest.segments:
            fmt = self._format(precision, seg, runtime)
            out[seg.name] = fmt.name if fmt is not None else None
        return out

    # ---- traces and kernels
    def trace(self, segment_name: str, *, seq: int, past: int = 0) -> list[OpNode]:
        """Per-node trace of a segment with ``seq``/``past`` bound (in-memory cached)."""
        seg = self.manifest.segment(segment_name)
        dims = self._dims(seg, seq, past)
        key = (seg.onnx, *sorted(dims.items()))
        if key not in self._traces:
            self._traces[key] = trace_onnx(self.root / seg.onnx, dims, segment=seg.name)
        return self._traces[key]

    def _dims(self, seg: SegmentSpec, seq: int, past: int) -> dict[str, int]:
        """The bindings this segment's graph uses (a vision graph ignores seq and past)."""
        _check_dims(seq, past)
        if seg.onnx not in self._dim_names:
            self._dim_names[seg.onnx] = graph_dim_names(self.root / seg.onnx)
        dims = {"seq": seq, "past": past, "batch": 1, "batch_size": 1}
        return {k: v for k, v in dims.items() if k in self._dim_names[seg.onnx]}

    def kernels(
        self,
        segment_name: str,
        *,
        seq: int,
        past: int = 0,
        runtime: Runtime,
        precision: WeightFormat | None = None,
        nf4_kernel: str = "bnb",
    ) -> list[Kernel]:
        """Kernels of one pass of a segment (memory + disk cached)."""
        seg = self.manifest.segment(segment_name)
        fmt = self._format(precision, seg, runtime)
        weights = fmt.name if fmt is not None else None
        dims = self._dims(seg, seq, past)
        lowering = {
            "fuses": runtime.fuses,
            "engine_fusions": runtime.engine_fusions,
            "split_nf4": runtime.splits_nf4(nf4_kernel),
        }
        mem_key = (segment_name, *sorted(dims.items()), *lowering.values(), weights)
        if mem_key in self._kernels:
            return self._kernels[mem_key]
        disk_key = make_key(
            kind="kernels",
            graph=self._graph_sha(seg),
            segment=segment_name,
            dims=dims,
            weight_precision=weights,
            **lowering,
        )
        kernels = self.cache.kernels(disk_key)
        if kernels is None:
            nodes = self.trace(segment_name, seq=seq, past=past)
            kernels = self._relabel(lower(_reprice(nodes, fmt), runtime, nf4_kernel), seg)
            self.cache.put(disk_key, kernels_to_json(kernels))
        self._kernels[mem_key] = kernels
        return kernels

    def weight_bytes(
        self, precision: WeightFormat | None = None, runtime: Runtime | None = None
    ) -> dict[str, int]:
        """Stored weight bytes of one instance of each segment (with scales/absmax), as
        ``runtime`` stores them (no runtime: the FP16-kept roles of bitsandbytes/TensorRT)."""
        out = {}
        for seg in self.manifest.segments:
            fmt = self._format(precision, seg, runtime)
            weights = fmt.name if fmt is not None else None
            key = make_key(kind="weights", graph=self._graph_sha(seg), weight_precision=weights)
            value = self.cache.get(key, count)
            if value is None:
                nodes = self.trace(seg.name, **WEIGHT_DIMS)
                value = stored_weight_bytes(_reprice(nodes, fmt))
                self.cache.put(key, value)
            out[seg.name] = value
        return out

    def fallback_ops(self) -> list[tuple[str, str, str]]:
        """(graph file, node, op) of every node the memory-bound fallback prices (``ops.base``),
        each graph file once (a scan of the graph's structure, disk cached by graph hash)."""
        out = []
        for name in dict.fromkeys(self._files):
            key = make_key(kind="fallback", graph=self._file_sha(name))
            found = self.cache.get(key, _fallback_scan)
            if found is None:
                found = {"fallback": [list(pair) for pair in fallback_ops(self.root / name)]}
                self.cache.put(key, found)
            out += [(name, node, op) for node, op in found["fallback"]]
        return out

    # ---- helpers
    def _format(
        self, precision: WeightFormat | None, seg: SegmentSpec, runtime: Runtime | None
    ) -> WeightFormat | None:
        """The format to price ``seg``'s weights in: the caller's, else the segment's own stored
        precision (an exporter may keep vision or heads FP16 beside an NF4 decoder), else the
        manifest's; FP16 for the roles ``runtime`` keeps FP16 (None: the default roles)."""
        fmt = precision
        if fmt is None:
            name = seg.precision or self.manifest.precision
            fmt = get_format(name) if name is not None else None
        kept = FP16_ROLES if runtime is None else runtime.fp16_roles
        return get_format("fp16") if fmt is not None and seg.role in kept else fmt

    def _graph_sha(self, seg: SegmentSpec) -> str:
        return self._file_sha(seg.onnx)

    def _file_sha(self, onnx_file: str) -> str:
        if onnx_file not in self._sha:
            self._sha[onnx_file] = file_sha256(self.root / onnx_file)
        return self._sha[onnx_file]

    def _relabel(self, kernels: list[Kernel], seg: SegmentSpec) -> list[Kernel]:
        """Segments sharing one graph file get their own name on its kernels."""
        if self._files.count(seg.onnx) == 1:
            return kernels
        return [dataclasses.replace(k, segment=seg.name) for k in kernels]


def _fallback_scan(value: object) -> dict[str, list[list[str]]]:
    """A cached fallback scan, {"fallback": [[node, op], ...]}; ValueError on anything else."""
    pairs = value.get("fallback") if isinstance(value, dict) else None
    if not isinstance(pairs, list) or not all(
        isinstance(p, list) and len(p) == 2 and all(isinstance(x, str) for x in p) for p in pairs
    ):
        raise ValueError("a fallback scan is not {'fallback': [[node, op], ...]}")
    return value


def _reprice(nodes: list[OpNode], fmt: WeightFormat | None) -> list[OpNode]:
    return nodes if fmt is None else reprice_weights(nodes, fmt)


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
