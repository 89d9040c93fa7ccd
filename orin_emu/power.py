"""Module power from activity, and a lumped RC thermal model with a DVFS governor.

Power model (parameters in the profile's [power] table, fitted ones in gpu_efficiency.json):
  P = static + gpu_idle
      + gpu_busy * gpu_active_w_per_sm * sm_online * (f / f_top) * v^2   (clock tree, SM issue)
      + sum_dtype FLOPs/s * pJ/FLOP * v^2 + DRAM bytes/s * pJ/byte
      + busy CPU cores * cpu_core_active_w * (f_cpu / f_cpu_top) * v_cpu^2
with v = V/Vmax linear in f from v_min_frac at the lowest clock to 1 at the top (assumption:
DVFS voltage tables are not published; dynamic energy per operation ~ C V^2).

Thermal model: C dT/dt = P - (T - ambient) / R, integrated exactly over each interval of
constant power; every dvfs_interval_ms the governor steps the GPU clock one ladder step down
above trip_c and one step up below release_c (hysteresis), never above the clock cap.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from orin_emu.errors import EmuError
from orin_emu.profile import PowerMode, Profile


def _voltage_frac(f: float, f_lo: float, f_hi: float, v_min: float) -> float:
    if f_hi <= f_lo:
        return 1.0
    x = min(max((f - f_lo) / (f_hi - f_lo), 0.0), 1.0)
    return v_min + (1.0 - v_min) * x


def gpu_voltage_frac(profile: Profile, clock_mhz: float) -> float:
    """V/Vmax of the GPU rail at a clock, across the device's DVFS ladder."""
    ladder = profile.gpu_clock_ladder_mhz
    return _voltage_frac(clock_mhz, ladder[0], ladder[-1], profile.power.v_min_frac)


def cpu_core_power_w(profile: Profile, cpu_mhz: float) -> float:
    """One busy A78AE core at a clock (cpu_core_active_w is at the device's top CPU clock)."""
    f_hi = profile.cpu_max_mhz
    v = _voltage_frac(cpu_mhz, profile.cpu_min_mhz, f_hi, profile.power.v_min_frac)
    return profile.power.cpu_core_active_w * (cpu_mhz / f_hi) * v * v


@dataclass(frozen=True)
class Activity:
    """What the module is doing, averaged over an interval."""

    gpu_busy: float = 0.0  # fraction of the interval a kernel is resident
    flops_per_s: Mapping[str, float] = field(default_factory=dict)  # by pipe: fp16 | int8 | fp32
    dram_bytes_per_s: float = 0.0  # GPU and CPU traffic together (unified memory)
    cpu_cores_busy: float = 0.0  # busy cores, may be fractional


def gpu_rail_power_w(profile: Profile, mode: PowerMode, clock_mhz: float, act: Activity) -> float:
    """GPU idle + clock-tree + math power (the part a GPU rail sensor sees)."""
    pw = profile.power
    v2 = gpu_voltage_frac(profile, clock_mhz) ** 2
    f_rel = clock_mhz / profile.gpu_clock_ladder_mhz[-1]
    pj = {"fp16": pw.pj_per_flop_fp16, "int8": pw.pj_per_flop_int8, "fp32": pw.pj_per_flop_fp32}
    unknown = set(act.flops_per_s) - set(pj)
    if unknown:
        raise EmuError(f"activity: unknown FLOP pipe {sorted(unknown)}; allowed: {', '.join(pj)}")
    math_w = sum(rate * pj[d] for d, rate in act.flops_per_s.items()) * 1e-12 * v2
    active_w = act.gpu_busy * pw.gpu_active_w_per_sm * mode.sm_online * f_rel * v2
    return pw.gpu_idle_w + active_w + math_w


def cpu_rail_power_w(profile: Profile, mode: PowerMode, act: Activity) -> float:
    busy = min(act.cpu_cores_busy, mode.cpu_cores_online)
    return busy * cpu_core_power_w(profile, mode.cpu_max_mhz)


