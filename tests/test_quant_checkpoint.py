"""Quantized checkpoints round-trip through safetensors and rebuild the same model."""

import pytest
import torch
from test_quant_toys import ToyBlock, inputs, toy

from edgenav.errors import EdgeNavError
from edgenav.model.checkpoint import save_checkpoint
from edgenav.quant import (
    add_lora,
    calibrate,
    gptq_quantize_model,
    load_quantized,
    quantize_model_int8,
    quantize_model_nf4,
    quantized_weights,
    save_quantized,
)


def nf4_lora():
    model = add_lora(quantize_model_nf4(toy(), skip=("head",)), r=8, alpha=16)
    for name, p in model.named_parameters():
        if "lora_B" in name:
            torch.nn.init.normal_(p, std=0.05)
    return model


BUILDERS = {
    "nf4+lora": nf4_lora,
    "gptq4": lambda: gptq_quantize_model(toy(), [], group_size=128, method="rtn"),
    "w8a8": lambda: quantize_model_int8(toy(), calibrate(toy(), [inputs(2, 8, 128)])),
    "w8a8-dynamic": lambda: quantize_model_int8(toy(), None),
}


@pytest.mark.parametrize("kind", list(BUILDERS))
def test_round_trip(kind, tmp_path):
    model = BUILDERS[kind]()
    path = save_quantized(model, tmp_path / "q.safetensors")
    assert path.read_bytes()[8:9] == b"{"  # safetensors: u64 header size, then JSON; no pickle
    loaded = load_quantized(ToyBlock().eval(), path)
    assert sorted(type(m).__name__ for m in loaded.modules()) == sorted(
        type(m).__name__ for m in model.modules()
    )
    x = inputs(3, 128, seed=4)
    with torch.no_grad():
        assert torch.equal(loaded(x), model(x))
    for key, w in quantized_weights(model).items():
        w2 = quantized_weights(loaded)[key]
        assert torch.equal(w2.dequantize(), w.dequantize())


def test_mismatched_or_plain_checkpoint_is_an_error(tmp_path):
    path = save_quantized(BUILDERS["gptq4"](), tmp_path / "q.safetensors")
    with pytest.raises(EdgeNavError, match="does not match"):
        load_quantized(ToyBlock(ff=256), path)
    plain = save_checkpoint(toy(), tmp_path / "plain.safetensors")
    with pytest.raises(EdgeNavError, match="no edgenav.quant header"):
        load_quantized(ToyBlock(), plain)
