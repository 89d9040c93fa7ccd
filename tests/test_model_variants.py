"""Variants build and run on nano with the paper's quantization/adapters; checkpoints are safe."""

import math

import bitsandbytes as bnb
import pytest
import torch
from safetensors.torch import save_file
from test_model_common import one_thread  # noqa: F401  (autouse fixture)

from edgenav.errors import EdgeNavError
from edgenav.model.checkpoint import load_checkpoint, save_checkpoint
from edgenav.model.exits import exit_weights, multi_exit_loss
from edgenav.model.lam import build_lam, random_observations
from edgenav.model.policies import EntropyExit, ExitPolicy, StaticExit
from edgenav.model.variants import VARIANTS, build_variant, calibration_batches, variant_policy
from edgenav.quant import lora_layers

NAMES = ["fp16", "deer-vla", "int8-ptq", "gptq-4bit", "static-qlora", "edgenav-qe", "only-dee"]


@pytest.fixture(scope="module")
def calib():
    return calibration_batches(build_lam("nano"), n=8, batch=8)


def test_registry_names_and_table():
    assert list(VARIANTS) == NAMES
    table = {n: (v.weights, v.adapters, v.exits) for n, v in VARIANTS.items()}
    assert table["edgenav-qe"] == ("nf4", "lora", "dee")
    assert table["static-qlora"] == ("nf4", "lora", "none")
    assert table["deer-vla"] == ("w8a8", "full", "static")
    assert table["gptq-4bit"] == ("gptq4", "none", "none")
    with pytest.raises(EdgeNavError, match="unknown variant 'qlora'; valid: fp16, deer-vla"):
        build_variant("qlora")


def test_qlora_variant_is_nf4_with_paper_lora(calib):
    lam = build_variant("static-qlora", calib=calib)
    layer = lam.backbone.layers[0]
    base = layer.self_attn.q_proj.base_layer
    assert isinstance(base, bnb.nn.Linear4bit) and isinstance(
        layer.mlp.down_proj, bnb.nn.Linear4bit
    )
    qs = base.weight.quant_state
    assert (qs.quant_type, qs.blocksize, qs.nested) == ("nf4", 64, True)
    lora = lora_layers(lam)
    assert len(lora) == 48 and {n.rsplit(".", 1)[-1] for n, _ in lora} == {"q_proj", "v_proj"}
    assert lora[0][1].r["default"] == 64 and lora[0][1].scaling["default"] == 16 / 64
    trainable = {n for n, p in lam.named_parameters() if p.requires_grad}
    assert all("lora_" in n or n.startswith(("exits.", "final_head.")) for n in trainable)
    assert any("lora_A" in n for n in trainable) and "final_head.fc2.weight" in trainable
    assert type(lam.vision[0].blocks[0].attn.qkv) is torch.nn.Linear  # vision stays float
    out = lam.act(lam.prepare(random_observations(lam.config, 4)), variant_policy(lam))
    assert (out.exit_layer == 24).all()


def test_fp16_variants_hold_fp16_values_and_policies(calib):
    fp16, only_dee = build_variant("fp16"), build_variant("only-dee")
    w = fp16.backbone.layers[3].mlp.up_proj.weight
    assert torch.equal(w, w.half().float())
    assert type(variant_policy(fp16)) is ExitPolicy
    policy = variant_policy(only_dee)
    assert isinstance(policy, EntropyExit) and policy.tau == 0.75
    x = only_dee.prepare(random_observations(only_dee.config, 4))
    assert (
        only_dee.act(x, policy).exit_layer.tolist() == only_dee.act(x, policy).exit_layer.tolist()
    )


def test_deer_vla_is_int8_with_calibrated_static_exits(calib):
    lam = build_variant("deer-vla", calib=calib)
    assert type(lam.backbone.layers[0].self_attn.q_proj).__name__ == "QuantLinear"
    policy = variant_policy(lam, calib, budget=0.6)
    assert isinstance(policy, StaticExit) and policy.thresholds[-1] == math.inf
    x = calib[0]
    depth = lam.act(x, policy).exit_layer.float().mean()
    assert depth <= 0.6 * 24  # the budget holds on the calibration data


def test_checkpoint_round_trip_and_mismatch(tmp_path):
    a, b = build_lam("nano", seed=1), build_lam("nano", seed=2)
    path = save_checkpoint(a, tmp_path / "a.safetensors")
    load_checkpoint(b, path)
    assert all(
        torch.equal(p, q)
        for p, q in zip(a.state_dict().values(), b.state_dict().values(), strict=True)
    )
    built = build_variant("fp16", checkpoint=str(path))
    assert torch.equal(built.exits[0].fc1.weight, a.exits[0].fc1.weight.half().float())

    other = build_lam("nano", exit_layers=(6, 12))  # one exit head fewer
    with pytest.raises(EdgeNavError, match=r"has 5 key\(s\) the config does not, first 'exits.2"):
        load_checkpoint(other, path)
    state = {k: v.clone() for k, v in a.state_dict().items()}
    state["backbone.layers.3.mlp.up_proj.weight"] = torch.zeros(10, 64)
    save_file(state, tmp_path / "bad.safetensors")
    shape_msg = r"'backbone.layers.3.mlp.up_proj.weight' has shape \[10, 64\], the config needs"
    with pytest.raises(EdgeNavError, match=shape_msg + r" \[192, 64\]"):
        load_checkpoint(b, tmp_path / "bad.safetensors")
    del state["backbone.norm.weight"]
    save_file(state, tmp_path / "short.safetensors")
    with pytest.raises(EdgeNavError, match="lacks 1 key"):
        load_checkpoint(b, tmp_path / "short.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"\x80\x04 not a safetensors file")
    with pytest.raises(EdgeNavError, match="not a readable weights file"):
        load_checkpoint(b, tmp_path / "junk.safetensors")
    with pytest.raises(EdgeNavError, match="does not exist"):
        build_variant("fp16", checkpoint=str(tmp_path / "missing.safetensors"))


def test_qlora_training_steps_move_adapters_and_heads_only(calib):
    """L_final + sum alpha_k L_exit,k through frozen NF4: LoRA and heads learn, the rest stays."""
    lam = build_variant("edgenav-qe").train()
    q = lam.backbone.layers[2].self_attn.q_proj
    before = {
        "nf4": q.base_layer.weight.data.clone(),
        "vision": lam.vision[0].blocks[0].mlp.fc1.weight.detach().clone(),
        "lora_B": q.lora_B["default"].weight.detach().clone(),
        "exit": lam.exits[0].fc1.weight.detach().clone(),
    }
    trainable = [p for p in lam.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trainable, lr=3e-3)
    pixels, ids, egomap = calib[0]
    targets = torch.tensor([1, 1, 2, 3, 1, 0, 2, 1])
    alphas = exit_weights(lam.exit_layers, lam.num_layers)
    losses = []
    for _ in range(6):
        logits = lam(pixels, ids, egomap)
        loss = multi_exit_loss(logits[:, -1], logits[:, :-1].unbind(1), targets, alphas)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < 0.9 * losses[0]
    assert torch.equal(q.base_layer.weight.data, before["nf4"])  # frozen 4-bit codes
    assert torch.equal(lam.vision[0].blocks[0].mlp.fc1.weight, before["vision"])
    assert not torch.equal(q.lora_B["default"].weight, before["lora_B"])
    assert not torch.equal(lam.exits[0].fc1.weight, before["exit"])