def module_power_w(profile: Profile, mode: PowerMode, clock_mhz: float, act: Activity) -> float:
    """Total module power for an activity at a GPU clock (CPU at the mode's cap)."""
    dram_w = act.dram_bytes_per_s * profile.power.pj_per_dram_byte * 1e-12
    return (
        profile.power.static_w
        + gpu_rail_power_w(profile, mode, clock_mhz, act)
        + cpu_rail_power_w(profile, mode, act)
        + dram_w
    )


class ThermalModel:
    """Junction temperature and the GPU clock the DVFS governor allows; cheap and deterministic."""

    def __init__(
        self,
        profile: Profile,
        mode: PowerMode,
        *,
        ambient_c: float | None = None,
        cooling: str | None = None,
        clock_cap: float = 1.0,
        enabled: bool = True,
    ):
        th = profile.thermal
        self.ambient_c = th.ambient_c if ambient_c is None else float(ambient_c)
        if not -40.0 <= self.ambient_c <= 85.0:
            raise EmuError(f"ambient_c {self.ambient_c} out of range; allowed: -40 to 85")
        self.cooling = th.default_cooling if cooling is None else cooling
        if self.cooling not in th.r_c_per_w:
            allowed = ", ".join(th.r_c_per_w)
            raise EmuError(
                f"unknown cooling '{self.cooling}' for {profile.name}; allowed: {allowed}"
            )
        if not 0.0 < clock_cap <= 1.0:
            raise EmuError(f"clock_cap {clock_cap} out of range; allowed: (0, 1]")
        self.params = th
        self.enabled = enabled
        self.ladder = mode.gpu_clock_steps_mhz
        cap_mhz = clock_cap * mode.gpu_max_mhz * (1 + 1e-9)
        self.cap_level = max((i for i, f in enumerate(self.ladder) if f <= cap_mhz), default=0)
        self.level = self.cap_level
        self.r = th.r_c_per_w[self.cooling]
        self.tau_s = self.r * th.c_j_per_c
        self.interval_s = th.dvfs_interval_ms * 1e-3
        self.temp_c = self.ambient_c
        self.time_s = 0.0
        self.shutdown = False  # junction reached shutdown_c: the device would power off
        self._since_tick = 0.0

    @property
    def clock_mhz(self) -> float:
        return self.ladder[self.level]

    @property
    def throttled(self) -> bool:
        return self.level < self.cap_level

    def steady_state_c(self, power_w: float) -> float:
        return self.ambient_c + power_w * self.r

    def step(self, dt_s: float, power_w: float) -> None:
        """Advance dt_s seconds at constant module power, letting the governor act on its ticks."""
        if not (dt_s >= 0.0 and math.isfinite(dt_s)) or not math.isfinite(power_w):
            raise EmuError(f"thermal step: need finite dt_s >= 0 and power, got {dt_s}, {power_w}")
        self.time_s += dt_s
        if not self.enabled:
            self._advance(dt_s, power_w)
            return
        while dt_s > 0.0:
            h = min(dt_s, self.interval_s - self._since_tick)
            self._advance(h, power_w)
            dt_s -= h
            self._since_tick += h
            if self._since_tick >= self.interval_s * (1 - 1e-9):
                self._since_tick = 0.0
                self._govern()

    def _advance(self, h: float, power_w: float) -> None:
        target = self.ambient_c + power_w * self.r
        self.temp_c = target + (self.temp_c - target) * math.exp(-h / self.tau_s)

    def _govern(self) -> None:
        th = self.params
        if self.temp_c >= th.shutdown_c:
            self.shutdown, self.level = True, 0
        elif self.temp_c > th.trip_c and self.level > 0:
            self.level -= 1
        elif self.temp_c < th.release_c and self.level < self.cap_level:
            self.level += 1
