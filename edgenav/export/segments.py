"""Export an architecture as segment graphs + manifest.json (the ``orin_emu/manifest.py`` format).

Segments: ``vision`` (VLA only: encoders + projector, pixels [1, C, H, W] -> tokens),
``embed`` (token ids [1, seq] -> hidden), ``decoder`` (one layer: hidden [1, seq, d], cos/sin
[1, seq, head_dim], past_key/past_value [1, n_kv, past, head_dim] -> hidden, present key/value)
and ``lm_head`` (final norm + vocabulary projection of the last token; ``lm_head=False`` leaves
it out, for models whose own heads replace the vocabulary projection).

Weightless (the default, for 7B-scale configs): modules and inputs live on the ``meta`` device,
the graphs declare every weight as a graph input with its shape but hold no data, and ONE decoder
graph stands for all layers (``layers: [1..L]``). With ``weightless=False`` the graphs carry
real weights (random-initialised from ``seed`` unless ``model=`` is given) and every layer gets
its own graph, so onnxruntime reproduces the torch model.

Extension points (used by edgenav.model for exit/action heads and by edgenav.quant):

* ``extra_segments(ctx) -> list[Segment]``: more graphs (exit heads, final head) built from the
  same ``ExportContext`` (the model being exported, its device and dtype, example-input maker).
* ``post_process(onnx_model, segment) -> onnx_model``: runs on each shape-inferred graph before
  it is saved, e.g. to replace MatMuls by MatMulBnb4 / MatMulNBits.
* ``model=``: export this (trained, quantized ...) model instead of a freshly built one.

* ``finish_manifest(manifest) -> manifest``: adds to the manifest (per-segment precision, an
  exporter's own notes) before it is written.

Re-export is skipped when ``out_dir`` already holds the export of the same config, options and
exporter code (a content hash kept next to the manifest); with hooks or a given model, pass
``cache_key`` to opt into that cache (callables and weights cannot be hashed reliably).

Writes are ordered so that a kill anywhere leaves a folder that is refused, never one that
prices wrong: the old manifest and key go first, then the graphs, the key, and the manifest
(with the graphs' hashes) once, last. A re-run removes the temp files a killed run left.
"""

from __future__ import annotations

import contextlib
import logging
import tempfile
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import onnx
import torch
from torch import Tensor, nn
from tqdm import tqdm

from edgenav.arch.config import ArchConfig, LlamaConfig, VLAConfig, load_arch
from edgenav.arch.llama import LlamaBackbone, LlamaForCausalLM, softcap
from edgenav.arch.vla import PrismaticVLA
from edgenav.errors import EdgeNavError
from edgenav.export.options import (
    KEY_FILE,
    ExportOptions,
    export_key,
    export_tokens,
    is_cached,
    text_config,
)
from orin_emu.atomic import atomic_write, remove_stale_temps
from orin_emu.manifest import MANIFEST, Manifest, SegmentSpec
from orin_emu.onnx_trace import ACTIVATION_INPUTS_KEY, SEGMENT_KEY

EXAMPLE_PAST = 4  # traced cache length; not 0/1, which torch.export would specialise on


@dataclass
class Segment:
    """One graph: a module, example inputs (in forward's order), and its manifest entry.

    ``module=None`` reuses the graph of an earlier segment with the same ``onnx`` file (several
    instances of one template, e.g. exit heads of the same shape).
    """

    name: str
    role: str
    module: nn.Module | None
    inputs: dict[str, Tensor] = field(default_factory=dict)
    outputs: tuple[str, ...] = ()
    dynamic: dict[str, dict[int, str]] = field(default_factory=dict)  # input -> {axis: dim}
    fields: dict = field(default_factory=dict)  # extra manifest keys: layers, after_layer, ...
    onnx: str | None = None  # file name; default "<name>.onnx"
    params: int | None = None  # default: the module's parameter count

    @property
    def file(self) -> str:
        return self.onnx or f"{self.name}.onnx"


