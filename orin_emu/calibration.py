"""Calibration: fit the hardware model to orin-calibration.json, and predict every point back.

Two halves:
* ``fit()`` recomputes orin_emu/data/gpu_efficiency.json from the calibration set alone
  (``python -m orin_emu.calibration fit``; a test checks the stored file equals the refit).
  Fitting never reads a fitted value: it solves each one from the measured point and the
  profile's sourced or assumed numbers.
* ``predictors()`` maps each calibration id to a predictor returning the value in that point's
  unit: this module's microbenchmark and power points (``HARDWARE_POINTS``) and the emulator's
  end-to-end decode points (``orin_emu.runtime_fit.decode_predictors``), listed explicitly, not
  registered by importing a module. ``calibration_report()`` lists measured, predicted and error.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import replace
from functools import cache
from pathlib import Path
from typing import Any

from orin_emu.atomic import atomic_write
from orin_emu.errors import EmuError
from orin_emu.hardware import (
    EFFICIENCY_PATH,
    LAUNCH_CLASSES,
    GpuEfficiency,
    KernelTable,
    default_efficiency,
)
from orin_emu.ir import Kernel
from orin_emu.power import (
    Activity,
    ThermalModel,
    cpu_rail_power_w,
    gpu_rail_power_w,
    gpu_voltage_frac,
    module_power_w,
)
from orin_emu.profile import Profile, clear_caches, load_profile

CALIBRATION_PATH = Path(__file__).resolve().parent / "data" / "orin-calibration.json"
Predictor = Callable[[], float]

# Shapes of the microbenchmarks (the calibration file names them only in words).
GEMM_SIZE = 8192  # assumption: "large square" BF16 GEMM taken as 8192^3
READ_BYTES = 2 * 1024**3  # "2 GB buffer"
GEMV_N = 8192  # assumption: "streaming kernel" taken as a batch-1 FP16 GEMV over a 8192^2 weight
NX_SOAK_S = 45 * 60.0  # "45-minute soak"
NX_SOAK_CPU_THREADS = 8


@cache
def calibration_points() -> dict[str, dict[str, Any]]:
    """Every point of orin-calibration.json by id (microbenchmarks, end_to_end, power)."""
    data = json.loads(CALIBRATION_PATH.read_text())
    return {
        p["id"]: p for section in ("microbenchmarks", "end_to_end", "power") for p in data[section]
    }


def split_id(point_id: str) -> tuple[str, str]:
    """("nx16-soak", "power_w") for "nx16-soak.power_w"; ids themselves may contain dots."""
    if point_id in calibration_points():
        return point_id, ""
    base, _, key = point_id.rpartition(".")
    return (base, key) if base else (point_id, "")


def measured(point_id: str) -> float | tuple[float, float]:
    """Measured value of a point; "id.key" selects one field of a dict-valued point."""
    base, key = split_id(point_id)
    points = calibration_points()
    if base not in points:
        raise EmuError(f"unknown calibration point '{base}'; allowed: {', '.join(points)}")
    p = points[base]
    if "value_range" in p:
        return tuple(p["value_range"])
    value = p["value"]
    if isinstance(value, dict):
        if key not in value:
            raise EmuError(
                f"calibration point '{base}': unknown field '{key}'; allowed: {', '.join(value)}"
            )
        return float(value[key])
    return float(value)


def error_pct(meas: float | tuple[float, float], pred: float) -> float:
    """Signed relative error; for a range, 0 inside it, else distance to the nearest end."""
    if isinstance(meas, tuple):
        lo, hi = meas
        ref = lo if pred < lo else hi if pred > hi else pred
        return 100.0 * (pred - ref) / ref
    return 100.0 * (pred - meas) / meas


def predictors() -> dict[str, Predictor]:
    """Every point with a predictor: the hardware points, then the end-to-end decode points."""
    from orin_emu.runtime_fit import decode_predictors  # it imports this module (``measured``)

    return {**HARDWARE_POINTS, **decode_predictors()}


def calibration_report(
    ids: list[str] | None = None, points: dict[str, Predictor] | None = None
) -> list[dict[str, Any]]:
    """One row per point (``points``: default ``predictors()``): id, measured, predicted,
    error_pct, unit."""
    points = predictors() if points is None else points
    rows = []
    for pid in ids or list(points):
        if pid not in points:
            raise EmuError(f"no predictor for '{pid}'; allowed: {', '.join(points)}")
        meas, pred = measured(pid), float(points[pid]())
        base, key = split_id(pid)
        unit = calibration_points()[base].get("unit", key)
        rows.append(
            {
                "id": pid,
                "measured": meas,
                "predicted": pred,
                "error_pct": error_pct(meas, pred),
                "unit": unit,
            }
        )
    return rows


# --- microbenchmark kernels ------------------------------------------------------------------


def gemm_kernel(m: int, n: int, k: int, dtype_bytes: float = 2.0, name: str = "gemm") -> Kernel:
    """A plain GEMM reading A and B once and writing C (what a cuBLAS bench streams)."""
    weight = n * k * dtype_bytes
    return Kernel(
        name=name,
        kind="gemm",
        flops=2.0 * m * n * k,
        bytes_read=m * k * dtype_bytes + weight,
        bytes_written=m * n * dtype_bytes,
        weight_bytes=weight,
        gemm_mnk=(m, n, k),
        launch_class="gemm",
    )


def read_kernel(nbytes: float) -> Kernel:
    """The DRAM read bench: one FP32 add per 4-byte element, nothing written back."""
    return Kernel("dram-read", "reduce", nbytes / 4, nbytes, 0.0, 0.0, compute_dtype="fp32")


def fma_kernel(flops: float) -> Kernel:
    """The FP32 FMA bench: register-resident FMAs on CUDA cores, negligible memory traffic."""
    return Kernel("fp32-fma", "elementwise", flops, 0.0, 0.0, 0.0, compute_dtype="fp32")


def empty_kernel(launch_class: str) -> Kernel:
    return Kernel(
        f"empty-{launch_class}", launch_class, 0.0, 0.0, 0.0, 0.0, launch_class=launch_class
    )


def _time(kernel: Kernel, profile: Profile, mode_name: str, eff: GpuEfficiency | None = None):
    mode = profile.mode(mode_name)
    return float(KernelTable([kernel]).times_s(profile, mode, mode.gpu_max_mhz, eff=eff)[0])


def _agx64() -> tuple[Profile, str]:
    return load_profile("jetson-agx-orin-64gb"), "MAXN"


def predict_dram_read_gbs(eff: GpuEfficiency | None = None) -> float:
    return READ_BYTES / _time(read_kernel(READ_BYTES), *_agx64(), eff) / 1e9


def predict_gemm_tflops(eff: GpuEfficiency | None = None) -> float:
    k = gemm_kernel(GEMM_SIZE, GEMM_SIZE, GEMM_SIZE)
    return k.flops / _time(k, *_agx64(), eff) / 1e12


def predict_fma_tflops(eff: GpuEfficiency | None = None) -> float:
    k = fma_kernel(1e12)
    return k.flops / _time(k, *_agx64(), eff) / 1e12


def predict_launch_us(launch_class: str) -> float:
    return _time(empty_kernel(launch_class), *_agx64()) * 1e6


def predict_stream_eff(eff: GpuEfficiency | None = None) -> float:
    """Achieved / peak DRAM bandwidth of a batch-1 GEMV streaming its weight."""
    profile, mode = _agx64()
    k = gemm_kernel(1, GEMV_N, GEMV_N)
    gbs = (k.bytes_read + k.bytes_written) / _time(k, profile, mode, eff) / 1e9
    return gbs / profile.mode(mode).dram_bw_gbs


# --- power points ----------------------------------------------------------------------------


def gemm_activity(profile: Profile, mode_name: str, cpu_cores: float = 0.0, eff=None) -> Activity:
    """Continuous large FP16 GEMM (the stress loads) at the mode's top clock."""
    mode = profile.mode(mode_name)
    k = gemm_kernel(GEMM_SIZE, GEMM_SIZE, GEMM_SIZE)
    t = _time(k, profile, mode_name, eff)
    dram = KernelTable([k]).dram_bytes(profile, mode, eff)[0]
    return Activity(1.0, {"fp16": k.flops / t}, dram / t, cpu_cores)


