"""Fit the runtime-side parameters that no microbenchmark pins to the end-to-end decode points.

The microbenchmarks (orin-calibration.json) fix the GPU model: DRAM and tensor throughput, the
GPU-side launch latency. What they leave open is the runtime's own overhead in MLC's batch-1
decode loop: the GPU idle between dependent kernels beyond the launch latency (``gpu_gap_us``)
and the host work per generated token (``token_us``: sampling, stop check, the sync). These two
are fitted, by least squares on the relative error, to the three AGX Orin MAXN decode rates
(Llama-3.2-1B, Llama-3.2-3B, TinyLlama-1.1B; MLC, 4-bit weights, FP16 math, batch 1) predicted
by the ``llm-decode`` workload on the ``mlc`` runtime at ``w4a16``. Nothing else is tuned to them.

The three models' weightless segment graphs ship in ``data/decode_graphs`` (orin_emu reads only
ONNX; ``edgenav calibrate --refresh-graphs`` re-exports them from the architecture configs).
"""

from __future__ import annotations

import json
from dataclasses import replace
from datetime import UTC, datetime
from functools import cache, partial
from pathlib import Path

import numpy as np

from orin_emu.atomic import atomic_write
from orin_emu.calibration import Predictor, measured
from orin_emu.profile import load_profile
from orin_emu.runtime import FIT_FILE, get_runtime

DATA = Path(__file__).resolve().parent / "data"
GRAPHS_DIR = DATA / "decode_graphs"
FIT_PATH = DATA / FIT_FILE
DECODE_POINTS = {  # calibration id -> architecture whose graphs predict it
    "llama-3.2-1b-w4a16-decode": "llama-3.2-1b",
    "llama-3.2-3b-w4a16-decode": "llama-3.2-3b",
    "tinyllama-1.1b-w4a16-decode": "tinyllama-1.1b",
}
PROFILE, MODE, RUNTIME, PRECISION = "jetson-agx-orin-64gb", "MAXN", "mlc", "w4a16"
PROMPT_TOKENS = 16  # assumption: "short prompt" of the published chart, not stated exactly
NEW_TOKENS = 128  # assumption: the chart's generation length, not stated exactly
FITTED = ("gpu_gap_us", "token_us")
BOUNDS = ((0.0, 0.0), (50.0, 5000.0))  # lower, upper per FITTED: non-negative, physical


@cache
def _model(arch: str):
    from orin_emu.segments import SegmentedModel

    return SegmentedModel.load(GRAPHS_DIR / arch)


def predict_decode_tps(arch: str, params: dict[str, float] | None = None) -> float:
    """Decode tokens/s of ``arch`` in the calibration setting (fitted params unless given)."""
    from orin_emu.sim import SimConfig, run_workload
    from orin_emu.workload import WorkloadOptions

    runtime = replace(get_runtime(RUNTIME, fitted=False), **params) if params else RUNTIME
    cfg = SimConfig(profile=load_profile(PROFILE), power_mode=MODE, runtime=runtime,
                    precision=PRECISION, jitter=0.0)  # fmt: skip
    opts = WorkloadOptions(steps=1, prompt_tokens=PROMPT_TOKENS, new_tokens=NEW_TOKENS)
    return float(
        run_workload(_model(arch), "llm-decode", opts, cfg).summary()["decode_tokens_per_s"]
    )


def fit_runtime() -> dict:
    """Least-squares fit of FITTED to the decode points; the runtime_fit.json content."""
    from scipy.optimize import least_squares

    ids = list(DECODE_POINTS)
    target = np.array([measured(i) for i in ids], dtype=np.float64)

    def residual(x: np.ndarray) -> np.ndarray:
        params = dict(zip(FITTED, map(float, x), strict=True))
        pred = np.array([predict_decode_tps(DECODE_POINTS[i], params) for i in ids])
        return pred / target - 1.0

    sol = least_squares(residual, x0=np.array([2.0, 100.0]), bounds=BOUNDS, x_scale=[1.0, 100.0],
                        diff_step=1e-3)  # fmt: skip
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
                    "prompt_tokens": PROMPT_TOKENS,
                    "new_tokens": NEW_TOKENS,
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
    """The decode points' predictors with the fitted parameters (for the calibration report)."""
    return {pid: partial(predict_decode_tps, arch) for pid, arch in DECODE_POINTS.items()}
