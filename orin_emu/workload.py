"""Workloads: which segment passes one emulated step runs, in which order, and where it syncs.

A step is a sequence of *chunks*; each chunk is a run of segment passes that ends in a
device-to-host sync (an exit decision, a sampled token, the final action). Variable depth is a
choice of *route* per step: route ``i`` runs the chunks up to exit ``i`` (the last route is
full depth). The simulator prices chunks, not kernels, which is what makes it fast.

Host-side work per chunk (``host_us``, at the runtime module's reference A78AE clock):
- nav-step / vla-actions: resize + normalise one 224x224 RGB frame and tokenise a short prompt:
  assumed 1000 us (PIL resize + numpy normalisation of 150k pixels on one A78AE core).
- token decoding: the runtime's ``token_us`` (sampling, stop check) per generated token.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orin_emu.errors import EmuError
from orin_emu.manifest import MAX_TOKENS, SegmentSpec, SimModel
from orin_emu.registry import Registry

FRAME_PREPROCESS_US = 1000.0  # assumption, see module docstring
DEFAULT_PROMPT_TOKENS = 24  # a short navigation instruction (OpenVLA's prompt template + task)
MAX_STEPS = 10_000_000  # assumption: ~12 emulated days of 10 Hz control; bounds run time
MAX_NEW_TOKENS = 65536  # half the longest context (MAX_TOKENS): room for the prompt
SEED_LIMIT = 2**63  # seeds are integers in 0..SEED_LIMIT-1 (numpy's SeedSequence takes >= 0)


@dataclass(frozen=True)
class Pass:
    """One run of one segment instance with bound symbolic dims."""

    segment: str
    seq: int
    past: int = 0
    layer: int | None = None  # decoder layer this instance stands for (1-based)


@dataclass(frozen=True)
class Chunk:
    """Segment passes enqueued back to back, then one device-to-host sync."""

    name: str
    passes: tuple[Pass, ...]
    host_us: float = 0.0  # CPU work before the first launch
    prefill_tokens: int = 0  # prompt tokens this chunk processes (for prefill rate)
    decode_tokens: int = 0  # tokens this chunk generates by decoding (for decode rate)


@dataclass(frozen=True)
class StepPlan:
    """The chunks of a workload and, per step, which route (prefix of chunks) it takes."""

    workload: str
    chunks: tuple[Chunk, ...]
    routes: tuple[tuple[int, ...], ...]  # route -> chunk indices, in order
    route_layers: tuple[int, ...]  # exit layer of each route (num_layers for full depth)
    step_routes: np.ndarray  # [steps] route index per step
    exit_layers: tuple[int, ...] = ()
    meta: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(self.step_routes.shape[0])


# assumption: 100 steps price a run in about a second and give a stable p95 (1 in 20 steps
# above it); the CLI's --steps and the pytest plugin both default to it, so their numbers agree.
DEFAULT_STEPS = 100


@dataclass(frozen=True)
class WorkloadOptions:
    """What the CLI passes down (already range-checked by :func:`check_options`)."""

    steps: int = DEFAULT_STEPS
    prompt_tokens: int | None = None
    new_tokens: int | None = None
    exit_layers: tuple[int, ...] = ()
    exit_probs: tuple[float, ...] = ()
    depth_trace: str | None = None
    seed: int = 0


def _one(model: SimModel, role: str) -> str:
    """The name of the model's (first) segment with ``role``."""
    found = model.manifest.by_role(role)
    if not found:
        names = ", ".join(sorted({s.role for s in model.manifest.segments}))
        raise EmuError(
            f"model {model.manifest.model!r} has no {role!r} segment (roles present: {names})"
        )
    return found[0].name


def _decoder_for(model: SimModel, layer: int) -> SegmentSpec:
    for seg in model.manifest.by_role("decoder"):
        if layer in seg.layers:
            return seg
    raise EmuError(f"no decoder segment covers layer {layer} of {model.manifest.num_layers}")


def _layers(model: SimModel, first: int, last: int, seq: int, past: int) -> tuple[Pass, ...]:
    """Decoder passes for layers first..last (1-based, inclusive); a sliding-window layer
    reads at most its window of cached keys."""
    segs = [_decoder_for(model, i) for i in range(first, last + 1)]
    return tuple(Pass(s.name, seq, s.cached(past), i) for i, s in enumerate(segs, start=first))