def _agx32() -> tuple[Profile, str]:
    return load_profile("jetson-agx-orin-32gb"), "MAXN"


def predict_agx32_gpu_rail() -> float:
    profile, mode = _agx32()
    m = profile.mode(mode)
    return gpu_rail_power_w(profile, m, m.gpu_max_mhz, gemm_activity(profile, mode))


def predict_agx32_cpu_rail() -> float:
    profile, mode = _agx32()
    m = profile.mode(mode)
    return cpu_rail_power_w(profile, m, Activity(cpu_cores_busy=m.cpu_cores_online))


@cache
def nx16_soak() -> dict[str, float]:
    """45 minutes of 8 CPU threads + FP16 GEMM on the NX 16GB, fan, closed loop with DVFS."""
    profile = load_profile("jetson-orin-nx-16gb")
    mode = profile.mode("MAXN_SUPER")
    thermal = ThermalModel(profile, mode, cooling="fan")
    act = gemm_activity(profile, mode.name, NX_SOAK_CPU_THREADS)
    power, tj_max, min_clock = 0.0, thermal.temp_c, thermal.clock_mhz
    for _ in range(int(NX_SOAK_S)):
        power = module_power_w(profile, mode, thermal.clock_mhz, act)
        thermal.step(1.0, power)
        tj_max, min_clock = max(tj_max, thermal.temp_c), min(min_clock, thermal.clock_mhz)
    return {"power_w": power, "tj_max_c": tj_max, "min_clock_mhz": min_clock}