@dataclass(frozen=True)
class ExportContext:
    """What hooks get: the model being exported and how to make matching example inputs."""

    config: ArchConfig
    model: nn.Module
    device: torch.device
    dtype: torch.dtype
    tokens: dict[str, int]
    weightless: bool

    @property
    def text(self) -> LlamaConfig:
        return self.config if isinstance(self.config, LlamaConfig) else self.config.text

    @property
    def backbone(self) -> LlamaBackbone:
        """``model.backbone`` (PrismaticVLA) or ``model.model`` (LlamaForCausalLM)."""
        return self.model.backbone if hasattr(self.model, "backbone") else self.model.model

    @property
    def seq(self) -> int:
        return sum(self.tokens.values())

    def tensor(self, *shape: int, dtype: torch.dtype | None = None) -> Tensor:
        """An example input (random when weighted, so exported graphs can be checked)."""
        dtype = dtype or self.dtype
        if self.weightless:
            return torch.empty(shape, dtype=dtype, device=self.device)
        if not dtype.is_floating_point:
            return torch.zeros(shape, dtype=dtype)
        return torch.randn(shape, generator=torch.Generator().manual_seed(0)).to(dtype)


SegmentFn = Callable[[ExportContext], list[Segment]]
PostProcess = Callable[[onnx.ModelProto, Segment], onnx.ModelProto]


# ----------------------------------------------------------------------------- segments


class VisionSegment(nn.Module):
    """The VLA's encoders + projector(s) only (so the graph holds no backbone weights)."""

    def __init__(self, vla: PrismaticVLA):
        super().__init__()
        self.config = vla.config
        self.vision, self.projector = vla.vision, vla.projector
        if vla.config.map_vision is not None:
            self.map_vision, self.map_projector = vla.map_vision, vla.map_projector

    def forward(self, pixels: Tensor, egomap: Tensor | None = None) -> Tensor:
        return PrismaticVLA.vision_tokens(self, pixels, egomap)  # reads only these modules


class LMHeadSegment(nn.Module):
    """Final norm + vocabulary projection of the last position: hidden [B, T, d] -> [B, V]
    (soft-capped when the config caps logits)."""

    def __init__(self, norm: nn.Module, lm_head: nn.Linear, cap: float | None = None):
        super().__init__()
        self.norm, self.lm_head, self.cap = norm, lm_head, cap

    def forward(self, hidden: Tensor) -> Tensor:
        return softcap(self.lm_head(self.norm(hidden[:, -1])), self.cap)


class EmbedSegment(nn.Module):
    """Token ids -> the backbone's input hidden (scaled, plus learned positions if any)."""

    def __init__(self, backbone: LlamaBackbone):
        super().__init__()
        self.config, self.embed_tokens = backbone.config, backbone.embed_tokens
        self.rotary_emb = backbone.rotary_emb
        if backbone.rotary_emb is None:
            self.embed_positions = backbone.embed_positions

    def forward(self, input_ids: Tensor) -> Tensor:
        return LlamaBackbone.embed(self, input_ids)  # reads only these modules


class NoRopeLayer(nn.Module):
    """A decoder layer of a model without rotary (learned positions): no cos/sin inputs."""

    def __init__(self, layer: nn.Module):
        super().__init__()
        self.layer = layer

    def forward(self, hidden: Tensor, past_key: Tensor, past_value: Tensor):
        return self.layer(hidden, None, None, past_key, past_value)


def vision_segments(ctx: ExportContext) -> list[Segment]:
    if not isinstance(ctx.config, VLAConfig):
        return []
    v, m = ctx.config.vision[0], ctx.config.map_vision
    inputs = {"pixels": ctx.tensor(1, v.num_channels, v.image_size, v.image_size)}
    if m is not None:
        inputs["egomap"] = ctx.tensor(1, m.num_channels, m.image_size, m.image_size)
    return [Segment("vision", "vision", VisionSegment(ctx.model), inputs, ("vision_tokens",))]


def _layer_groups(cfg: LlamaConfig, weightless: bool) -> list[tuple[int | None, list[int]]]:
    """(sliding window, 1-based layers) per decoder graph: weightless, one template per window
    (Gemma 2 alternates two); weighted, one graph per layer (each has its own weights)."""
    layers = range(1, cfg.num_hidden_layers + 1)
    if not weightless:
        return [(cfg.layer_window(i - 1), [i]) for i in layers]
    windows = dict.fromkeys(cfg.layer_window(i - 1) for i in layers)
    return [(w, [i for i in layers if cfg.layer_window(i - 1) == w]) for w in windows]


