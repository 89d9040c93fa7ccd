"""Pricing a variant's own steps on an emulated Jetson: exports, depth traces, compute floors.

Each cell's steps are priced on two architectures: the target (``openvla-7b``: OpenVLA-7B with
the LAM's map tower and 3 prompt tokens, exported weightless) and the ``nano`` LAM that really
navigated (exported with its trained weights). A step that left at exit head k leaves the 7B
model at the same layer (exits after 6/12/18 in both); full depth (24 in the nano) is full depth
(32) in the 7B. Exports are cached under ``$EDGENAV_CACHE/profile`` by what decides their
graphs (architecture, weight format, adapters and their rank, the trained weights for nano,
and the exporter's code), built into a temp folder and renamed into place, so a killed export
is never found half-written.

The compute floor is what no schedule can beat on the mode: FLOPs per step / the dense peak of
the variant's math (FP16 tensor cores, INT8 for w8a8), and all weight bytes / DRAM bandwidth.
"""

from __future__ import annotations

import hashlib
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from edgenav.model.variant_table import get_variant
from edgenav.paths import cache_root
from edgenav.profile.spec import NANO, EmuSpec, EmuUnit, EvalSpec, digest
from orin_emu.atomic import atomic_dir

ROOT = Path(__file__).resolve().parents[1]
EXPORT_CODE = (
    "model/export.py",
    "model/lam.py",
    "model/exits.py",
    "export/segments.py",
    "quant/onnx_ops.py",
    "arch/llama.py",
    "arch/vit.py",
    "arch/vla.py",
)


def export_code_hash() -> str:
    h = hashlib.sha256()
    for rel in EXPORT_CODE:
        h.update((ROOT / rel).read_bytes())
    return h.hexdigest()[:16]


def export_dir(emu: EmuSpec, spec: EvalSpec, lora_r: int) -> Path:
    """Where the export that prices ``spec`` on ``emu.arch`` lives in the cache."""
    v = get_variant(spec.variant)
    what = {
        "arch": emu.arch,
        "weights": v.weights,
        "adapters": v.adapters,
        "code": export_code_hash(),
        "lora_r": lora_r if v.adapters == "lora" else None,
        "weights_of": spec.checkpoint_id if emu.arch == NANO else None,
    }
    return cache_root() / "profile" / f"{emu.arch}-{v.weights}-{v.adapters}-{digest(what)}"


def export_key(emu: EmuSpec, spec: EvalSpec) -> str:
    """The unit name of the export ``spec`` needs on ``emu.arch`` (its cache folder's name)."""
    from edgenav.model.trained import TrainedLAM

    return "export-" + export_dir(emu, spec, TrainedLAM.open(spec.checkpoint).lora_r).name


def prepare_export(emu: EmuSpec, spec: EvalSpec) -> Path:
    """The cached export's folder, exported now if it is not there yet (torch: only then)."""
    from edgenav.model.trained import TrainedLAM

    trained = TrainedLAM.open(spec.checkpoint)
    out = export_dir(emu, spec, trained.lora_r)
    if (out / "manifest.json").is_file():
        return out
    from edgenav.model.export import export_variant
    from edgenav.profile.navigate import model_of, one_thread

    with atomic_dir(out, "manifest.json") as tmp, one_thread():
        if emu.arch == NANO:
            lam = model_of(spec.checkpoint, spec.variant)
            export_variant(spec.variant, NANO, tmp, lam=lam)
        else:
            export_variant(spec.variant, emu.arch, tmp, lora_r=trained.lora_r)
    return out


def sim_config(emu: EmuSpec, seed: int):
    from orin_emu.profile import load_profile
    from orin_emu.sim import SimConfig

    return SimConfig(
        profile=load_profile(emu.profile),
        power_mode=emu.power_mode,
        runtime=emu.runtime,
        nf4_kernel=emu.nf4_kernel,
        cpu_load=emu.cpu_load,
        ambient_c=emu.ambient_c,
        cooling=emu.cooling,
        clock_cap=emu.clock_cap,
        seed=seed,
        ignore_memory=True,  # a study prices every cell; its memory.fits says which would load
    )


