"""Built-in configs hold the published dimensions; bad configs fail with one clear line."""

import json

import pytest
import torch
import transformers

from edgenav.arch.config import (
    CONFIG_DIR,
    LlamaConfig,
    list_archs,
    load_arch,
    segment_params,
    total_params,
)
from edgenav.arch.llama import LlamaForCausalLM
from edgenav.arch.vla import PrismaticVLA
from edgenav.errors import EdgeNavError

# Published values, copied from the official HF config.json of each model:
#   meta-llama/Llama-2-{7b,13b,70b}-hf, meta-llama/Meta-Llama-3-8B, meta-llama/Llama-3.2-{1B,3B},
#   TinyLlama/TinyLlama-1.1B-Chat-v1.0; openvla/openvla-7b text_config (Llama-2-7B, vocab 32064).
# Columns: hidden, ffn, layers, heads, kv_heads, head_dim, vocab, rope_theta, tied, max_pos
REFERENCE = {
    "llama-2-7b": (4096, 11008, 32, 32, 32, 128, 32000, 10000.0, False, 4096),
    "llama-2-13b": (5120, 13824, 40, 40, 40, 128, 32000, 10000.0, False, 4096),
    "llama-2-70b": (8192, 28672, 80, 64, 8, 128, 32000, 10000.0, False, 4096),
    "llama-3-8b": (4096, 14336, 32, 32, 8, 128, 128256, 500000.0, False, 8192),
    "llama-3.2-1b": (2048, 8192, 16, 32, 8, 64, 128256, 500000.0, True, 131072),
    "llama-3.2-3b": (3072, 8192, 28, 24, 8, 128, 128256, 500000.0, True, 131072),
    "tinyllama-1.1b": (2048, 5632, 22, 32, 4, 64, 32000, 10000.0, False, 2048),
}
# Total parameters as published (model cards / papers), in billions, and our tolerance.
PUBLISHED_PARAMS = {
    "llama-2-7b": (6.74, 0.005),
    "llama-2-13b": (13.02, 0.005),
    "llama-2-70b": (68.98, 0.005),
    "llama-3-8b": (8.03, 0.005),
    "llama-3.2-1b": (1.24, 0.01),
    "llama-3.2-3b": (3.21, 0.01),
    "tinyllama-1.1b": (1.10, 0.01),
    # OpenVLA card: 7.5B (HF lists 7.54B incl. the two ViTs' unused last blocks, final norms
    # and SigLIP's pooling head, which we do not build: Prismatic reads blocks[-2]).
    "openvla-7b": (7.54, 0.01),
}
# openvla/openvla-7b timm ids: vit_large_patch14_reg4_dinov2.lvd142m, vit_so400m_patch14_siglip_224
# Columns: hidden, layers, heads, mlp, patch, image, act, layerscale, cls, registers, feature_layer
VISION_REFERENCE = [
    (1024, 24, 16, 4096, 14, 224, "gelu", True, True, 4, -2),
    (1152, 27, 16, 4304, 14, 224, "gelu_pytorch_tanh", False, False, 0, -2),
]


def test_every_issue_arch_is_built_in():
    assert set(REFERENCE) | {"openvla-7b"} <= set(list_archs())


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_published_llama_dimensions(name):
    c = load_arch(name)
    got = (c.hidden_size, c.intermediate_size, c.num_hidden_layers, c.num_attention_heads,
           c.num_key_value_heads, c.head_dim, c.vocab_size, c.rope_theta,
           c.tie_word_embeddings, c.max_position_embeddings)  # fmt: skip
    assert got == REFERENCE[name]
    assert c.rms_norm_eps == 1e-5 and c.hidden_act == "silu"
    if name.startswith("llama-3.2"):
        s = c.rope_scaling
        assert (s.rope_type, s.factor, s.low_freq_factor, s.high_freq_factor) == (
            "llama3", 32.0, 1.0, 4.0)  # fmt: skip
        assert s.original_max_position_embeddings == 8192
    else:
        assert c.rope_scaling is None


