"""Profiles: every built-in loads, numbers match orin.md, and bad files give one-line errors."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from orin_emu.errors import EmuError
from orin_emu.profile import PROFILES_DIR, list_profiles, load_profile

AGX64 = (PROFILES_DIR / "jetson-agx-orin-64gb.toml").resolve()  # messages name the source file
BUILTIN = [
    "jetson-agx-orin-32gb",
    "jetson-agx-orin-64gb",
    "jetson-orin-nano-8gb",
    "jetson-orin-nx-16gb",
]


def test_list_profiles_is_the_profiles_folder():
    """Every TOML in the repo's profiles/ folder is a built-in (the package reaches it by a link),
    so a new module is one file there."""
    top = Path(__file__).resolve().parents[2] / "profiles"
    assert list_profiles() == sorted(p.stem for p in top.glob("*.toml"))
    assert set(BUILTIN) <= set(list_profiles())


@pytest.mark.parametrize("name", BUILTIN)
def test_every_profile_loads_and_every_number_has_a_source(name):
    p = load_profile(name)
    assert p.name == name
    assert p.mode().name == p.default_power_mode
    for mode in p.power_modes.values():
        assert mode.sm_online == 2 * mode.tpc_online <= p.sm_count
        assert mode.gpu_clock_steps_mhz[-1] == mode.gpu_max_mhz
        assert list(mode.gpu_clock_steps_mhz) == sorted(mode.gpu_clock_steps_mhz)
        assert mode.cpu_cores_online <= p.cpu_cores
    # every numeric entry went through the {value|fitted, source} form
    assert all(s.strip() for s in p.sources.values())
    assert len(p.sources) >= 30 + 6 * len(p.power_modes)


def test_agx64_matches_orin_md():
    p = load_profile("jetson-agx-orin-64gb")
    maxn = p.mode("MAXN")
    assert (maxn.sm_online, maxn.gpu_max_mhz) == (16, 1300)
    assert maxn.dram_bw_gbs == pytest.approx(204.7, abs=0.05)  # 3199 MHz x 2 x 256 / 8
    assert p.mode("15W").dram_bw_gbs == pytest.approx(136.5, abs=0.05)
    fp16_tflops = p.flops_per_sm_per_clock["fp16"] * maxn.sm_online * maxn.gpu_max_mhz * 1e6 / 1e12
    assert fp16_tflops == pytest.approx(42.7, rel=0.01)
    int8_tops = p.flops_per_sm_per_clock["int8"] * 16 * 1.3e9 / 1e12
    assert int8_tops == pytest.approx(171 / 2, rel=0.01)  # dense = sparse / 2
    fp32 = p.flops_per_sm_per_clock["fp32"] * 16 * 1.3e9 / 1e12
    assert fp32 == pytest.approx(5.3, rel=0.01)
    assert p.l2_bytes == 4 * 2**20 and p.dram_gb == 64 and p.cpu_cores == 12
    assert [m.cpu_cores_online for m in p.power_modes.values()] == [12, 12, 8, 4]
    assert list(p.power_modes) == ["MAXN", "50W", "30W", "15W"]


@pytest.mark.parametrize(("mode", "sparse_tops"), [("50W", 109), ("30W", 41)])
def test_agx64_mode_int8_matches_published_sparse_tops(mode, sparse_tops):
    p = load_profile("jetson-agx-orin-64gb")
    m = p.mode(mode)
    tops = 2 * p.flops_per_sm_per_clock["int8"] * m.sm_online * m.gpu_max_mhz * 1e6 / 1e12
    assert tops == pytest.approx(sparse_tops, rel=0.05)


def test_small_modules_match_orin_md():
    nx, nano, agx32 = (
        load_profile(f"jetson-{n}") for n in ("orin-nx-16gb", "orin-nano-8gb", "agx-orin-32gb")
    )
    assert nx.mode("MAXN_SUPER").gpu_max_mhz == 1173
    assert nx.mode("MAXN_SUPER").dram_bw_gbs == pytest.approx(102.4, abs=0.1)
    assert set(nx.power_modes) == {"10W", "15W", "25W", "MAXN", "40W", "MAXN_SUPER"}
    assert nano.mode("15W").dram_bw_gbs == pytest.approx(68.3, abs=0.1)
    assert nano.mode("MAXN_SUPER").gpu_max_mhz == 1020
    assert set(nano.power_modes) == {"7W", "15W", "25W", "MAXN_SUPER"}
    assert agx32.mode("MAXN").sm_online == 14 and agx32.mode("MAXN").gpu_max_mhz == 930
    assert nx.l2_bytes == nano.l2_bytes == 2 * 2**20


def test_unknown_power_mode_lists_allowed():
    with pytest.raises(EmuError) as e:
        load_profile("jetson-agx-orin-64gb").mode("25W")
    msg = str(e.value)
    assert "25W" in msg and "MAXN, 50W, 30W, 15W" in msg and str(AGX64) in msg


def test_unknown_profile_name_lists_allowed():
    with pytest.raises(EmuError, match="jetson-orin-nx-16gb"):
        load_profile("jetson-xavier")


def test_user_profile_path_loads(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(AGX64.read_text().replace('name = "jetson-agx-orin-64gb"', 'name = "mine"'))
    assert load_profile(str(path)).name == "mine"


BASE = AGX64.read_text()
CORES = 'cores = { value = 12, source = "orin.md modules table: 12x Cortex-A78AE" }'
L2 = 'l2_bytes = { value = 4194304, source = "orin.md modules table: GPU L2 4 MB" }'
# case -> (text replaced, replacement, key the error must name, what it must say)
CASES = {
    "unknown key": ("sm_count =", "sm_cnt =", "gpu.sm_cnt", "allowed"),
    "unknown top table": ("[gpu]\n", "[gpus]\n[gpu]\n", "gpus", "allowed"),
    "missing field": ("dram_bus_bits", "# dram_bus_bits", "memory.dram_bus_bits", "missing"),
    "missing source": (CORES, "cores = { value = 12 }", "cpu.cores.source", "missing"),
    "wrong type": (
        "sm_count = { value = 16",
        'sm_count = { value = "16"',
        "gpu.sm_count",
        "integer",
    ),
    "plain number": (L2, "l2_bytes = 4194304", "gpu.l2_bytes", "inline table"),
    "out of range": (
        "ambient_c = { value = 25.0",
        "ambient_c = { value = 250.0",
        "thermal.ambient_c",
        "-40 to 85",
    ),
    "mode out of range": (
        "tpc_online = { value = 8",
        "tpc_online = { value = 9",
        "power_modes.MAXN.tpc_online",
        "allowed",
    ),
    "ladder not ascending": ("[306, 408,", "[408, 306,", "gpu.clock_ladder_mhz", "ascending"),
    "unknown default mode": ('mode = "MAXN"', 'mode = "MAX"', "default_power_mode", "MAXN, 50W"),
    "bad cooling": (
        'cooling = "fan"',
        'cooling = "water"',
        "thermal.default_cooling",
        "fan, passive",
    ),
    "bad TOML": (L2, L2[:40], "", "malformed TOML"),
    "unknown fitted key": (
        '"agx32.pj_per_flop_fp16"',
        '"agx99.pj"',
        "power.pj_per_flop_fp16.fitted",
        "allowed",
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_profile_gives_one_line_error_naming_file_and_key(case, tmp_path: Path):
    old, new, key, what = CASES[case]
    assert old in BASE
    path = tmp_path / "bad.toml"
    path.write_text(BASE.replace(old, new, 1))
    with pytest.raises(EmuError) as e:
        load_profile(str(path))
    msg = str(e.value)
    assert "\n" not in msg
    assert str(path) in msg
    assert not key or f"'{key}'" in msg
    assert what in msg


@settings(max_examples=25, deadline=None)
@given(ambient=st.floats(-100, 200, allow_nan=False))
def test_ambient_loads_iff_in_range(ambient, tmp_path_factory):
    path = tmp_path_factory.mktemp("p") / "amb.toml"
    old = "ambient_c = { value = 25.0"
    path.write_text(BASE.replace(old, f"ambient_c = {{ value = {ambient!r}", 1))
    if -40 <= ambient <= 85:
        assert load_profile(str(path)).thermal.ambient_c == ambient
    else:
        with pytest.raises(EmuError, match="thermal.ambient_c"):
            load_profile(str(path))


# What the public nvpmodel files cap, per profile and mode (nvpmodel.md, from
# LineageOS/android_device_nvidia_concord nvpmodel/*.conf): (TPCs online, GPU max MHz, EMC max
# MHz, CPU cores online, CPU max MHz); None where the file says "no cap" (-1, or EMC 0), which
# the profiles fill with the SKU maximum (orin.md). AGX 64GB: the P3701-0000 devkit-module file
# (no P3701-0005 file exists); NX 16GB 40W/MAXN_SUPER: the NX 8GB Super file (no P3767-0000
# Super file in the repo), whose 6 online cores are the NX 8GB's, so its core count is not held.
NVPMODEL = {
    "jetson-agx-orin-64gb": {
        "MAXN": (8, None, None, 12, None),
        "50W": (8, 816, None, 12, 1497.6),
        "30W": (4, 612, None, 8, 1728),
        "15W": (3, 408, 2133, 4, 1113.6),
    },
    "jetson-agx-orin-32gb": {
        "MAXN": (7, None, None, 8, None),
        "40W": (7, 816, None, 8, 1497.6),
        "30W": (4, 612, None, 8, 1728),
        "15W": (3, 408, 2133, 4, 1113.6),
    },
    "jetson-orin-nx-16gb": {
        "MAXN": (4, None, None, 8, None),
        "10W": (2, 612, 2133, 4, 1190.4),
        "15W": (2, 612, None, 4, 1651.2),
        "25W": (4, 408, None, 8, 1497.6),
        "40W": (4, 1173, None, None, 1984),
        "MAXN_SUPER": (4, None, None, None, None),
    },
    "jetson-orin-nano-8gb": {
        "7W": (2, 408, 2133, 4, 960),  # nvpmodel_p3767_0003.conf (the Super file has no 7W)
        "15W": (4, 612, 2133, 6, 1497.6),  # nvpmodel_p3767_0003_super.conf from here on
        "25W": (4, 918, 3199, 6, 1344),
        "MAXN_SUPER": (4, None, None, 6, None),
    },
}


@pytest.mark.parametrize("name", sorted(NVPMODEL))
def test_every_mode_is_the_nvpmodel_file(name):
    """Each mode's TPCs, GPU clock, EMC cap and CPU cores/clock are the nvpmodel file's (old
    profiles: NX 10W and Nano 7W missing, Nano CPU clocks assumed, NX 40W GPU 1020 assumed)."""
    p = load_profile(name)
    assert set(p.power_modes) == set(NVPMODEL[name])
    for mode, caps in NVPMODEL[name].items():
        m = p.mode(mode)
        have = (m.tpc_online, m.gpu_max_mhz, m.emc_max_mhz, m.cpu_cores_online, m.cpu_max_mhz)
        for key, want, got in zip(("tpc", "gpu", "emc", "cores", "cpu"), caps, have, strict=True):
            assert want is None or got == want, (mode, key)
        sources = [p.sources[f"power_modes.{mode}.{k}"] for k in ("tpc_online", "gpu_max_mhz")]
        assert all(s.startswith("nvpmodel.md: ") and "verify" not in s for s in sources)


@pytest.mark.parametrize(
    ("name", "low", "next_up"),
    [("jetson-orin-nx-16gb", "10W", "15W"), ("jetson-orin-nano-8gb", "7W", "15W")],
)
def test_new_low_power_modes_load_and_emulate(fake_model, name, low, next_up):
    """NX 10W and Nano 7W (new): they emulate, slower than the next mode up (fewer TPCs or a
    lower EMC cap) and within their budget."""
    from orin_emu.budgets import emulate_summary

    runs = {m: emulate_summary(fake_model(), profile=name, power_mode=m, steps=20, thermal=False)
            for m in (low, next_up)}  # fmt: skip
    assert runs[low]["fits"] and runs[low]["inputs"]["power_mode"] == low
    assert runs[low]["latency_ms"]["mean"] > runs[next_up]["latency_ms"]["mean"]
    assert runs[low]["power_w"]["budget"] == float(low[:-1])