HARDWARE_POINTS: dict[str, Predictor] = {
    "dram-read-bw": predict_dram_read_gbs,
    "bf16-gemm": predict_gemm_tflops,
    "fp32-fma": predict_fma_tflops,
    "launch-gemm": lambda: predict_launch_us("gemm"),
    "launch-attn": lambda: predict_launch_us("attention"),
    "dram-eff": predict_stream_eff,
    "agx32-maxn-gpu-rail": predict_agx32_gpu_rail,
    "agx32-maxn-cpu-rail": predict_agx32_cpu_rail,
    "nx16-soak.power_w": lambda: nx16_soak()["power_w"],
    "nx16-soak.tj_max_c": lambda: nx16_soak()["tj_max_c"],
}


# --- fitting ---------------------------------------------------------------------------------

ASSUMED_GPU = {
    "gemv_m_max": (
        4,
        "assumption: GEMMs of up to 4 rows run as CUDA-core GEMVs (TensorRT-LLM's weight-only "
        "batched GEMV takes m < 5; cuBLAS/MLC GEMV at m = 1): FP32 FMAs, no tensor-core tiles",
    ),
    "tile_m_min": (16, "assumption: smallest tensor-core CTA tile height (mma m16n8k16)"),
    "tile_m_max": (128, "assumption: cuBLAS/CUTLASS Ampere default 128x128 CTA tile"),
    "tile_n": (128, "assumption: cuBLAS/CUTLASS Ampere default 128x128 CTA tile"),
    "overlap_p": (
        4.0,
        "assumption: compute and memory overlap imperfectly near the ridge point; "
        "smooth max (tc^4 + tm^4)^(1/4) is 19% above the hard roofline there",
    ),
    "l2_reuse_frac": (
        0.5,
        "assumption: a producer's output is still in L2 for the next kernel "
        "if it fits in half the L2 (the rest holds streaming weights)",
    ),
}


def _sig(x: float) -> float:
    return float(f"{x:.6g}")


def _entry(value: float, **why: str) -> dict[str, Any]:
    return {"value": _sig(value), **why}