def _exit_head(model: SimModel, layer: int) -> str:
    heads = model.manifest.by_role("exit_head")
    for seg in heads:
        if seg.after_layer == layer:
            return seg.name
    have = sorted(s.after_layer for s in heads)
    raise EmuError(
        f"model {model.manifest.model!r} has no exit head after layer "
        f"{layer} (exit heads after layers: {have or 'none'})"
    )


def _tokens(model: SimModel, key: str, default: int) -> int:
    return int(model.manifest.tokens.get(key, default))


def read_depth_trace(path: str | Path, num_layers: int) -> np.ndarray:
    """Exit layer per step, one integer per line (blank lines and # comments ignored; at most
    ``MAX_STEPS`` steps, read line by line)."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as f:
            return _depth_values(f, path, num_layers)
    except (OSError, UnicodeDecodeError) as err:
        raise EmuError(f"cannot read depth trace {path}: {err}") from None


def _depth_values(lines, path: Path, num_layers: int) -> np.ndarray:
    values = []
    for lineno, raw in enumerate(lines, 1):
        text = raw.split("#", 1)[0].strip()
        if not text:
            continue
        try:
            layer = int(text)
        except ValueError:
            raise EmuError(
                f"{path}:{lineno}: expected one exit layer (integer), got {text!r}"
            ) from None
        if not 1 <= layer <= num_layers:
            raise EmuError(f"{path}:{lineno}: exit layer {layer} outside 1..{num_layers}")
        if len(values) == MAX_STEPS:
            raise EmuError(f"{path}:{lineno}: a depth trace has at most {MAX_STEPS} steps")
        values.append(layer)
    if not values:
        raise EmuError(f"{path}: depth trace has no steps")
    return np.asarray(values, dtype=np.int64)


def _routes_for_depths(
    depths: np.ndarray, exit_layers: Sequence[int], num_layers: int, where: str
) -> np.ndarray:
    """Map exit layers per step to route indices (len(exit_layers) is full depth)."""
    lookup = {layer: i for i, layer in enumerate(exit_layers)} | {num_layers: len(exit_layers)}
    bad = sorted({int(d) for d in depths} - set(lookup))
    if bad:
        raise EmuError(
            f"{where}: exit layer(s) {bad} are not exits {list(exit_layers)} "
            f"nor full depth {num_layers}"
        )
    return np.fromiter((lookup[int(d)] for d in depths), dtype=np.int64, count=len(depths))


def _nav_routes(model, opts: WorkloadOptions) -> tuple[tuple[int, ...], np.ndarray, str]:
    """Exit layers, per-step route indices and where the depths came from: --depth-trace,
    --exit-probs, else the exit mix measured for the exported model (its manifest's), else
    full depth."""
    num_layers = model.manifest.num_layers
    if opts.depth_trace:
        depths = read_depth_trace(opts.depth_trace, num_layers)
        exits = tuple(opts.exit_layers) or tuple(
            sorted({int(d) for d in depths if d < num_layers} | set(model.manifest.exit_layers))
        )
        reps = -(-opts.steps // len(depths))  # repeat the trace in order when --steps is longer
        depths = np.tile(depths, reps)[: opts.steps]
        routes = _routes_for_depths(depths, exits, num_layers, opts.depth_trace)
        return exits, routes, f"depth trace {opts.depth_trace}"
    exits, probs, source = tuple(opts.exit_layers), opts.exit_probs, "--exit-probs"
    mix = model.manifest.exit_mix
    if not exits and mix is not None:
        exits, probs, source = model.manifest.exit_layers, mix.probs, f"measured ({mix.source})"
    elif not exits:
        source = "full depth (no exit mix given)"
    p = np.asarray(probs, dtype=np.float64)
    full = 1.0 - p.sum()
    rng = np.random.default_rng([opts.seed, 1])  # its own stream: depth draws don't move noise
    routes = rng.choice(len(exits) + 1, size=opts.steps, p=np.append(p, max(full, 0.0)))
    return exits, routes.astype(np.int64), source


def _frame_passes(model, vision: int, prompt: int) -> tuple[Pass, ...]:
    """One camera frame through the vision encoder and the prompt through the embedding."""
    return (Pass(_one(model, "vision"), vision), Pass(_one(model, "embed"), prompt))


def _prefix_routes(n_chunks: int) -> tuple[tuple[int, ...], ...]:
    return tuple(tuple(range(i + 1)) for i in range(n_chunks))


def nav_step(model, opts: WorkloadOptions, token_us: float = 0.0) -> StepPlan:
    """One frame -> vision -> prefill up to the exit layer -> the exit heads passed -> action."""
    del token_us  # one action from a head, no token decoding
    exits, step_routes, depth_source = _nav_routes(model, opts)
    vision = _tokens(model, "vision", 0)
    prompt = opts.prompt_tokens or _tokens(model, "prompt", DEFAULT_PROMPT_TOKENS)
    seq = vision + prompt
    depth = model.manifest.num_layers
    bounds = (0, *exits, depth)
    chunks = []
    for i, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        head = Pass(_exit_head(model, hi) if hi < depth else _one(model, "final_head"), 1)
        first = _frame_passes(model, vision, prompt) if i == 0 else ()
        chunks.append(
            Chunk(
                name=f"layers {lo + 1}-{hi}" + (" + exit" if hi < depth else " + head"),
                passes=(*first, *_layers(model, lo + 1, hi, seq, 0), head),
                host_us=FRAME_PREPROCESS_US if i == 0 else 0.0,
            )
        )
    return StepPlan(
        "nav-step",
        tuple(chunks),
        _prefix_routes(len(chunks)),
        (*exits, depth),
        step_routes,
        exits,
        {"seq": seq, "prompt": prompt, "depth_source": depth_source},
    )


def _decode_chunks(model, context: int, new_tokens: int, token_us: float) -> list[Chunk]:
    """Tokens 2..new_tokens, one chunk each (token 1 comes from the prefill's logits)."""
    embed, head = _one(model, "embed"), _one(model, "lm_head")
    chunks = []
    for t in range(1, new_tokens):
        past = context + t - 1
        chunks.append(
            Chunk(
                name=f"decode {t + 1}",
                passes=(
                    Pass(embed, 1, past),
                    *_layers(model, 1, model.manifest.num_layers, 1, past),
                    Pass(head, 1, past),
                ),
                host_us=token_us,
                decode_tokens=1,
            )
        )
    return chunks


def _single_route(plan_chunks: list[Chunk], name: str, model, opts: WorkloadOptions, meta: dict):
    if opts.exit_layers or opts.exit_probs or opts.depth_trace:
        raise EmuError(f"--exit-layers/--exit-probs/--depth-trace apply to nav-step, not {name}")
    routes = (tuple(range(len(plan_chunks))),)
    return StepPlan(
        name,
        tuple(plan_chunks),
        routes,
        (model.manifest.num_layers,),
        np.zeros(opts.steps, dtype=np.int64),
        (),
        meta,
    )


def vla_actions(model, opts: WorkloadOptions, token_us: float = 0.0) -> StepPlan:
    """OpenVLA's loop: vision + prefill, then --new-tokens action tokens with a KV cache."""
    prompt = opts.prompt_tokens or _tokens(model, "prompt", DEFAULT_PROMPT_TOKENS)
    seq = _tokens(model, "vision", 0) + prompt
    new = opts.new_tokens or 7  # OpenVLA: one token per action dimension (7-DoF)
    lm = _one(model, "lm_head")
    prefill = Chunk(
        name="vision + prefill",
        passes=(
            *_frame_passes(model, seq - prompt, prompt),
            *_layers(model, 1, model.manifest.num_layers, seq, 0),
            Pass(lm, 1, 0),
        ),
        host_us=FRAME_PREPROCESS_US + token_us,
        prefill_tokens=seq,
    )
    chunks = [prefill, *_decode_chunks(model, seq, new, token_us)]
    return _single_route(chunks, "vla-actions", model, opts, {"seq": seq, "new_tokens": new})


def llm_decode(model, opts: WorkloadOptions, token_us: float = 0.0) -> StepPlan:
    """Text prefill of --prompt-tokens, then --new-tokens decoded (token 1 from the prefill)."""
    prompt = opts.prompt_tokens or 16  # "short prompt" of the calibration points (assumption)
    new = opts.new_tokens or 128
    prefill = Chunk(
        name="prefill",
        passes=(
            Pass(_one(model, "embed"), prompt),
            *_layers(model, 1, model.manifest.num_layers, prompt, 0),
            Pass(_one(model, "lm_head"), 1, 0),
        ),
        host_us=token_us,
        prefill_tokens=prompt,
    )
    chunks = [prefill, *_decode_chunks(model, prompt, new, token_us)]
    return _single_route(chunks, "llm-decode", model, opts, {"prompt": prompt, "new_tokens": new})


def single_pass(model, opts: WorkloadOptions, token_us: float = 0.0) -> StepPlan:
    """One forward of every segment in manifest order (an --onnx graph is one segment)."""
    del token_us
    seq = opts.prompt_tokens or 1
    passes = tuple(Pass(s.name, seq, 0) for s in model.manifest.segments)
    return _single_route([Chunk("forward", passes)], "single-pass", model, opts, {"seq": seq})


@dataclass(frozen=True)
class Workload:
    """A named step plan: ``plan(model, opts, token_us)`` builds it for a model."""

    name: str
    plan: Callable[..., StepPlan]

    @property
    def description(self) -> str:
        return (self.plan.__doc__ or "").strip().splitlines()[0]


WORKLOADS: Registry[Workload] = Registry("workload")
for _name, _plan in (
    ("nav-step", nav_step),
    ("vla-actions", vla_actions),
    ("llm-decode", llm_decode),
    ("single-pass", single_pass),
):
    WORKLOADS.register(Workload(_name, _plan))


def check_seed(seed) -> int:
    """The one seed rule of the toolkit (emulator and environment): an integer in
    0..SEED_LIMIT-1."""
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < SEED_LIMIT:
        raise EmuError(f"--seed {seed}: must be an integer in 0..2**63-1")
    return seed


def check_options(opts: WorkloadOptions, num_layers: int | None = None) -> None:
    """Range checks (the depth bound only once ``num_layers`` is known): one-line errors."""
    check_seed(opts.seed)
    if not 1 <= opts.steps <= MAX_STEPS:
        raise EmuError(f"--steps {opts.steps}: must be in 1..{MAX_STEPS}")
    for flag, value, hi in (
        ("--prompt-tokens", opts.prompt_tokens, MAX_TOKENS),
        ("--new-tokens", opts.new_tokens, MAX_NEW_TOKENS),
    ):
        if value is not None and not 1 <= value <= hi:
            raise EmuError(f"{flag} {value}: must be in 1..{hi}")
    exits = list(opts.exit_layers)
    if exits != sorted(set(exits)) or any(e < 1 for e in exits):
        raise EmuError(f"--exit-layers {exits}: need strictly increasing layers >= 1")
    if num_layers is not None and exits and exits[-1] >= num_layers:
        raise EmuError(
            f"--exit-layers {exits}: exit layer {exits[-1]} is not inside the "
            f"model's depth (exits must be in 1..{num_layers - 1})"
        )
    if opts.depth_trace:
        if opts.exit_probs:
            raise EmuError("--exit-probs and --depth-trace are alternatives; give one")
        return
    probs = list(opts.exit_probs)
    if len(probs) != len(exits):
        raise EmuError(f"--exit-probs has {len(probs)} values for {len(exits)} --exit-layers")
    if any(not 0.0 <= p <= 1.0 for p in probs) or sum(probs) > 1.0 + 1e-9:
        raise EmuError(f"--exit-probs {probs}: each in [0, 1] and summing to <= 1")


def build_plan(
    name: str, model: SimModel, opts: WorkloadOptions, token_us: float = 0.0
) -> StepPlan:
    """The named workload's step plan for ``model``."""
    workload = WORKLOADS.get(name)
    check_options(opts, model.manifest.num_layers)
    return workload.plan(model, opts, token_us=token_us)
