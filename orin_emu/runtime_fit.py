"""End-to-end calibration points, and the runtime parameters fitted to the decode ones.

The microbenchmarks (orin-calibration.json) fix the GPU model: DRAM and tensor throughput, the
GPU-side launch latency. What they leave open is the runtime's own overhead in MLC's batch-1
decode loop: the GPU idle between dependent kernels beyond the launch latency
(``gpu_gap_cycles``, GPU-side, so in GPU cycles) and the host work per generated token
(``token_us``: sampling, stop check, the sync; CPU-side, scaled by the CPU clock). These two
are fitted, by least squares on the relative error, to the three AGX Orin MAXN MLC decode rates
(Llama-3.2-1B, Llama-3.2-3B, TinyLlama-1.1B; 4-bit weights, FP16 math, batch 1) predicted by
the ``llm-decode`` workload on the ``mlc`` runtime at ``w4a16``. Nothing else is tuned to them.

The TensorRT-LLM Llama-3-8B points (INT4 weight-only, 512 prompt + 512 generated) run on the
``tensorrt`` runtime with its assumed host costs: the context phase fits the GPU model's
``mixed_input_eff`` (orin_emu.calibration), the generation phase is predicted, not fitted. Both
were measured with CUDA graphs on; the ``tensorrt`` runtime's launch structure prices them (a
CUDA-graph replay would remove the host enqueue per layer: a few % of an 8B decode token,
negligible next to a 260 ms prefill).

The models' weightless segment graphs ship in ``data/decode_graphs`` (orin_emu reads only
ONNX; ``edgenav calibrate --refresh-graphs`` re-exports them from the architecture configs).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from functools import cache, partial
from pathlib import Path

import numpy as np

from orin_emu.atomic import atomic_write
from orin_emu.calibration import Predictor, measured
from orin_emu.hardware import GpuEfficiency, KernelTable
from orin_emu.profile import load_profile
from orin_emu.runtime import FIT_FILE, get_runtime

DATA = Path(__file__).resolve().parent / "data"
GRAPHS_DIR = DATA / "decode_graphs"
FIT_PATH = DATA / FIT_FILE
PROFILE, MODE, PRECISION = "jetson-agx-orin-64gb", "MAXN", "w4a16"


@dataclass(frozen=True)
class EndToEnd:
    """One end-to-end point: the architecture whose graphs predict it and its setting."""

    id: str
    arch: str
    runtime: str
    prompt_tokens: int
    new_tokens: int
    metric: str  # "decode_tokens_per_s" | "prefill_ms"


MLC_SHORT = {"runtime": "mlc", "metric": "decode_tokens_per_s",
             # assumption: "short prompt" and the generation length of the published chart,
             # not stated exactly
             "prompt_tokens": 16, "new_tokens": 128}  # fmt: skip
TRTLLM_512 = {"runtime": "tensorrt", "prompt_tokens": 512, "new_tokens": 512}
CONTEXT_POINT = EndToEnd("llama-3-8b-trtllm-int4-context-512", "llama-3-8b",
                         metric="prefill_ms", **TRTLLM_512)  # fmt: skip
POINTS = {
    p.id: p
    for p in (
        EndToEnd("llama-3.2-1b-w4a16-decode", "llama-3.2-1b", **MLC_SHORT),
        EndToEnd("llama-3.2-3b-w4a16-decode", "llama-3.2-3b", **MLC_SHORT),
        EndToEnd("tinyllama-1.1b-w4a16-decode", "tinyllama-1.1b", **MLC_SHORT),
        CONTEXT_POINT,
        EndToEnd(
            "llama-3-8b-trtllm-int4-decode-512",
            "llama-3-8b",
            metric="decode_tokens_per_s",
            **TRTLLM_512,
        ),
    )  # fmt: skip
}
GRAPH_ARCHS = sorted({p.arch for p in POINTS.values()})  # what --refresh-graphs exports
RUNTIME = "mlc"  # the runtime whose parameters the decode points fit
FITTED = ("gpu_gap_cycles", "token_us")
# lower, upper per FITTED: non-negative, physical (50 us of gap at 1.3 GHz; 5 ms a token)
BOUNDS = ((0.0, 0.0), (65000.0, 5000.0))


@cache
def _model(arch: str):
    from orin_emu.segments import SegmentedModel

    return SegmentedModel.load(GRAPHS_DIR / arch)


def _config(runtime):
    from orin_emu.sim import SimConfig

    return SimConfig(profile=load_profile(PROFILE), power_mode=MODE, runtime=runtime,
                     precision=PRECISION, jitter=0.0)  # fmt: skip


def _plan(point: EndToEnd, new_tokens: int | None = None, runtime=None):
    from orin_emu.workload import WorkloadOptions, build_plan

    opts = WorkloadOptions(steps=1, prompt_tokens=point.prompt_tokens,
                           new_tokens=new_tokens or point.new_tokens)  # fmt: skip
    token_us = (runtime or get_runtime(point.runtime)).token_us
    return build_plan("llm-decode", _model(point.arch), opts, token_us=token_us)


def predict_point(point_id: str, params: dict[str, float] | None = None) -> float:
    """An end-to-end point in its unit (fitted runtime params unless ``params`` are given)."""
    from orin_emu.sim import emulate

    point = POINTS[point_id]
    runtime = get_runtime(point.runtime, fitted=params is None)
    runtime = replace(runtime, **params) if params else runtime
    # the context phase alone: the prefill chunk (with token 1's logits), no decode chunks
    plan = _plan(point, 1 if point.metric == "prefill_ms" else None, runtime)
    summary = emulate(_model(point.arch), plan, _config(runtime)).summary()
    if point.metric == "prefill_ms":
        return 1e3 * point.prompt_tokens / summary["prefill_tokens_per_s"]
    return float(summary[point.metric])


def predict_prefill_gpu_rate(eff: GpuEfficiency, point: EndToEnd = CONTEXT_POINT) -> float:
    """Prompt tokens/s of the context point's kernels alone under ``eff`` (for fitting)."""
    from orin_emu.pricing import PassKernels

    runtime = get_runtime(point.runtime)
    cfg, plan = _config(runtime), _plan(point, 1, runtime)
    kernels = PassKernels(_model(point.arch), plan, runtime, cfg.precision, cfg.nf4_kernel)
    mode = cfg.profile.mode(MODE)
    gpu_s = sum(
        float(KernelTable(kernels(p)).times_s(cfg.profile, mode, mode.gpu_max_mhz, eff=eff).sum())
        for p in plan.chunks[0].passes
    )
    return point.prompt_tokens / gpu_s