def test_openvla_dimensions():
    c = load_arch("openvla-7b")
    for v, ref in zip(c.vision, VISION_REFERENCE, strict=True):
        got = (v.hidden_size, v.num_hidden_layers, v.num_attention_heads, v.intermediate_size,
               v.patch_size, v.image_size, v.hidden_act, v.layerscale, v.class_token,
               v.register_tokens, v.feature_layer)  # fmt: skip
        assert got == ref
    assert c.num_patches == 256 and [v.used_layers for v in c.vision] == [23, 26]
    assert c.projector.type == "fused-gelu-mlp" and c.projector.dims == [2176, 8704, 4096, 4096]
    t = c.text
    assert (t.hidden_size, t.intermediate_size, t.num_hidden_layers, t.num_attention_heads) == (
        4096, 11008, 32, 32)  # fmt: skip
    assert (t.num_key_value_heads, t.vocab_size, t.vocab_size % 64) == (32, 32064, 0)
    assert c.n_action_bins == 256


@pytest.mark.parametrize("name", sorted(PUBLISHED_PARAMS))
def test_parameter_counts_match_published(name):
    published, tol = PUBLISHED_PARAMS[name]
    assert total_params(load_arch(name)) / 1e9 == pytest.approx(published, rel=tol)


@pytest.mark.parametrize("name", ["llama-3.2-1b", "tinyllama-1.1b", "openvla-7b"])
def test_counts_equal_the_modules_built_on_meta(name):
    """The analytic counts (used in manifests) equal what the torch modules hold."""
    cfg = load_arch(name)
    with torch.device("meta"):
        model = PrismaticVLA(cfg) if name == "openvla-7b" else LlamaForCausalLM(cfg)
    assert sum(p.numel() for p in model.parameters()) == total_params(cfg)
    layer = (model.backbone if name == "openvla-7b" else model.model).layers[0]
    assert sum(p.numel() for p in layer.parameters()) == segment_params(cfg)["decoder"]


def test_transformers_saved_config_loads(tmp_path):
    """A config.json written by transformers (v5: rope_parameters) loads with the same values."""
    hf = transformers.LlamaConfig(
        hidden_size=256, intermediate_size=512, num_hidden_layers=3, num_attention_heads=8,
        num_key_value_heads=2, vocab_size=1000, rms_norm_eps=1e-6, tie_word_embeddings=True,
        rope_parameters={"rope_type": "llama3", "rope_theta": 5e5, "factor": 8.0,
                         "low_freq_factor": 1.0, "high_freq_factor": 4.0,
                         "original_max_position_embeddings": 8192},
    )  # fmt: skip
    hf.save_pretrained(tmp_path)
    c = load_arch(tmp_path / "config.json")
    assert isinstance(c, LlamaConfig)
    assert (c.hidden_size, c.num_key_value_heads, c.head_dim, c.rope_theta) == (256, 2, 32, 5e5)
    assert c.rope_scaling.rope_type == "llama3" and c.rope_scaling.factor == 8.0
    assert c.tie_word_embeddings and c.rms_norm_eps == 1e-6


DROP = object()


def write(tmp_path, **changes):
    raw = json.loads(CONFIG_DIR.joinpath("llama-2-7b.json").read_text())
    raw.update(changes)
    raw = {k: v for k, v in raw.items() if v is not DROP}
    path = tmp_path / "config.json"
    path.write_text(json.dumps(raw))
    return path