def _decoder_segments(ctx: ExportContext) -> list[Segment]:
    cfg, bb, seq = ctx.text, ctx.backbone, ctx.seq
    hidden = ctx.tensor(1, seq, cfg.hidden_size)
    # Distinct tensors per input: torch.export merges inputs that are the same object.
    key, value = (ctx.tensor(1, cfg.num_key_value_heads, EXAMPLE_PAST, cfg.head_dim) for _ in "kv")
    inputs = {"hidden": hidden}
    dynamic = {"hidden": {1: "seq"}, "past_key": {2: "past"}, "past_value": {2: "past"}}
    if cfg.rope_dim:  # cos/sin [1, seq, rope_dim]; learned positions are added in embed
        inputs |= {n: ctx.tensor(1, seq, cfg.rope_dim) for n in ("cos", "sin")}
        dynamic |= {"cos": {1: "seq"}, "sin": {1: "seq"}}
    inputs |= {"past_key": key, "past_value": value}
    outputs = ("hidden_out", "present_key", "present_value")
    groups = _layer_groups(cfg, ctx.weightless)
    segments = []
    dynamic = {k: v for k, v in dynamic.items() if k in inputs}
    for n, (window, layers) in enumerate(groups):
        layer = bb.layers[layers[0] - 1]
        module = layer if cfg.rope_dim else NoRopeLayer(layer)
        fields = {"layers": layers} | ({"kv_window": window} if window else {})
        segments.append(Segment(_decoder_name(ctx.weightless, n, window, layers), "decoder",
                                module, dict(inputs), outputs, dynamic, fields))  # fmt: skip
    return segments


def _decoder_name(weightless: bool, n: int, window: int | None, layers: list[int]) -> str:
    """decoder_<layer> (weighted), else decoder, then decoder_full / decoder_window<W>."""
    if not weightless:
        return f"decoder_{layers[0]}"
    if n == 0:
        return "decoder"
    return f"decoder_window{window}" if window else "decoder_full"


def backbone_segments(ctx: ExportContext, lm_head: bool = True) -> list[Segment]:
    """embed, decoder layer(s) and (``lm_head``) the vocabulary head of the backbone."""
    cfg, bb, seq = ctx.text, ctx.backbone, ctx.seq
    ids = ctx.tensor(1, seq, dtype=torch.int64)
    embed = Segment("embed", "embed", EmbedSegment(bb), {"input_ids": ids}, ("hidden",),
                    {"input_ids": {1: "seq"}})  # fmt: skip
    decoders = _decoder_segments(ctx)
    if not lm_head:
        return [embed, *decoders]
    tied = {"shares_weights_with": "embed"} if cfg.tie_word_embeddings else {}
    module = LMHeadSegment(bb.norm, ctx.model.lm_head, cfg.final_logit_softcapping)
    head = Segment("lm_head", "lm_head", module, {"hidden": ctx.tensor(1, seq, cfg.hidden_size)},
                   ("logits",), {"hidden": {1: "seq"}}, tied)  # fmt: skip
    return [embed, *decoders, head]


# ----------------------------------------------------------------------------- export


def _dynamic_shapes(seg: Segment) -> tuple | None:
    if not seg.dynamic:
        return None
    dims = {name: torch.export.Dim(name) for axes in seg.dynamic.values() for name in axes.values()}
    return tuple(
        {axis: dims[d] for axis, d in seg.dynamic.get(name, {}).items()} or None
        for name in seg.inputs
    )


def _normalise_dims(model: onnx.ModelProto) -> None:
    """One spelling for derived dims ("seq + past" and "past + seq" are the same length)."""
    values = [*model.graph.input, *model.graph.output, *model.graph.value_info]
    for v in values:
        for d in v.type.tensor_type.shape.dim:
            if d.dim_param == "seq + past":
                d.dim_param = "past + seq"