def active_exits(spec: EvalSpec, trained_exits: tuple[int, ...]) -> tuple[int, ...]:
    """Exit heads a step of ``spec`` runs on its way down (none for full-depth variants)."""
    if get_variant(spec.variant).exits == "none":
        return ()
    return tuple(spec.exits) if spec.exits is not None else tuple(trained_exits)


def to_arch_depth(layers: np.ndarray, lam_depth: int, arch_depth: int) -> np.ndarray:
    """Exit layers of the navigating LAM -> the priced architecture's (full depth -> full)."""
    return np.where(layers >= lam_depth, arch_depth, layers).astype(np.int64)


def run_emu_unit(unit: EmuUnit, layers: np.ndarray, meta: dict) -> dict:
    """Emulate the seed's depth trace; per-step latency/energy/FLOPs and the run's summary."""
    from orin_emu.segments import SegmentedModel
    from orin_emu.sim import run_workload
    from orin_emu.workload import WorkloadOptions

    model = SegmentedModel.load(prepare_export(unit.emu, unit.eval))
    depth = to_arch_depth(np.asarray(layers), meta["num_layers"], model.manifest.num_layers)
    exits = active_exits(unit.eval, tuple(meta["exit_layers"]))
    cfg = sim_config(unit.emu, unit.seed)
    with tempfile.TemporaryDirectory() as tmp:
        trace = Path(tmp) / "depth.txt"
        trace.write_text("".join(f"{d}\n" for d in depth))
        opts = WorkloadOptions(
            steps=len(depth), exit_layers=exits, depth_trace=str(trace), seed=unit.seed
        )
        result = run_workload(model, "nav-step", opts, cfg)
    s = result.summary()
    steps = pd.DataFrame(
        {
            "latency_ms": result.latency_s * 1e3,
            "energy_mj": result.metrics.energy.values * 1e3,
            "gflops": result.metrics.flops.values / 1e9,
        }
    )
    summary = {
        k: s[k]
        for k in (
            "peak_memory_gb",
            "achieved_tflops",
            "energy_mj_per_step",
            "memory",
            "timeline",
            "cpu_load_measured",
            "thermal_shutdown",
        )
    }
    summary["floor"] = compute_floor(cfg, unit.eval, result)
    summary["power_mode"] = cfg.mode.name
    return {"steps": steps, "summary": summary}


def compute_floor(cfg, spec: EvalSpec, result) -> dict:
    """FLOPs / dense peak and weight bytes / DRAM bandwidth on ``cfg``'s mode (ms)."""
    from orin_emu.formats import get_format

    mode = cfg.mode
    dtype = "int8" if get_format(get_variant(spec.variant).weights).int8_activations else "fp16"
    peak = cfg.profile.flops_per_sm_per_clock[dtype] * mode.sm_online * mode.gpu_max_mhz * 1e6
    flops = result.metrics.flops.values
    flops_full, flops_mean = float(flops.max()), float(flops.mean())
    weights = float(result.memory.weights_bytes)
    out = {
        "math": dtype,
        "peak_tflops": peak / 1e12,
        "dram_gbs": mode.dram_bw_gbs,
        "gflops_full_step": flops_full / 1e9,
        "gflops_mean_step": flops_mean / 1e9,
        "compute_ms_full": flops_full / peak * 1e3,
        "compute_ms_mean": flops_mean / peak * 1e3,
        "weights_gb": weights / 1e9,
        "bytes_ms_full": weights / (mode.dram_bw_gbs * 1e9) * 1e3,
    }
    out["floor_ms_full"] = max(out["compute_ms_full"], out["bytes_ms_full"])
    return out