@pytest.mark.parametrize(
    "changes, words",
    [
        ({"sliding_window": 4096}, ["sliding_window=4096", "llama has no sliding-window"]),
        ({"some_new_key": 1}, ["some_new_key", "unknown key"]),
        ({"hidden_size": DROP}, ["hidden_size", "missing"]),
        ({"hidden_size": "4096"}, ["hidden_size", "wrong type"]),
        ({"num_hidden_layers": True}, ["num_hidden_layers", "wrong type"]),
        ({"num_hidden_layers": -2}, ["num_hidden_layers", "outside"]),
        ({"rms_norm_eps": 0.0}, ["rms_norm_eps", "outside"]),
        ({"num_hidden_layers": 10**6}, ["num_hidden_layers=1000000", "outside 1..1024"]),
        ({"num_attention_heads": 0}, ["num_attention_heads=0", "outside"]),  # was 1/0
        ({"hidden_size": 0}, ["hidden_size=0", "outside"]),
        ({"rms_norm_eps": float("nan")}, ["rms_norm_eps=nan", "outside"]),
        ({"vocab_size": 10**9}, ["vocab_size", "outside"]),
        ({"rope_theta": 0.5}, ["rope_theta", "outside"]),
        ({"max_position_embeddings": 10**9}, ["max_position_embeddings", "outside"]),
        ({"num_key_value_heads": 5}, ["num_key_value_heads", "multiple"]),
        ({"hidden_act": "relu"}, ["hidden_act", "silu"]),
        ({"rope_scaling": {"rope_type": "yarn", "factor": 4.0}}, ["rope_type", "yarn"]),
        ({"model_type": "mixtral"}, ["model_type", "mixtral"]),
    ],
)
def test_bad_config_is_one_clear_line(tmp_path, changes, words):
    path = write(tmp_path, **changes)
    with pytest.raises(EdgeNavError) as err:
        load_arch(path)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg
    for w in words:
        assert w in msg


def test_bad_vla_config_names_the_nested_key(tmp_path):
    raw = json.loads(CONFIG_DIR.joinpath("openvla-7b.json").read_text())
    raw["vision_configs"][1]["feature_layer"] = 40
    path = tmp_path / "vla.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(EdgeNavError, match=r"vision_configs\[1\].*feature_layer=40"):
        load_arch(path)
    raw = json.loads(CONFIG_DIR.joinpath("openvla-7b.json").read_text())
    raw["projector_config"]["input_dim"] = 2048
    path.write_text(json.dumps(raw))
    with pytest.raises(EdgeNavError, match="input_dim=2048 != encoder width 2176"):
        load_arch(path)


def test_a_model_no_orin_could_hold_is_refused_before_anything_is_built(tmp_path, capsys):
    """Llama 3.1 405B: 203 GB even at 4 bits, beyond the 64 GB of the largest module."""
    from edgenav.cli import main

    path = write(tmp_path, hidden_size=16384, intermediate_size=53248, num_hidden_layers=126,
                 num_attention_heads=128, num_key_value_heads=8, vocab_size=128256)  # fmt: skip
    with pytest.raises(EdgeNavError, match="even at 4 bits.*largest Orin module's 64 GB"):
        load_arch(path)
    vla = json.loads(CONFIG_DIR.joinpath("openvla-7b.json").read_text())
    vla["vision_configs"][0] |= {"image_size": 4096, "patch_size": 8}  # 262,144 patches
    (tmp_path / "vla.json").write_text(json.dumps(vla))
    with pytest.raises(EdgeNavError, match="262144 patches, more than the 131072 tokens"):
        load_arch(tmp_path / "vla.json")
    deep = write(tmp_path, num_hidden_layers=10**6)
    argv = ["emulate", "--arch", str(deep), "--profile", "jetson-agx-orin-64gb",
            "--workload", "nav-step"]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "num_hidden_layers=1000000" in err


def test_unreadable_inputs(tmp_path):
    with pytest.raises(EdgeNavError, match="unknown arch 'llama-9'.*llama-2-7b"):
        load_arch("llama-9")
    bad = tmp_path / "broken.json"
    bad.write_text('{"hidden_size": 4')
    with pytest.raises(EdgeNavError, match="not valid JSON"):
        load_arch(bad)
    with pytest.raises(EdgeNavError, match="no such config file"):
        load_arch(tmp_path / "absent.json")
