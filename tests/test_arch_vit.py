"""ViT blocks compute what transformers' DINOv2 / SigLIP layers compute; the VLA composes them."""

import torch
import transformers
from transformers.models.dinov2 import modeling_dinov2
from transformers.models.siglip import modeling_siglip

from edgenav.arch.config import LlamaConfig, ProjectorConfig, ViTConfig, VLAConfig
from edgenav.arch.vit import ViTBlock, ViTEncoder
from edgenav.arch.vla import PrismaticVLA

SMALL = dict(hidden_size=64, num_attention_heads=4, image_size=28, patch_size=14)


def randomise(module: torch.nn.Module, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.2 + (1.0 if p.ndim == 1 else 0.0))


def from_hf(sd: dict, names: dict[str, str]) -> dict:
    """Rename HF keys to timm's and fuse q/k/v into one qkv linear (q first, as timm does)."""
    out = {}
    for key, value in sd.items():
        for hf_name, ours in names.items():
            key = key.replace(hf_name, ours)
        out[key] = value
    for kind in ("weight", "bias"):
        parts = [out.pop(f"attn.{p}_proj.{kind}") for p in "qkv"]
        out[f"attn.qkv.{kind}"] = torch.cat(parts)
    return out


def test_dinov2_layer_with_layerscale_matches_transformers():
    hc = transformers.Dinov2Config(**SMALL, intermediate_size=256, layerscale_value=0.5)
    ref = modeling_dinov2.Dinov2Layer(hc).eval()
    randomise(ref, 0)
    ours = ViTBlock(ViTConfig(**SMALL, num_hidden_layers=1, intermediate_size=256,
                              layerscale=True)).eval()  # fmt: skip
    names = {"attention.o_proj": "attn.proj", "attention.": "attn.", "layer_scale1.lambda1":
             "ls1.gamma", "layer_scale2.lambda1": "ls2.gamma"}  # fmt: skip
    ours.load_state_dict(from_hf(ref.state_dict(), names), strict=True)
    x = torch.randn(2, 9, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        torch.testing.assert_close(ours(x), ref(x), atol=1e-5, rtol=1e-5)


def test_siglip_layer_gelu_tanh_matches_transformers():
    hc = transformers.SiglipVisionConfig(**SMALL, intermediate_size=200, num_hidden_layers=1)
    hc._attn_implementation = "eager"
    ref = modeling_siglip.SiglipEncoderLayer(hc).eval()
    randomise(ref, 2)
    ours = ViTBlock(ViTConfig(**SMALL, num_hidden_layers=1, intermediate_size=200,
                              hidden_act="gelu_pytorch_tanh")).eval()  # fmt: skip
    names = {"self_attn.out_proj": "attn.proj", "self_attn.": "attn.", "layer_norm": "norm"}
    ours.load_state_dict(from_hf(ref.state_dict(), names), strict=True)
    x = torch.randn(2, 9, 64, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        torch.testing.assert_close(ours(x), ref(x, attention_mask=None), atol=1e-5, rtol=1e-5)


def tiny_vla() -> VLAConfig:
    dino = ViTConfig(**SMALL, num_hidden_layers=3, intermediate_size=128, layerscale=True,
                     class_token=True, register_tokens=4, feature_layer=-2)  # fmt: skip
    siglip = ViTConfig(hidden_size=48, num_attention_heads=2, image_size=28, patch_size=14,
                       num_hidden_layers=2, intermediate_size=96, hidden_act="gelu_pytorch_tanh",
                       feature_layer=-2)  # fmt: skip
    text = LlamaConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                       num_attention_heads=4, num_key_value_heads=2, vocab_size=40)  # fmt: skip
    return VLAConfig((dino, siglip), ProjectorConfig("fused-gelu-mlp", 112, 32), text)


def test_encoder_drops_prefix_tokens_and_stops_at_feature_layer():
    cfg = tiny_vla().vision[0]
    enc = ViTEncoder(cfg).eval()
    assert len(enc.blocks) == 2  # feature_layer -2 of 3: the last block is never built
    pixels = torch.randn(1, 3, 28, 28, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        feats = enc(pixels)
        x = enc.patch_embed(pixels) + enc.pos_embed
        x = torch.cat([enc.cls_token, enc.reg_token, x], 1)
        for b in enc.blocks:
            x = b(x)
    assert feats.shape == (1, 4, 64)
    torch.testing.assert_close(feats, x[:, 5:])


def test_vla_sequence_is_vision_then_prompt_and_logits_follow():
    cfg = tiny_vla()
    torch.manual_seed(0)
    vla = PrismaticVLA(cfg).eval()
    pixels = torch.randn(1, 3, 28, 28, generator=torch.Generator().manual_seed(1))
    ids = torch.tensor([[1, 5, 7]])
    with torch.no_grad():
        logits, cache = vla(pixels, ids)
        feats = torch.cat([vla.vision[0](pixels), vla.vision[1](pixels)], -1)
        tokens = vla.projector(feats)
        seq = torch.cat([tokens, vla.backbone.embed_tokens(ids)], 1)
        hidden, _ = vla.backbone(inputs_embeds=seq)
    assert tokens.shape == (1, 4, 32) and len(cache) == 2 and cache[0][0].shape[2] == 7
    torch.testing.assert_close(logits, vla.lm_head(hidden[:, -1]))
    # decoding one more token with the cache == recomputing the whole sequence
    with torch.no_grad():
        step, _ = vla.backbone(inputs_embeds=vla.backbone.embed_tokens(torch.tensor([[9]])),
                               cache=cache)  # fmt: skip
        full, _ = vla.backbone(
            inputs_embeds=torch.cat([seq, vla.backbone.embed_tokens(torch.tensor([[9]]))], 1)
        )
    torch.testing.assert_close(step[:, -1], full[:, -1], atol=1e-5, rtol=1e-5)


def test_openvla_builds_on_meta():
    from edgenav.arch.config import load_arch

    with torch.device("meta"):
        vla = PrismaticVLA(load_arch("openvla-7b"))
        tokens = vla.vision_tokens(torch.empty(1, 3, 224, 224))
    assert tokens.shape == (1, 256, 4096) and tokens.device.type == "meta"