@contextlib.contextmanager
def _shared_torchlib_registry():
    """Build torch.onnx's torchlib registry once per process instead of once per export.

    ``torch.onnx.export`` re-parses ~1000 onnxscript functions on every call (about 3 s, most
    of a small segment's export time). The registry is read-only unless a custom translation
    table is passed, which we never do. Speed only: if torch moves this private class, the
    patch is skipped and exports are just slower.
    """
    try:
        from torch.onnx._internal.exporter._registration import ONNXRegistry
    except ImportError:
        yield
        return
    original = ONNXRegistry.__dict__["from_torchlib"]

    def cached(opset_version=None):
        if opset_version not in _REGISTRIES:
            kw = {} if opset_version is None else {"opset_version": opset_version}
            _REGISTRIES[opset_version] = original.__func__(ONNXRegistry, **kw)
        return _REGISTRIES[opset_version]

    ONNXRegistry.from_torchlib = staticmethod(cached)
    try:
        yield
    finally:
        ONNXRegistry.from_torchlib = original


_REGISTRIES: dict = {}
# Node metadata that is bulky and machine-specific (source paths): dropped so graphs stay small
# and hash the same on every clone. ``namespace`` and the module scopes are kept (attribution).
DROP_NODE_METADATA = ("pkg.torch.onnx.stack_trace", "pkg.torch.onnx.fx_node")


def _strip_node_metadata(model: onnx.ModelProto) -> None:
    for node in model.graph.node:
        keep = [p for p in node.metadata_props if p.key not in DROP_NODE_METADATA]
        del node.metadata_props[:]
        node.metadata_props.extend(keep)


@contextlib.contextmanager
def _quiet_exporter():
    """Silence the exporter's deprecation chatter and its 'torchvision not installed' notes."""
    log = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            warnings.filterwarnings("ignore", message=".*axis name", category=UserWarning)
            warnings.filterwarnings(
                "ignore", message=".*create_rename_mapping", category=UserWarning
            )
            yield
    finally:
        log.setLevel(level)


def trace_graph(seg: Segment, weightless: bool) -> onnx.ModelProto:
    """torch.export one segment to ONNX and shape-infer every intermediate."""
    with tempfile.TemporaryDirectory() as tmp, _quiet_exporter(), _shared_torchlib_registry():
        program = torch.onnx.export(
            seg.module.eval(),
            tuple(seg.inputs.values()),
            dynamo=True,
            optimize=False,
            input_names=list(seg.inputs),
            output_names=list(seg.outputs),
            dynamic_shapes=_dynamic_shapes(seg),
            verbose=False,
        )
        raw = Path(tmp) / "graph.onnx"
        keep = {"include_initializers": not weightless, "keep_initializers_as_inputs": weightless}
        program.save(raw, **keep)
        model = onnx.load(raw)
    _strip_node_metadata(model)
    _normalise_dims(model)
    return onnx.shape_inference.infer_shapes(model, strict_mode=True, data_prop=True)


def _signature(seg: Segment) -> tuple:
    """Segments with equal signatures compute the same function of their weights."""
    params = tuple((k, tuple(v.shape), v.dtype) for k, v in seg.module.state_dict().items())
    inputs = tuple((k, tuple(v.shape), v.dtype) for k, v in seg.inputs.items())
    return type(seg.module), seg.role, params, inputs, seg.outputs, repr(seg.dynamic)


def with_weights(template: onnx.ModelProto, module: nn.Module) -> onnx.ModelProto:
    """A copy of ``template`` whose initializers hold ``module``'s weights (same names)."""
    model = onnx.ModelProto()
    model.CopyFrom(template)
    state = module.state_dict()
    for init in model.graph.initializer:
        if init.name in state:
            arr = state[init.name].detach().cpu().numpy()
            init.CopyFrom(onnx.numpy_helper.from_array(arr, init.name))
    return model


def _tag(model: onnx.ModelProto, seg: Segment) -> None:
    """Tell orin_emu which graph inputs are activations (the rest are weights) and the segment."""
    props = {p.key: p.value for p in model.metadata_props}
    props |= {ACTIVATION_INPUTS_KEY: ",".join(seg.inputs), SEGMENT_KEY: seg.name}
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, props)


