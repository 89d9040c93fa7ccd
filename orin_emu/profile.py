"""Hardware profiles: one Jetson module and its nvpmodel power modes, loaded from TOML.

CONTRACT (shared by the hardware, simulation and CLI code; keep these attribute names).
The loader and validation are implemented below by the hardware-model owner.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PowerMode:
    """One nvpmodel mode: what is online and how fast (all clocks are the mode's caps)."""

    name: str  # as nvpmodel names it: "MAXN", "50W", "30W", "15W", "25W", "40W", "MAXN_SUPER"
    sm_online: int
    tpc_online: int
    gpu_max_mhz: float
    gpu_clock_steps_mhz: tuple[float, ...]  # DVFS ladder, ascending, last == gpu_max_mhz
    emc_max_mhz: float
    dram_bw_gbs: float  # derived: emc_max_mhz * 2 * bus_width_bits / 8 / 1000
    cpu_cores_online: int
    cpu_max_mhz: float
    power_budget_w: float  # the mode's module power budget


@dataclass(frozen=True)
class Profile:
    """A Jetson module: fixed silicon facts plus its power modes."""

    name: str  # e.g. "jetson-agx-orin-64gb"
    path: str  # file it was loaded from (for error messages)
    sm_count: int
    cuda_cores_per_sm: int
    # Dense math throughput per SM per clock, in FLOPs (an FMA counts 2), keyed by compute dtype:
    # "fp16" (tensor cores, FP16/BF16), "int8" (tensor cores, dense), "fp32" (CUDA cores).
    flops_per_sm_per_clock: dict[str, float]
    l2_bytes: int
    dram_gb: float
    dram_bus_bits: int
    os_reserved_gb: float  # what the OS and other processes keep out of the unified DRAM
    cuda_reserved_gb: float  # CUDA context + runtime workspace
    cpu_cores: int
    power_modes: dict[str, PowerMode]
    default_power_mode: str
    thermal: ThermalParams
    power: PowerParams

    def mode(self, name: str | None = None) -> PowerMode:
        """The named power mode (default: the profile's default); unknown names are an EmuError."""
        raise NotImplementedError


@dataclass(frozen=True)
class ThermalParams:
    """Lumped RC thermal model and DVFS policy (trip points are assumptions: not published)."""

    ambient_c: float
    r_c_per_w: dict[str, float]  # junction-to-ambient resistance by cooling: "fan", "passive", ...
    default_cooling: str
    c_j_per_c: float  # lumped heat capacity
    trip_c: float  # DVFS steps the GPU clock down at this junction temperature
    release_c: float  # and back up below this (hysteresis)
    shutdown_c: float
    dvfs_interval_ms: float  # how often the governor acts


@dataclass(frozen=True)
class PowerParams:
    """Module power = static + GPU dynamic (per FLOP, per DRAM byte, scaled by V^2 f) + CPU."""

    static_w: float
    gpu_idle_w: float
    pj_per_flop_fp16: float
    pj_per_flop_int8: float
    pj_per_flop_fp32: float
    pj_per_dram_byte: float
    cpu_core_active_w: float  # one A78AE core busy at cpu_max_mhz of MAXN