def _solve(
    predict: Callable[[GpuEfficiency], float], target: float, make: Callable[[float], GpuEfficiency]
) -> float:
    """Efficiency x with predict(make(x)) == target; the prediction is ~proportional to x."""
    x = 1.0
    for _ in range(30):
        x *= target / predict(make(x))
    return x


def _with_compute(e: GpuEfficiency, i: int, x: float) -> GpuEfficiency:
    ce = list(e.compute_eff)
    ce[i] = x
    return replace(e, compute_eff=tuple(ce))


def _dram_eff(e: GpuEfficiency) -> GpuEfficiency:
    """Per DRAM class: matrix kernels reproduce the streaming-kernel efficiency, the rest
    (the read bench is a one-pass reduction) the read bench, each exactly."""

    def make(i: int) -> Callable[[float], GpuEfficiency]:
        return lambda x: replace(e, dram_eff=tuple(x if j == i else d for j, d in
                                                   enumerate(e.dram_eff)))  # fmt: skip

    stream = _solve(predict_stream_eff, measured("dram-eff"), make(0))
    read = _solve(predict_dram_read_gbs, measured("dram-read-bw"), make(1))
    return replace(e, dram_eff=(stream, read))


def _compute_eff(e: GpuEfficiency, i: int, predict: Callable, target: float) -> GpuEfficiency:
    return _with_compute(e, i, _solve(predict, target, lambda x: _with_compute(e, i, x)))


DRAM_HOW = {
    "stream": "matrix kernels (GEMM/GEMV, conv, attention: tiled, vectorised, many loads in "
    "flight) stream weights at the operator model's streaming-kernel efficiency, predicted "
    "on a batch-1 FP16 GEMV over a {n}^2 weight (shape assumed)",
    "default": "every other kernel (elementwise, norms, reductions: one pass, a load or two "
    "per thread) at the raw 2 GB read bench's efficiency; the two points disagree by 17%, "
    "and the split by kernel class is the one the calibration set can separate (no point "
    "varies transfer size at a fixed kernel kind)",
}
LAUNCH_HOW = (
    "{us} us at {mhz} MHz (AGX 64GB MAXN top clock) held in GPU cycles: the front end "
    "fetching and starting a grid and the previous grid draining run on the GPU clock"
)
MIXED_HOW = (
    "FP16 tensor-core GEMMs reading sub-16-bit weights dequantize them in the main loop; "
    "fitted on the GPU time of the prefill's kernels (the host enqueue overlaps it); "
    "NF4 fused and w8a16 kernels assumed to pay the same factor (not in the calibration set)"
)
FP16_HOW = (
    "midpoint {mid} TFLOPS on a {n}^3 GEMM (shape assumed); consistent with the operator "
    "model's measured 200 of a nominal 256 FP16 FMA/SM/clk = 0.78"
)


