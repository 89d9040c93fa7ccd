"""``edgenav export``: a variant's LAM as segment ONNX graphs + manifest.json (orin_emu format)."""

from __future__ import annotations

import argparse
from pathlib import Path

from edgenav.model.variant_table import VARIANTS  # torch-free, so --help stays light

SCALES = ("nano", "openvla-7b")  # edgenav.model.export.SCALES, kept here so --help stays light


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a variant as segment graphs for the emulator")
    p.add_argument("--variant", required=True, help=", ".join(VARIANTS))
    p.add_argument(
        "--scale",
        choices=SCALES,
        default="nano",
        help="nano: real weights (runs in onnxruntime); openvla-7b: weightless",
    )
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--merge-lora", action="store_true", help="fold LoRA into the base weights")
    p.add_argument("--checkpoint", help="safetensors weights of the float LAM (nano only)")
    p.add_argument(
        "--calib-episodes",
        type=Path,
        help="ObjectNav episodes file: calibrate "
        "GPTQ/INT8 on frames along expert paths (default: random env-shaped frames)",
    )
    p.add_argument("--calib-steps", type=int, default=32, help="calibration observations")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from edgenav.errors import EdgeNavError
    from edgenav.model.variant_table import get_variant
    from edgenav.paths import output_folder

    variant = get_variant(args.variant)
    if args.merge_lora and variant.adapters != "lora":
        raise EdgeNavError(f"--merge-lora: variant {variant.name!r} has no LoRA adapters")
    output_folder(args.out)  # before torch is imported: a bad --out costs nothing
    from edgenav.model.export import export_variant

    manifest = export_variant(
        variant.name,
        args.scale,
        args.out,
        merge=args.merge_lora,
        checkpoint=args.checkpoint,
        calib=_calibration(args) if args.calib_episodes else None,
    )
    files = sorted(manifest.parent.glob("*.onnx"))
    size = sum(f.stat().st_size for f in files) / 2**20
    print(f"{manifest}: {len(files)} graphs, {size:.1f} MiB ({variant.name}, {args.scale})")
    return 0


def _calibration(args: argparse.Namespace):
    """Expert-path frames from the episodes file, as (pixels, ids) batches for the nano LAM."""
    from edgenav.env.episodes import EpisodeDataset
    from edgenav.env.gym_env import ObjectNavEnv
    from edgenav.errors import EdgeNavError
    from edgenav.model.agent import expert_observations
    from edgenav.model.lam import build_lam
    from edgenav.model.variants import calibration_batches

    if args.scale != "nano" or args.calib_steps < 1:
        raise EdgeNavError("--calib-episodes needs --scale nano and --calib-steps >= 1")
    observations, _ = expert_observations(ObjectNavEnv(EpisodeDataset(args.calib_episodes)),
                                          args.calib_steps)  # fmt: skip
    return calibration_batches(build_lam(args.scale), observations=observations)
