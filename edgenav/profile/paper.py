"""The seed paper's reported figures, printed beside the project's own numbers.

Source: the EdgeNav-QE paper as transcribed in the project's reference notes
(``shared/reference/paper-tables.md``): OpenVLA-7B on Habitat-Sim / Matterport3D ObjectNav,
"NVIDIA Jetson Orin AGX (32GB VRAM, 275 TOPS)", TensorRT, 1,000 validation episodes in unseen
environments. They are the paper's claims, unchecked; several are not physically consistent
(``explain`` says where, from the emulator's model). Copied here because a clone has no
``shared/`` folder.
"""

from __future__ import annotations

SOURCE = "EdgeNav-QE paper, Table 1 and sections 5-6 (shared/reference/paper-tables.md)"
PAPER_BOARD = "jetson-agx-orin-32gb"
PAPER_EPISODES = 1000

# variant -> (precision, latency ms, +-, memory GB, SR %, SPL, TFLOPS); only-dee: the ablation
TABLE1 = {
    "fp16": ("FP16", 450, 12, 16.2, 84.1, 0.65, 12.3),
    "deer-vla": ("INT8 + static early exit", 95, 6, 6.8, 81.0, 0.61, 19.2),
    "int8-ptq": ("INT8", 210, 10, 8.1, 79.2, 0.59, 14.7),
    "gptq-4bit": ("4-bit", 115, 7, 5.2, 78.6, 0.58, 18.5),
    "static-qlora": ("NF4", 120, 8, 5.4, 82.3, 0.63, 18.9),
    "edgenav-qe": ("NF4 + DEE", 78, 5, 5.4, 81.8, 0.62, 25.4),
    "only-dee": ("FP16 + DEE (ablation)", 285, None, 16.2, 83.2, 0.64, None),
}
TAU = {"low": (0.1, 118, 82.3, 0.0), "chosen": (0.75, 78, None, 0.45), "high": (0.8, 55, 70.0, 0.8)}
LORA_RANK = {
    16: (72, 5.4, 78.9, 0.58),
    32: (75, 5.4, 80.5, 0.60),
    64: (78, 5.4, 81.8, 0.62),
    128: (85, 5.5, 82.1, 0.63),
    256: (98, 5.7, 82.3, 0.63),
}  # r -> ms, GB, SR %, SPL
EXITS = {
    (6,): (95, 80.1, 0.35),
    (12,): (102, 81.5, 0.28),
    (6, 18): (88, 81.2, 0.40),
    (6, 12, 18): (78, 81.8, 0.45),
}  # layers -> ms, SR %, exit ratio
CROSS_DATASET = {
    "MP3D (training)": (78, 81.8),
    "Gibson": (82, 79.3),
    "Replica": (76, 80.7),
    "HM3D": (80, 78.9),
}  # dataset -> ms, SR % (EdgeNav-QE)
STRESS = {"cpu_load": 0.70, "kept_performance": 0.87, "latency_ms": 89}
BUDGET = {"memory_gb": 8.0, "latency_ms": 100.0}
CONSISTENCY = (
    "OpenVLA-7B in FP16 is ~15 GB of weights; the paper gives both 16.2 GB and 28 GB.",
    "A ~280-token prefill of the 6.7B decoder is ~3.8 TFLOP: at the AGX Orin 32GB's dense FP16 "
    "peak (~27 TFLOPS) a full-depth step takes >= ~140 ms, so the paper's 120 ms (static QLoRA, "
    "full depth), 78 ms and 55 ms lie below the compute floor.",
    "25.4 TFLOPS achieved exceeds what an FP16 GEMM sustains on the 32GB module (~79% of peak).",
)


def explain(variant: str, ours: dict) -> str:
    """Why our emulated number for ``variant`` differs from the paper's, from the model."""
    paper = TABLE1.get(variant)
    if paper is None:
        return ""
    ms, floor = ours["latency_ms"]["mean"], ours["floor"]
    notes = []
    if paper[1] < floor["compute_ms_mean"]:
        notes.append(
            f"the paper's {paper[1]} ms is below this variant's compute floor at its "
            f"mean depth ({floor['gflops_mean_step']:.0f} GFLOP / "
            f"{floor['peak_tflops']:.1f} TFLOPS peak = {floor['compute_ms_mean']:.0f} ms)"
        )
    if abs(ms - paper[1]) > 0.25 * paper[1]:
        bound = "compute" if floor["compute_ms_full"] >= floor["bytes_ms_full"] else "weight bytes"
        notes.append(
            f"a full-depth step is {bound}-bound here ({floor['compute_ms_full']:.0f} ms "
            f"of math at peak, {floor['bytes_ms_full']:.0f} ms to stream "
            f"{floor['weights_gb']:.1f} GB at {floor['dram_gbs']:.0f} GB/s)"
        )
    if paper[6] is not None and paper[6] > floor["peak_tflops"] * 0.8:
        notes.append(
            f"{paper[6]} TFLOPS is above ~80% of the {floor['peak_tflops']:.1f} TFLOPS "
            "dense peak, more than a real GEMM sustains"
        )
    if abs(ours["peak_memory_gb"] - paper[3]) > 0.25 * paper[3]:
        notes.append(
            f"memory is weights ({floor['weights_gb']:.1f} GB as stored) + activations "
            "+ CUDA/runtime reservations, as the emulator plans them"
        )
    return "; ".join(notes)