def fit_gpu() -> dict[str, dict[str, Any]]:
    """Efficiencies of the shared sm_87 model from the AGX 64GB microbenchmarks."""
    from orin_emu.runtime_fit import CONTEXT_POINT, predict_prefill_gpu_rate

    bf16_mid, fma_mid = sum(measured("bf16-gemm")) / 2, sum(measured("fp32-fma")) / 2
    profile, mode = _agx64()
    mhz = profile.mode(mode).gpu_max_mhz
    launch_us = (measured("launch-gemm"), measured("launch-attn"))
    launch_us = (*launch_us, launch_us[0])  # default: assumed at the GEMM latency
    e = GpuEfficiency(
        compute_eff=(1.0, 1.0, 1.0),
        dram_eff=(1.0, 1.0),
        launch_cycles=tuple(us * mhz for us in launch_us),
        mixed_input_eff=1.0,
        **{k: v for k, (v, _) in ASSUMED_GPU.items()},
    )
    for _ in range(4):  # each bench is dominated by one term; a few rounds make all consistent
        e = _dram_eff(e)
        e = _compute_eff(e, 0, predict_gemm_tflops, bf16_mid)
        e = _compute_eff(e, 2, predict_fma_tflops, fma_mid)
    context_rate = CONTEXT_POINT.prompt_tokens / (measured(CONTEXT_POINT.id) * 1e-3)
    mixed = _solve(predict_prefill_gpu_rate, context_rate,
                   lambda x: replace(e, mixed_input_eff=x))  # fmt: skip
    fp16, _, fp32 = e.compute_eff
    fitted = zip(LAUNCH_CLASSES[:2], ("launch-gemm", "launch-attn"), launch_us, e.launch_cycles,
                 strict=False)  # the third class, default, is assumed  # fmt: skip
    launch = {
        f"launch_cycles.{c}": _entry(cyc, fitted_to=pt, how=LAUNCH_HOW.format(us=us, mhz=mhz))
        for c, pt, us, cyc in fitted
    }
    out = {
        "compute_eff.fp16": _entry(
            fp16, fitted_to="bf16-gemm", how=FP16_HOW.format(mid=bf16_mid, n=GEMM_SIZE)
        ),
        "compute_eff.int8": _entry(
            fp16, assumption="not in the calibration set: taken at the FP16 GEMM efficiency"
        ),
        "compute_eff.fp32": _entry(fp32, fitted_to="fp32-fma", how=f"midpoint {fma_mid} TFLOPS"),
        "dram_eff.stream": _entry(
            e.dram_eff[0], fitted_to="dram-eff", how=DRAM_HOW["stream"].format(n=GEMV_N)
        ),
        "dram_eff.default": _entry(
            e.dram_eff[1], fitted_to="dram-read-bw", how=DRAM_HOW["default"]
        ),
        **launch,
        "launch_cycles.default": _entry(
            e.launch_cycles[2],
            assumption="assumption: non-GEMM kernels pay the GEMM launch latency (launch-gemm)",
        ),
        "mixed_input_eff": _entry(mixed, fitted_to=CONTEXT_POINT.id, how=MIXED_HOW),
    }
    out.update({k: _entry(v, assumption=why) for k, (v, why) in ASSUMED_GPU.items()})
    return dict(sorted(out.items()))


STRESS = (
    "a continuous {n}^3 FP16 GEMM at the predicted rate (assumption: the stress load is a "
    "tensor-core GEMM)"
)
POWER_HOW = {
    "agx32": "GPU rail 40.4 W = gpu_idle + SM activity + pJ/FLOP x FLOP/s of {stress}; top clock",
    "nx16": "module 29.0 W = static + GPU + 8 busy cores + DRAM + pJ/FLOP x FLOP/s of {stress}; "
    "{ratio:.2f}x the AGX fit: the AGX 'GPU rail' sensor likely also carries SoC load, and the "
    "calibration set cannot separate it",
}
CPU_CUBE = "assumption: P ~ f V^2 with V ~ f near the top: scaled by (f_max / 2201.6 MHz)^3"
ZERO_PJ = {"pj_per_flop_fp16": 0.0, "pj_per_flop_int8": 0.0, "pj_per_flop_fp32": 0.0}


def _pj_fit(measured_w: float, rest_w: float, act: Activity, v2: float) -> float:
    """pJ/FLOP at Vmax that closes measured = rest + pJ x v^2 x FLOP/s, ``v2`` the V^2 factor
    at the point's clock (a module whose top clock is below the silicon's runs below Vmax)."""
    return (measured_w - rest_w) / (act.flops_per_s["fp16"] * 1e-12 * v2)