def _mlc_ids() -> list[str]:
    return [i for i, p in POINTS.items() if p.runtime == RUNTIME]


def fit_runtime() -> dict:
    """Least-squares fit of FITTED to the decode points; the runtime_fit.json content."""
    from scipy.optimize import least_squares

    ids = _mlc_ids()
    target = np.array([measured(i) for i in ids], dtype=np.float64)

    def residual(x: np.ndarray) -> np.ndarray:
        params = dict(zip(FITTED, map(float, x), strict=True))
        pred = np.array([predict_point(i, params) for i in ids])
        return pred / target - 1.0

    sol = least_squares(residual, x0=np.array([2600.0, 100.0]), bounds=BOUNDS,
                        x_scale=[1000.0, 100.0], diff_step=1e-3)  # fmt: skip
    params = {k: round(float(v), 4) for k, v in zip(FITTED, sol.x, strict=True)}
    errors = residual(np.array(list(params.values())))
    return {
        "about": "Runtime parameters fitted by orin_emu.runtime_fit to the end-to-end decode "
        "points of orin-calibration.json only; every other runtime number is an assumption "
        "written in orin_emu/runtime.py.",
        "runtimes": {
            RUNTIME: {
                "params": params,
                "fitted_to": ids,
                "setting": {
                    "profile": PROFILE,
                    "power_mode": MODE,
                    "precision": PRECISION,
                    "prompt_tokens": MLC_SHORT["prompt_tokens"],
                    "new_tokens": MLC_SHORT["new_tokens"],
                },
                "error_pct": {
                    i: round(100.0 * float(e), 3) for i, e in zip(ids, errors, strict=True)
                },
                "fitted_at": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            }
        },
    }


def write_runtime_fit(path: Path = FIT_PATH) -> dict:
    """Refit and write atomically; the runtime registry reads it at next import."""
    data = fit_runtime()
    atomic_write(path, json.dumps(data, indent=2) + "\n")
    return data


def decode_predictors() -> dict[str, Predictor]:
    """The end-to-end points' predictors with the fitted parameters (for the report)."""
    return {pid: partial(predict_point, pid) for pid in POINTS}
