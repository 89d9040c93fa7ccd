"""``edgenav export``: a variant's LAM as segment ONNX graphs + manifest.json (orin_emu format)."""

from __future__ import annotations

import argparse
from pathlib import Path

SCALES = ("nano", "openvla-7b")  # edgenav.model.export.SCALES, kept here so --help stays light


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a variant as segment graphs for the emulator")
    p.add_argument("--variant", required=True, help="fp16, deer-vla, int8-ptq, gptq-4bit, "
                   "static-qlora, edgenav-qe or only-dee")  # fmt: skip
    p.add_argument(
        "--scale",
        choices=SCALES,
        default="nano",
        help="nano: real weights (runs in onnxruntime); openvla-7b: weightless",
    )
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--merge-lora", action="store_true", help="fold LoRA into the base weights")
    p.add_argument("--checkpoint", help="safetensors weights of the float LAM (nano only)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from edgenav.errors import EdgeNavError
    from edgenav.model.export import export_variant
    from edgenav.model.variants import get_variant

    variant = get_variant(args.variant)
    if args.merge_lora and variant.adapters != "lora":
        raise EdgeNavError(f"--merge-lora: variant {variant.name!r} has no LoRA adapters")
    manifest = export_variant(
        variant.name, args.scale, args.out, merge=args.merge_lora, checkpoint=args.checkpoint
    )
    files = sorted(manifest.parent.glob("*.onnx"))
    size = sum(f.stat().st_size for f in files) / 2**20
    print(f"{manifest}: {len(files)} graphs, {size:.1f} MiB ({variant.name}, {args.scale})")
    return 0
