"""Kernel pricing: roofline behaviour, quantisation, L2 reuse, clocks, DRAM share and energy."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from orin_emu.calibration import gemm_kernel
from orin_emu.errors import EmuError
from orin_emu.hardware import KernelTable, default_efficiency
from orin_emu.ir import Kernel, TensorUse
from orin_emu.profile import load_profile

AGX = load_profile("jetson-agx-orin-64gb")
MAXN = AGX.mode("MAXN")


def times(kernels, clock=1300.0, share=1.0, profile=AGX, mode=MAXN):
    return KernelTable(kernels).times_s(profile, mode, clock, share)


def launch_s(clock=1300.0, launch_class=0):
    return default_efficiency().launch_cycles[launch_class] / (clock * 1e6)


def test_gemv_is_memory_bound_and_scales_with_bytes():
    t1, t2 = times([gemm_kernel(1, 4096, 4096), gemm_kernel(1, 4096, 8192)])
    launch = launch_s()
    assert (t2 - launch) / (t1 - launch) == pytest.approx(2.0, rel=0.01)
    # achieved bandwidth is the fitted DRAM efficiency of the peak, not the tensor roofline
    k = gemm_kernel(1, 8192, 8192)
    gbs = (k.bytes_read + k.bytes_written) / times([k])[0] / 1e9
    assert gbs == pytest.approx(MAXN.dram_bw_gbs * default_efficiency().dram_eff[0], rel=0.02)


def test_large_gemm_is_compute_bound_and_scales_with_flops():
    t1, t2 = times([gemm_kernel(4096, 4096, 4096), gemm_kernel(4096, 4096, 8192)])
    assert t2 / t1 == pytest.approx(2.0, rel=0.01)
    tflops = 2 * 4096**3 / t1 / 1e12
    assert 30 < tflops < 42.7


def test_lower_clock_slows_compute_bound_not_memory_bound():
    big, gemv = gemm_kernel(4096, 4096, 4096), gemm_kernel(1, 8192, 8192)
    fast, slow = times([big, gemv], 1300.0), times([big, gemv], 650.0)
    assert slow[0] / fast[0] == pytest.approx(2.0, rel=0.02)
    assert slow[1] / fast[1] == pytest.approx(1.0, rel=0.02)


def test_dram_share_half_doubles_memory_bound_time():
    k = gemm_kernel(1, 8192, 8192)
    launch = launch_s()
    full, half = times([k], share=1.0)[0], times([k], share=0.5)[0]
    assert (half - launch) / (full - launch) == pytest.approx(2.0, rel=0.01)
    with pytest.raises(EmuError, match="dram_share"):
        times([k], share=0.0)


def compute_s(kernels, clock=1300.0, mode=MAXN):
    return KernelTable(kernels).components_s(AGX, mode, clock)[1]


def test_wave_quantisation_over_sms():
    # 17 output tiles on 16 SMs need two waves: as long as 32 tiles
    k17, k32 = gemm_kernel(128, 17 * 128, 8192), gemm_kernel(128, 32 * 128, 8192)
    c17, c32 = compute_s([k17, k32])
    assert c17 == pytest.approx(c32)
    c16 = compute_s([gemm_kernel(128, 16 * 128, 8192)])[0]
    assert c16 == pytest.approx(c32 / 2)
    # on 6 SMs (15W) the 17 tiles take 3 waves: 3 / 2 of the MAXN cycles
    c17_15w = compute_s([k17], 1300.0, AGX.mode("15W"))[0]
    assert c17_15w == pytest.approx(1.5 * c17)


def test_tile_quantisation_skinny_gemm_is_slower_per_flop():
    small, square = gemm_kernel(20, 8192, 8192), gemm_kernel(2048, 8192, 8192)
    ts, tq = times([small, square])
    assert small.flops / ts < 0.2 * square.flops / tq


def test_launch_latency_by_class_and_views_are_free():
    ks = [
        Kernel(f"k{c}", "gemm" if c == "gemm" else c, 0, 0, 0, 0, launch_class=c)
        for c in ("gemm", "attention", "default")
    ]
    ks.append(Kernel("v", "view", 0, 0, 0, 0))
    np.testing.assert_allclose(times(ks), [5e-6, 20e-6, 5e-6, 0.0])


def _act(name: str, nbytes: int) -> TensorUse:
    return TensorUse(name, (nbytes // 2,), "float16", nbytes)


def test_l2_reuse_for_small_producer_consumer_activations():
    nbytes = 1 << 20  # 1 MiB fits in half of a 4 MiB L2
    producer = Kernel("p", "elementwise", 0, nbytes, nbytes, 0, outputs=(_act("a", nbytes),))
    consumer = Kernel("c", "elementwise", 0, nbytes, nbytes, 0, inputs=(_act("a", nbytes),))
    stranger = Kernel("s", "elementwise", 0, nbytes, nbytes, 0, inputs=(_act("b", nbytes),))
    t_reuse = times([producer, consumer])[1]
    t_cold = times([producer, stranger])[1]
    assert t_reuse < 0.95 * t_cold
    big = 16 << 20  # does not fit: no reuse
    p2 = Kernel("p", "elementwise", 0, big, big, 0, outputs=(_act("a", big),))
    c2 = Kernel("c", "elementwise", 0, big, big, 0, inputs=(_act("a", big),))
    s2 = Kernel("s", "elementwise", 0, big, big, 0, inputs=(_act("b", big),))
    assert times([p2, c2])[1] == pytest.approx(times([p2, s2])[1])


def test_unknown_dtype_or_launch_class_is_an_error():
    with pytest.raises(EmuError, match="kernel 'x'.*compute_dtype 'fp8'"):
        KernelTable([Kernel("x", "gemm", 1, 1, 1, 0, compute_dtype="fp8")])
    with pytest.raises(EmuError, match="launch_class"):
        KernelTable([Kernel("x", "gemm", 1, 1, 1, 0, launch_class="huge")])


def test_energy_scales_with_flops_and_voltage():
    k = gemm_kernel(4096, 4096, 4096)
    table = KernelTable([k, gemm_kernel(4096, 4096, 8192)])
    t = table.times_s(AGX, MAXN, 1300.0)
    e = table.energy_j(AGX, MAXN, 1300.0, t)
    assert e[1] / e[0] == pytest.approx(2.0, rel=0.02)
    t_low = table.times_s(AGX, MAXN, 612.0)
    e_low = table.energy_j(AGX, MAXN, 612.0, t_low)
    assert e_low[0] < 0.7 * e[0]  # same work at lower voltage costs less energy
    assert table.total_flops == pytest.approx(k.flops * 3)


@settings(max_examples=40, deadline=None)
@given(
    m=st.integers(1, 4096),
    n=st.integers(1, 8192),
    k=st.integers(1, 8192),
    f_lo=st.floats(306, 1299),
)
def test_time_is_positive_and_never_faster_at_lower_clock(m, n, k, f_lo):
    table = KernelTable([gemm_kernel(m, n, k)])
    hi, lo = table.times_s(AGX, MAXN, 1300.0)[0], table.times_s(AGX, MAXN, f_lo)[0]
    assert 0 < hi <= lo * (1 + 1e-12)


@settings(max_examples=40, deadline=None)
@given(nbytes=st.floats(1e3, 1e10), scale=st.floats(1.1, 10))
def test_more_bytes_never_faster(nbytes, scale):
    ks = [
        Kernel("a", "elementwise", 0, nbytes, 0, 0),
        Kernel("b", "elementwise", 0, nbytes * scale, 0, 0),
    ]
    ta, tb = times(ks)
    assert ta < tb


# --- issue 10: clock-scaled launch, CUDA-core GEMV, mixed-input GEMMs, DRAM by kernel class ---
W15 = AGX.mode("15W")


def w4_gemm(m: int, n: int = 8192, k: int = 8192) -> Kernel:
    """A GEMM reading 4-bit weights (0.5 B each + one FP16 scale per 128), FP16 math."""
    weight = n * k / 2 + 2 * n * k / 128
    return Kernel("w4", "gemm", 2.0 * m * n * k, weight + 2 * m * k, 2 * m * n, weight,
                  gemm_mnk=(m, n, k), launch_class="gemm")  # fmt: skip


def test_launch_latency_is_gpu_cycles_so_it_grows_at_15w_clocks():
    empty = Kernel("e", "gemm", 0, 0, 0, 0, launch_class="gemm")
    maxn, low = times([empty]), times([empty], W15.gpu_max_mhz, mode=W15)
    assert maxn[0] == pytest.approx(5e-6)  # the fitted 5 us at the MAXN clock
    assert low[0] / maxn[0] == pytest.approx(MAXN.gpu_max_mhz / W15.gpu_max_mhz)


def test_batch1_gemv_stays_memory_bound_at_low_clocks():
    """GEMVs run on CUDA cores (no 1-of-16-rows tensor tiles): on the 15W mode's 6 SMs at its
    408 MHz top clock a 4-bit GEMV is still DRAM-bound, an FP16 one even at 306 MHz."""
    _, compute, memory = KernelTable([w4_gemm(1)]).components_s(AGX, W15, W15.gpu_max_mhz)
    assert compute[0] < memory[0]
    _, compute, memory = KernelTable([gemm_kernel(1, 8192, 8192)]).components_s(AGX, W15, 306.0)
    assert compute[0] < 0.5 * memory[0]


def test_mixed_input_gemm_pays_the_fitted_factor_on_compute_only():
    eff = default_efficiency()
    assert 0.5 < eff.mixed_input_eff < 1.0
    fp16, w4 = gemm_kernel(512, 4096, 4096), w4_gemm(512, 4096, 4096)
    c_fp16 = KernelTable([fp16]).components_s(AGX, MAXN, 1300.0)[1][0]
    c_w4 = KernelTable([w4]).components_s(AGX, MAXN, 1300.0)[1][0]
    assert c_w4 == pytest.approx(c_fp16 / eff.mixed_input_eff)
    # one token: a CUDA-core GEMV, no tensor-core tiles and no mixed-input factor
    g_fp16, g_w4 = (KernelTable([k]).components_s(AGX, MAXN, 1300.0)[1][0]
                    for k in (gemm_kernel(1, 4096, 4096), w4_gemm(1, 4096, 4096)))  # fmt: skip
    assert g_w4 == pytest.approx(g_fp16)
    # an activation x activation product (no weight bytes) is a plain FP16 GEMM
    act = Kernel("qk", "gemm", fp16.flops, 4 * 512 * 4096, 2 * 512 * 4096, 0.0,
                 gemm_mnk=(512, 4096, 4096), launch_class="gemm")  # fmt: skip
    assert KernelTable([act]).components_s(AGX, MAXN, 1300.0)[1][0] == pytest.approx(c_fp16)


def test_dram_efficiency_by_kernel_class():
    """Matrix kernels stream at the fitted streaming efficiency, others at the read bench's."""
    nbytes = 1 << 30
    stream = Kernel("s", "attention", 0, nbytes, 0, 0)
    plain = Kernel("p", "elementwise", 0, nbytes, 0, 0)
    memory = KernelTable([stream, plain]).components_s(AGX, MAXN, 1300.0)[2]
    stream_eff, default_eff = default_efficiency().dram_eff
    assert memory[1] / memory[0] == pytest.approx(stream_eff / default_eff)
    assert stream_eff > default_eff
    # a decode's weight streaming (here one 4 GB 4-bit GEMV) reaches the streaming fraction
    k = w4_gemm(1, 8192, 1 << 20)
    gbs = (k.bytes_read + k.bytes_written) / times([k])[0] / 1e9
    assert gbs / MAXN.dram_bw_gbs > 0.86
