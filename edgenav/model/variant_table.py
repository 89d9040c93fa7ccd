"""The seven variants as data (see ``edgenav.model.variants`` for building them): no torch,
so the CLI and the emulator path can list and validate variants cheaply.

``Variant.weights`` names the stored weight format of the decoder linears in orin_emu's format
registry (``gptq4`` is the alias of ``w4a16``); ``Variant.precision`` is that format's name, and
``Variant.precision_map`` says which parts are stored how: the one definition that both
``edgenav export`` (each segment's manifest precision) and ``edgenav emulate --variant`` use.
"""

from __future__ import annotations

from dataclasses import dataclass

from edgenav.errors import EdgeNavError
from orin_emu.formats import get_format
from orin_emu.precision_map import PrecisionMap

DECODER_LINEARS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
LORA = {"r": 64, "alpha": 16, "targets": ("q_proj", "v_proj")}  # the paper's adapters
DEE_TAU = 0.75  # nats: the paper's calibrated threshold (recalibrate per trained model)
STATIC_BUDGET = 0.6  # DeeR-VLA compute budget: mean decoder layers per step / depth
# Exit heads every variant's LAM carries: after layers 6/12/18 (the paper's exits); a variant
# with an exit policy may leave there.
EXIT_LAYERS: tuple[int, ...] = (6, 12, 18)


@dataclass(frozen=True)
class Variant:
    name: str
    weights: str  # a variants.WEIGHTS entry: how decoder linears are stored
    adapters: str  # "full" (every weight trained), "lora" (frozen base + LoRA), "none"
    exits: str  # exit policy name

    @property
    def precision(self) -> str:
        """The stored format orin_emu prices (``weights`` resolved in its format registry)."""
        return get_format(self.weights).name

    @property
    def precision_map(self) -> PrecisionMap:
        """Decoder linears in ``precision``; vision towers, projectors, embeddings and the
        heads FP16 (bitsandbytes' QLoRA recipe and GPTQ/INT8 PTQ keep them high-precision)."""
        return PrecisionMap.quantized(self.precision)

    @property
    def exit_layers(self) -> tuple[int, ...]:
        """Exits a step may leave at: none without an exit policy (its export carries the heads
        but a full-depth variant never runs them)."""
        return EXIT_LAYERS if self.exits != "none" else ()


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("fp16", "fp16", "full", "none"),
        Variant("deer-vla", "w8a8", "full", "static"),
        Variant("int8-ptq", "w8a8", "full", "none"),
        Variant("gptq-4bit", "gptq4", "none", "none"),
        Variant("static-qlora", "nf4", "lora", "none"),
        Variant("edgenav-qe", "nf4", "lora", "dee"),
        Variant("only-dee", "fp16", "full", "dee"),
    )
}


def get_variant(name: str) -> Variant:
    if name not in VARIANTS:
        raise EdgeNavError(f"unknown variant {name!r}; valid: {', '.join(VARIANTS)}")
    return VARIANTS[name]
