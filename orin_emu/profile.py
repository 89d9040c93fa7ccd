"""Hardware profiles: one Jetson module and its nvpmodel power modes, loaded from TOML.

CONTRACT (shared by the hardware, simulation and CLI code; keep these attribute names).
Every number in a profile file is an inline table ``{ value = X, source = "..." }`` (or
``{ fitted = "key", source = "..." }`` for a value fitted to the calibration set and stored in
``orin_emu/data/gpu_efficiency.json``), so each number in the emulator can be traced to a datasheet
line, a calibration point or a written assumption. The schema below is the single description of
what a file may contain; validation errors name the file, the key and what is allowed.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from orin_emu.errors import EmuError

# Built-in profiles: the repo's top-level profiles/ folder, reached as package data through the
# orin_emu/profiles link (a wheel holds the files themselves), so installs without the source
# tree have them too.
PROFILES_DIR = Path(__file__).resolve().parent / "profiles"
FITTED_PATH = Path(__file__).resolve().parent / "data" / "gpu_efficiency.json"
SM_PER_TPC = 2  # orin.md: 16 SM = 8 TPC
COMPUTE_DTYPES = ("fp16", "int8", "fp32")
AMBIENT_C = (-40.0, 85.0)  # the Orin modules' operating range (industrial grade: -40..85 C)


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

    def cap_level(self, clock_cap: float) -> int:
        """Ladder index of the highest step at or below clock_cap x gpu_max_mhz (a fixed
        throttle snaps down to the ladder; the lowest step when none is that low)."""
        limit = clock_cap * self.gpu_max_mhz * (1 + 1e-9)
        return max((i for i, f in enumerate(self.gpu_clock_steps_mhz) if f <= limit), default=0)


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
    # Added by the hardware model (after the contract fields):
    l2_bytes_per_sm_per_clock: float  # L2 bandwidth, for producer->consumer reuse
    gpu_clock_ladder_mhz: tuple[float, ...]  # the device's DVFS ladder, ascending
    sources: dict[str, str]  # dotted key -> source string, for reports

    def mode(self, name: str | None = None) -> PowerMode:
        """The named power mode (default: the profile's default); unknown names are an EmuError."""
        key = self.default_power_mode if name is None else name
        if key not in self.power_modes:
            raise EmuError(
                f"{self.path}: unknown power mode '{key}' for {self.name}; "
                f"allowed: {', '.join(self.power_modes)}"
            )
        return self.power_modes[key]

    @property
    def cpu_max_mhz(self) -> float:
        """Highest CPU cap over all modes (reference clock of cpu_core_active_w)."""
        return max(m.cpu_max_mhz for m in self.power_modes.values())

    @property
    def cpu_min_mhz(self) -> float:
        return min(m.cpu_max_mhz for m in self.power_modes.values())


@dataclass(frozen=True)
class ThermalParams:
    """Two-node RC thermal model (die on a heatsink) and DVFS policy (trip points: assumptions).

    r_c_per_w is the whole junction-to-ambient path, the number the nx16-soak fit gives; the
    heatsink-to-ambient part is r_c_per_w[cooling] - r_jh_c_per_w.
    """

    ambient_c: float
    r_c_per_w: dict[str, float]  # junction-to-ambient resistance by cooling: "fan", "passive", ...
    default_cooling: str
    c_j_per_c: float  # heat capacity of the heatsink/module node (the slow one)
    trip_c: float  # DVFS steps the GPU clock down at this junction temperature
    release_c: float  # and back up below this (hysteresis)
    shutdown_c: float
    dvfs_interval_ms: float  # how often the governor acts
    # Added by the thermal model:
    c_die_j_per_c: float  # heat capacity of the die + package node (the fast one)
    r_jh_c_per_w: float  # junction-to-heatsink resistance (die, TIMs, lid)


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
    # Added by the hardware model:
    gpu_active_w_per_sm: float  # clock tree + SM front end while a kernel runs (top V, f)
    v_min_frac: float  # DVFS voltage floor / top voltage (power.py: the V-f curve)
    gpu_v_floor_mhz: float  # the GPU rail sits at its floor up to this clock (then linear)


# ---------------------------------------------------------------------------------------------
# Schema: key -> (type, low, high). Types: "int", "float", "ladder", "str". Bounds inclusive.
Spec = tuple[str, float | None, float | None]
SCHEMA: dict[str, dict[str, Spec]] = {
    "": {"name": ("str", None, None), "default_power_mode": ("str", None, None)},
    "gpu": {
        "sm_count": ("int", 1, 256),
        "cuda_cores_per_sm": ("int", 1, 1024),
        "l2_bytes": ("int", 1, 1 << 30),
        "l2_bytes_per_sm_per_clock": ("float", 1, 4096),
        "clock_ladder_mhz": ("ladder", 1, 5000),
    },
    "gpu.flops_per_sm_per_clock": {d: ("float", 1, 1e6) for d in COMPUTE_DTYPES},
    "memory": {
        "dram_gb": ("float", 0.5, 4096),
        "dram_bus_bits": ("int", 16, 4096),
        "os_reserved_gb": ("float", 0, 4096),
        "cuda_reserved_gb": ("float", 0, 4096),
    },
    "cpu": {"cores": ("int", 1, 512)},
    "thermal": {
        "default_cooling": ("str", None, None),
        "ambient_c": ("float", *AMBIENT_C),
        "c_j_per_c": ("float", 0.1, 1e6),
        "trip_c": ("float", 20, 150),
        "release_c": ("float", 0, 150),
        "shutdown_c": ("float", 20, 200),
        "dvfs_interval_ms": ("float", 0.1, 1e5),
        "c_die_j_per_c": ("float", 0.01, 1e4),
        "r_jh_c_per_w": ("float", 0.001, 100),
    },
    "thermal.r_c_per_w": {},  # any cooling name -> ("float", ...), checked below
    "power": {
        "static_w": ("float", 0, 1000),
        "gpu_idle_w": ("float", 0, 1000),
        "gpu_active_w_per_sm": ("float", 0, 100),
        "pj_per_flop_fp16": ("float", 1e-3, 1e3),
        "pj_per_flop_int8": ("float", 1e-3, 1e3),
        "pj_per_flop_fp32": ("float", 1e-3, 1e3),
        "pj_per_dram_byte": ("float", 0, 1e4),
        "cpu_core_active_w": ("float", 0, 100),
        "v_min_frac": ("float", 0.1, 1.0),
        "gpu_v_floor_mhz": ("float", 1, 5000),
    },
    "power_modes.*": {
        "tpc_online": ("int", 1, 128),
        "gpu_max_mhz": ("float", 1, 5000),
        "emc_max_mhz": ("float", 1, 20000),
        "cpu_cores_online": ("int", 1, 512),
        "cpu_max_mhz": ("float", 1, 10000),
        "power_budget_w": ("float", 0.1, 1000),
    },
}
COOLING_SPEC: Spec = ("float", 0.01, 100)
TABLES = {"gpu", "memory", "cpu", "thermal", "power", "power_modes"}


class _Reader:
    """Reads one TOML file against SCHEMA; every problem is one EmuError naming file and key."""

    def __init__(self, path: Path, data: dict[str, Any]):
        self.path, self.data, self.sources = path, data, {}

    def fail(self, key: str, problem: str) -> EmuError:
        return EmuError(f"{self.path}: key '{key}': {problem}")

    def table(self, dotted: str) -> dict[str, Any]:
        node: Any = self.data
        for part in dotted.split(".") if dotted else []:
            if part not in node:
                raise self.fail(dotted, "missing table")
            node = node[part]
            if not isinstance(node, dict):
                raise self.fail(dotted, f"must be a table, got {type(node).__name__}")
        return node

    def check_keys(self, dotted: str, table: dict[str, Any], allowed: set[str]) -> None:
        for key in table:
            if key not in allowed:
                where = f"{dotted}.{key}" if dotted else key
                raise self.fail(where, f"unknown key; allowed: {', '.join(sorted(allowed))}")
        for key in sorted(allowed - set(table)):
            raise self.fail(f"{dotted}.{key}" if dotted else key, "missing")

    def value(self, dotted: str, key: str, spec: Spec) -> Any:
        where = f"{dotted}.{key}" if dotted else key
        entry = self.table(dotted)[key]
        kind, lo, hi = spec
        if kind == "str":
            if not isinstance(entry, str) or not entry:
                raise self.fail(where, "must be a non-empty string")
            return entry
        if not isinstance(entry, dict):
            raise self.fail(where, 'must be an inline table { value = ..., source = "..." }')
        form = {"value", "source"} if "fitted" not in entry else {"fitted", "source"}
        self.check_keys(where, entry, form)
        if not isinstance(entry["source"], str) or not entry["source"].strip():
            raise self.fail(f"{where}.source", "must be a non-empty string")
        self.sources[where] = entry["source"]
        raw = _fitted(self, where, entry["fitted"]) if "fitted" in entry else entry["value"]
        if kind == "ladder":
            return self.ladder(where, raw, lo, hi)
        return self.number(where, raw, kind, lo, hi)

    def number(self, where: str, raw: Any, kind: str, lo: float, hi: float) -> float:
        ok = isinstance(raw, int) if kind == "int" else isinstance(raw, int | float)
        if not ok or isinstance(raw, bool):
            want = "an integer" if kind == "int" else "a number"
            raise self.fail(where, f"must be {want}, got {type(raw).__name__} {raw!r}")
        if not lo <= raw <= hi:
            raise self.fail(where, f"value {raw} out of range; allowed: {lo:g} to {hi:g}")
        return raw if kind == "int" else float(raw)

    def ladder(self, where: str, raw: Any, lo: float, hi: float) -> tuple[float, ...]:
        if not isinstance(raw, list) or not raw:
            raise self.fail(where, "must be a non-empty list of clocks in MHz")
        steps = tuple(self.number(where, f, "float", lo, hi) for f in raw)
        if any(b <= a for a, b in zip(steps, steps[1:], strict=False)):
            raise self.fail(where, f"must be strictly ascending, got {list(steps)}")
        return steps

    def section(self, dotted: str, schema_key: str | None = None) -> dict[str, Any]:
        """Values of one table; its allowed keys are the schema's plus its child tables."""
        key = schema_key or dotted
        spec = SCHEMA[key]
        children = {k[len(key) + 1 :] for k in SCHEMA if k.startswith(key + ".")} if key else TABLES
        table = self.table(dotted)
        for name in table:
            if name not in spec and name not in children:
                where = f"{dotted}.{name}" if dotted else name
                allowed = ", ".join(sorted(set(spec) | children))
                raise self.fail(where, f"unknown key; allowed: {allowed}")
        for name in list(spec) + sorted(children):
            if name not in table:
                raise self.fail(f"{dotted}.{name}" if dotted else name, "missing")
        return {k: self.value(dotted, k, s) for k, s in spec.items()}


@cache
def _fitted_values() -> dict[str, Any]:
    """Values fitted to the calibration set (written by `python -m orin_emu.calibration fit`)."""
    return json.loads(FITTED_PATH.read_text())["fitted"]


def clear_caches() -> None:
    """Forget loaded profiles and fitted values (after a refit rewrote gpu_efficiency.json)."""
    _fitted_values.cache_clear()
    _load.cache_clear()


def _fitted(reader: _Reader, where: str, key: Any) -> Any:
    fitted = _fitted_values()
    if key not in fitted:
        allowed = ", ".join(fitted)
        raise reader.fail(f"{where}.fitted", f"unknown fitted value {key!r}; allowed: {allowed}")
    return fitted[key]["value"]


def _resolve(name_or_path: str | Path) -> Path:
    text = str(name_or_path)
    if text.endswith(".toml") or "/" in text:
        path = Path(text)
        if not path.is_file():
            raise EmuError(f"{path}: profile file not found")
        return path
    path = PROFILES_DIR / f"{text}.toml"
    if not path.is_file():
        allowed = ", ".join(list_profiles())
        raise EmuError(f"unknown profile '{text}'; allowed: {allowed} or a .toml path")
    return path


def list_profiles() -> list[str]:
    """Built-in profile names (file stems in the package's profiles folder)."""
    return sorted(p.stem for p in PROFILES_DIR.glob("*.toml"))


def load_profile(name_or_path: str | Path) -> Profile:
    """Load and validate a profile by built-in name or .toml path."""
    path = _resolve(name_or_path)
    return _load(str(path.resolve()), path.stat().st_mtime_ns)


@cache
def _load(path_str: str, _mtime: int) -> Profile:
    path = Path(path_str)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise EmuError(f"{path}: malformed TOML: {e}") from None
    except UnicodeDecodeError:
        raise EmuError(f"{path}: not a UTF-8 text file") from None
    r = _Reader(path, data)
    top = r.section("")
    gpu = r.section("gpu")
    flops = r.section("gpu.flops_per_sm_per_clock")
    mem, cpu = r.section("memory"), r.section("cpu")
    thermal_raw = r.section("thermal")
    power = PowerParams(**r.section("power"))
    thermal = ThermalParams(**thermal_raw, r_c_per_w=_cooling(r))
    _check_thermal(r, thermal)
    for key in ("os_reserved_gb", "cuda_reserved_gb"):
        if mem[key] >= mem["dram_gb"]:
            raise r.fail(f"memory.{key}", f"value {mem[key]} must be below dram_gb")
    modes = _modes(r, gpu, mem, cpu)
    if top["default_power_mode"] not in modes:
        allowed = ", ".join(modes)
        raise r.fail("default_power_mode", f"not a power mode; allowed: {allowed}")
    return Profile(
        name=top["name"],
        path=str(path),
        sm_count=gpu["sm_count"],
        cuda_cores_per_sm=gpu["cuda_cores_per_sm"],
        flops_per_sm_per_clock=flops,
        l2_bytes=gpu["l2_bytes"],
        dram_gb=mem["dram_gb"],
        dram_bus_bits=mem["dram_bus_bits"],
        os_reserved_gb=mem["os_reserved_gb"],
        cuda_reserved_gb=mem["cuda_reserved_gb"],
        cpu_cores=cpu["cores"],
        power_modes=modes,
        default_power_mode=top["default_power_mode"],
        thermal=thermal,
        power=power,
        l2_bytes_per_sm_per_clock=gpu["l2_bytes_per_sm_per_clock"],
        gpu_clock_ladder_mhz=gpu["clock_ladder_mhz"],
        sources=r.sources,
    )


def _cooling(r: _Reader) -> dict[str, float]:
    table = r.table("thermal.r_c_per_w")
    if not table:
        raise r.fail("thermal.r_c_per_w", "needs at least one cooling option (e.g. fan, passive)")
    return {k: r.value("thermal.r_c_per_w", k, COOLING_SPEC) for k in table}


def _check_thermal(r: _Reader, t: ThermalParams) -> None:
    if t.default_cooling not in t.r_c_per_w:
        allowed = ", ".join(t.r_c_per_w)
        raise r.fail("thermal.default_cooling", f"not a cooling option; allowed: {allowed}")
    if not t.release_c < t.trip_c < t.shutdown_c:
        got = f"{t.release_c}, {t.trip_c}, {t.shutdown_c}"
        raise r.fail("thermal.trip_c", f"need release_c < trip_c < shutdown_c, got {got}")
    lowest = min(t.r_c_per_w.items(), key=lambda kv: kv[1])
    if t.r_jh_c_per_w >= lowest[1]:
        raise r.fail(
            "thermal.r_jh_c_per_w",
            f"value {t.r_jh_c_per_w} must be below every junction-to-ambient resistance "
            f"(r_c_per_w.{lowest[0]} = {lowest[1]}): the heatsink-to-ambient part must be > 0",
        )


def _modes(r: _Reader, gpu: dict, mem: dict, cpu: dict) -> dict[str, PowerMode]:
    table = r.table("power_modes")
    if not table:
        raise r.fail("power_modes", "needs at least one power mode table")
    ladder = gpu["clock_ladder_mhz"]
    modes = {}
    for name in table:
        where = f"power_modes.{name}"
        m = r.section(where, "power_modes.*")
        limits = {
            "tpc_online": gpu["sm_count"] // SM_PER_TPC,
            "cpu_cores_online": cpu["cores"],
            "gpu_max_mhz": ladder[-1],
        }
        for key, hi in limits.items():
            if m[key] > hi:
                raise r.fail(f"{where}.{key}", f"value {m[key]} out of range; allowed: 1 to {hi:g}")
        steps = tuple(f for f in ladder if f < m["gpu_max_mhz"]) + (m["gpu_max_mhz"],)
        modes[name] = PowerMode(
            name=name,
            sm_online=m["tpc_online"] * SM_PER_TPC,
            gpu_clock_steps_mhz=steps,
            dram_bw_gbs=m["emc_max_mhz"] * 2 * mem["dram_bus_bits"] / 8 / 1000,
            **m,
        )
    return modes