def _export_all(segments, out: Path, weightless: bool, post_process: PostProcess | None):
    """Trace each distinct graph once; same-structure segments reuse it with their weights."""
    templates: dict[tuple, onnx.ModelProto] = {}
    exported: set[str] = set()
    for seg in tqdm(segments, desc="export segments", disable=None, leave=False):
        if seg.module is None or seg.file in exported:
            continue
        sig = _signature(seg)
        with torch.no_grad():
            if sig not in templates:
                templates[sig] = trace_graph(seg, weightless)
            model = with_weights(templates[sig], seg.module)
        _tag(model, seg)
        if post_process is not None:
            model = post_process(model, seg)
        atomic_write(out / seg.file, model.SerializeToString())
        exported.add(seg.file)


def _param_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())  # parameters() yields tied weights once


def _build_model(cfg: ArchConfig, weightless: bool, dtype: torch.dtype, seed: int) -> nn.Module:
    cls = PrismaticVLA if isinstance(cfg, VLAConfig) else LlamaForCausalLM
    if weightless:
        with torch.device("meta"):
            return cls(cfg).to(dtype)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return cls(cfg).to(dtype)


def export_segments(
    arch: str | Path | ArchConfig,
    out_dir: str | Path,
    options: ExportOptions | None = None,
    **kwargs,
) -> Path:
    """Write ``out_dir/<segment>.onnx`` + ``manifest.json``; returns the manifest path.

    ``options`` (or the same fields as keywords) say what to export; see ``ExportOptions`` and
    the module docstring for the hooks. An up-to-date export already in ``out_dir`` is kept.
    """
    if options is not None and kwargs:
        raise EdgeNavError("export_segments: pass ExportOptions or keywords, not both")
    opts = options or ExportOptions(**kwargs)
    cfg = arch if isinstance(arch, LlamaConfig | VLAConfig) else load_arch(arch)
    opts.check(cfg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    key = export_key(cfg, opts)
    if is_cached(out, key):
        return out / MANIFEST
    dtype = opts.dtype or (torch.float16 if opts.weightless else torch.float32)
    model = opts.model
    if model is None:
        model = _build_model(cfg, opts.weightless, dtype, opts.seed)
    device = torch.device("meta") if opts.weightless else torch.device("cpu")
    tokens = export_tokens(cfg, opts.tokens)
    ctx = ExportContext(cfg, model, device, dtype, tokens, opts.weightless)
    segments = vision_segments(ctx) + backbone_segments(ctx, opts.lm_head)
    segments += opts.extra_segments(ctx) if opts.extra_segments else []
    specs = _specs(segments)

    # From here the folder is being rewritten: without key and manifest it never looks complete.
    (out / KEY_FILE).unlink(missing_ok=True)
    (out / MANIFEST).unlink(missing_ok=True)
    remove_stale_temps(out, [KEY_FILE, MANIFEST, *{seg.file for seg in segments}])
    _export_all(segments, out, opts.weightless, opts.post_process)
    manifest = Manifest(
        model=cfg.name,
        num_layers=text_config(cfg).num_hidden_layers,
        segments=specs,
        variant=opts.variant,
        precision=opts.precision,
        exit_layers=tuple(sorted(opts.exit_layers)),
        tokens=tokens,
    )
    if opts.finish_manifest is not None:
        manifest = opts.finish_manifest(manifest)
    if key is not None:
        atomic_write(out / KEY_FILE, key.encode())
    return manifest.write(out)  # the last write: from here the folder is an export


def _specs(segments: list[Segment]) -> tuple[SegmentSpec, ...]:
    """Manifest entries; checks names are unique and shared files have an exporting segment."""
    owners = {}
    for seg in segments:
        if seg.module is not None:
            owners.setdefault(seg.file, seg)
    names = [s.name for s in segments]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise EdgeNavError(f"segment name {dup!r} appears twice")
    specs = []
    for seg in segments:
        if seg.file not in owners:
            raise EdgeNavError(f"segment {seg.name!r}: no segment with a module exports {seg.file}")
        params = seg.params if seg.params is not None else _param_count(owners[seg.file].module)
        fields = dict(seg.fields)
        known = {k: fields.pop(k) for k in ("after_layer", "precision", "shares_weights_with",
                                            "kv_window") if k in fields}  # fmt: skip
        layers = tuple(fields.pop("layers", ()))
        specs.append(SegmentSpec(seg.name, seg.role, seg.file, params, layers, **known,
                                 extra=fields))  # fmt: skip
    return tuple(specs)