def fit_power(eff: GpuEfficiency) -> dict[str, dict[str, Any]]:
    """Power and thermal values from the AGX 32GB rails and the NX 16GB soak."""
    agx, agx_mode = _agx32()
    m = agx.mode(agx_mode)
    cpu_w = measured("agx32-maxn-cpu-rail") / m.cpu_cores_online  # all cores busy at the top
    act = gemm_activity(agx, agx_mode, eff=eff)
    agx0 = replace(agx, power=replace(agx.power, **ZERO_PJ))
    rest = gpu_rail_power_w(agx0, m, m.gpu_max_mhz, act)
    pj_agx = _pj_fit(
        measured("agx32-maxn-gpu-rail"), rest, act, gpu_voltage_frac(agx, m.gpu_max_mhz) ** 2
    )

    nx = load_profile("jetson-orin-nx-16gb")
    nx_mode = nx.mode("MAXN_SUPER")
    cpu = {
        d: cpu_w * (p.cpu_max_mhz / agx.cpu_max_mhz) ** 3
        for d, p in (("nx16", nx), ("nano8", load_profile("jetson-orin-nano-8gb")))
    }
    nx0 = replace(nx, power=replace(nx.power, cpu_core_active_w=cpu["nx16"], **ZERO_PJ))
    act_nx = gemm_activity(nx, nx_mode.name, NX_SOAK_CPU_THREADS, eff=eff)
    soak_w = measured("nx16-soak.power_w")
    rest_nx = module_power_w(nx0, nx_mode, nx_mode.gpu_max_mhz, act_nx)
    pj_nx = _pj_fit(soak_w, rest_nx, act_nx, gpu_voltage_frac(nx, nx_mode.gpu_max_mhz) ** 2)
    stress = STRESS.format(n=GEMM_SIZE)
    out = {}
    for dev, pj, src in (
        ("agx32", pj_agx, "agx32-maxn-gpu-rail"),
        ("nx16", pj_nx, "nx16-soak.power_w"),
    ):
        how = POWER_HOW[dev].format(stress=stress, ratio=pj_nx / pj_agx)
        fp16 = f"{dev}.pj_per_flop_fp16"
        out[fp16] = _entry(pj, fitted_to=src, how=how)
        out[f"{dev}.pj_per_flop_int8"] = _entry(pj / 2, derived_from=fp16, how="assumption: / 2")
        out[f"{dev}.pj_per_flop_fp32"] = _entry(pj * 4, derived_from=fp16, how="assumption: x 4")
    out["agx32.cpu_core_active_w"] = _entry(
        cpu_w, fitted_to="agx32-maxn-cpu-rail", how="15.2 W / 8 busy cores at 2201.6 MHz"
    )
    for dev, w in cpu.items():
        out[f"{dev}.cpu_core_active_w"] = _entry(
            w, derived_from="agx32.cpu_core_active_w", how=CPU_CUBE
        )
    ambient = nx.thermal.ambient_c
    out["nx16.r_fan_c_per_w"] = _entry(
        (measured("nx16-soak.tj_max_c") - ambient) / soak_w,
        fitted_to="nx16-soak.tj_max_c",
        how=f"(92 C - {ambient} C ambient, assumed) / 29.0 W at steady state",
    )
    return dict(sorted(out.items()))


def fit() -> dict[str, Any]:
    """The full content of gpu_efficiency.json, recomputed from the calibration set."""
    gpu = fit_gpu()
    return {
        "about": "Fitted by `python -m orin_emu.calibration fit` to orin-calibration.json only; "
        "each value says the point it was fitted to, what it is derived from, or its assumption.",
        "gpu": gpu,
        "fitted": fit_power(GpuEfficiency.from_json(gpu)),
    }


def write_fit(path: Path = EFFICIENCY_PATH) -> dict[str, Any]:
    """Refit and write atomically (temp file + os.replace)."""
    data = fit()
    atomic_write(path, json.dumps(data, indent=2) + "\n")
    for clear in (clear_caches, default_efficiency.cache_clear, nx16_soak.cache_clear):
        clear()
    return data


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m orin_emu.calibration")
    parser.add_argument("command", choices=("fit", "report"))
    args = parser.parse_args(argv)
    if args.command == "fit":
        write_fit()
        print(f"wrote {EFFICIENCY_PATH}")
        return 0
    for row in calibration_report():
        print(
            f"{row['id']:24s} measured {row['measured']!s:>14} predicted {row['predicted']:10.4g} "
            f"error {row['error_pct']:+6.2f}%"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
