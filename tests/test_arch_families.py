"""Config families: genuine HF configs load, tiny ones match transformers and price in orin_emu.

Each family (``FAMILIES``) is checked on the key set of a real published config.json
(``hf_configs``) shrunk to 2 layers of width 64: its forward matches transformers' own
implementation given the same weights (transformers is the reference only), its weightless
export holds the family's real ops, and ``edgenav emulate --arch config.json`` prices it.
"""

import json
import logging

import hf_configs as hf
import onnx
import pytest
import torch
import transformers

from edgenav.arch.config import FAMILIES, LlamaConfig, load_arch, total_params
from edgenav.arch.llama import LlamaForCausalLM
from edgenav.cli import main
from edgenav.errors import EdgeNavError

TINY = {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
        "num_attention_heads": 4, "num_key_value_heads": 2, "vocab_size": 100,
        "max_position_embeddings": 256}  # fmt: skip
TINY_GPT = {"n_embd": 64, "n_inner": 128, "n_layer": 2, "n_head": 4, "vocab_size": 100,
            "n_positions": 256}  # fmt: skip
WINDOW = 4  # keys a sliding-window layer sees: shorter than the 12-token test prompt
# name -> (published config, overrides that shrink it, ONNX ops its decoder graph must hold)
CASES = {
    "llama-3.1": (hf.LLAMA_3_1_8B, {}, {"Sigmoid", "Mul", "ReduceMean"}),
    "smollm2": (hf.SMOLLM2_135M, {}, {"Sigmoid", "ReduceMean"}),
    "mistral": (hf.MISTRAL_7B, {"sliding_window": WINDOW}, {"Sigmoid", "Greater"}),
    "qwen2": (hf.QWEN2_7B, {}, {"Add", "Sigmoid"}),
    "phi3-4k": (hf.PHI_3_MINI_4K, {"sliding_window": WINDOW}, {"Slice", "Greater"}),
    "phi3-128k": (hf.PHI_3_MINI_128K, {"original_max_position_embeddings": 8, "rope_scaling": {
        "type": "longrope", "short_factor": [1.5] * 8, "long_factor": [1.0 + i for i in range(8)]}},
        {"Slice"}),
    "gemma": (hf.GEMMA_2B, {"head_dim": 16}, {"Gelu"}),
    "gemma2": (hf.GEMMA_2_9B, {"head_dim": 16, "query_pre_attn_scalar": 16,
                               "sliding_window": WINDOW}, {"Gelu", "Tanh"}),
    "gpt2": (hf.GPT2, {}, {"LayerNormalization", "Gelu"}),
    "gptj": (hf.GPT_J_6B, {"rotary_dim": 8}, {"LayerNormalization", "Gelu"}),
}  # fmt: skip


def tiny(name: str) -> dict:
    """The published config of ``name`` at test size (its other keys kept as published)."""
    base, changes, _ = CASES[name]
    size = TINY_GPT if base["model_type"].startswith("gpt") else TINY
    raw = {**base, **size, **changes}
    return {k: v for k, v in raw.items() if not k.endswith("token_id")}  # ids < the tiny vocab


def write(tmp_path, raw: dict):
    path = tmp_path / "config.json"
    path.write_text(json.dumps(raw))
    return path


def test_every_family_is_tested():
    assert {CASES[c][0]["model_type"] for c in CASES} == set(FAMILIES.names())


# ----------------------------------------------------------------------------- genuine configs

# Parameter counts of the published models (what transformers builds from each config).
GENUINE = {
    "LLAMA_3_1_8B": 8_030_261_248,
    "SMOLLM2_135M": 134_515_008,
    "MISTRAL_7B": 7_241_732_096,
    "QWEN2_7B": 7_615_616_512,
    "PHI_3_MINI_4K": 3_821_079_552,
    "PHI_3_MINI_128K": 3_821_079_552,
    "GEMMA_2B": 2_506_172_416,
    "GEMMA_2_9B": 9_241_705_984,
    "GEMMA_2_2B": 2_614_341_888,
    "GPT2": 124_439_808,
    "GPT_J_6B": 6_050_882_784,
}


@pytest.mark.parametrize("name", sorted(GENUINE))
def test_genuine_hf_config_loads_with_its_published_size(tmp_path, name):
    """Refused before families (model_type, is_llama_config, use_sliding_window, longrope...)."""
    cfg = load_arch(write(tmp_path, getattr(hf, name)))
    assert total_params(cfg) == GENUINE[name]


def test_family_features_are_read_from_genuine_keys(tmp_path):
    def load(raw):
        return load_arch(write(tmp_path, raw))

    assert load(hf.MISTRAL_7B).sliding_window == 4096
    assert load(hf.QWEN2_7B).sliding_window is None  # use_sliding_window: false
    assert load(hf.QWEN2_7B).qkv_bias
    assert load(hf.PHI_3_MINI_4K).fused_qkv and load(hf.PHI_3_MINI_4K).sliding_window == 2047
    long = load(hf.PHI_3_MINI_128K)
    assert long.rope_scaling.rope_type == "longrope" and len(long.rope_scaling.long_factor) == 48
    assert long.sliding_window is None  # 262144 > the 131072-token context: never reached
    g2 = load(hf.GEMMA_2_9B)
    assert (g2.attn_logit_softcapping, g2.final_logit_softcapping) == (50.0, 30.0)
    assert [g2.layer_window(i) for i in range(4)] == [4096, None, 4096, None]
    assert g2.tie_word_embeddings and g2.sandwich_norms and g2.norm == "rms+1"
    gpt2 = load(hf.GPT2)
    assert (gpt2.hidden_size, gpt2.num_hidden_layers, gpt2.intermediate_size) == (768, 12, 3072)
    assert gpt2.position_embedding == "learned" and gpt2.rope_dim == 0
    gptj = load(hf.GPT_J_6B)
    assert gptj.rope_dim == 64 and gptj.parallel_residual and gptj.rope_interleaved


@pytest.mark.parametrize(
    "raw, words",
    [
        (hf.MIXTRAL_8X7B, ["num_local_experts=8", "mixture-of-experts"]),
        ({**hf.LLAMA_3_1_8B, "sliding_window": 4096}, ["sliding_window=4096", "llama"]),
        ({**hf.QWEN2_7B, "use_sliding_window": True}, ["use_sliding_window=True"]),
        ({**hf.LLAMA_3_1_8B, "rope_scaling": {"rope_type": "yarn", "factor": 4.0}}, ["yarn"]),
        ({**hf.GPT2, "add_cross_attention": True}, ["add_cross_attention"]),
        ({**hf.GEMMA_2_9B, "layer_types": ["full_attention"] * 42}, ["layer_types"]),
        ({**hf.PHI_3_MINI_4K, "partial_rotary_factor": 0.75}, ["partial_rotary_factor"]),
    ],
)
def test_keys_that_change_cost_are_refused_by_name(tmp_path, raw, words):
    path = write(tmp_path, raw)
    with pytest.raises(EdgeNavError) as err:
        load_arch(path)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg
    assert all(w in msg for w in words), msg


def test_ignored_keys_are_listed_under_debug(tmp_path, caplog):
    with caplog.at_level(logging.DEBUG, logger="edgenav"):
        load_arch(write(tmp_path, hf.SMOLLM2_135M))
    line = next(r.getMessage() for r in caplog.records if "ignored config keys" in r.getMessage())
    assert "is_llama_config" in line and "rope_interleaved" in line


# ----------------------------------------------------------------------------- vs transformers


def _hf_to_ours(cfg: LlamaConfig, state: dict) -> dict:
    """transformers' GPT-2/J names (GPT-2's Conv1D weights are [in, out]) -> ours; the other
    families already use the same names."""
    if cfg.mlp == "gated":
        return state
    renames = (("transformer.", "model."), ("model.wte", "model.embed_tokens"),
               ("model.wpe", "model.embed_positions"), ("model.ln_f", "model.norm"),
               (".h.", ".layers."), ("ln_1", "input_layernorm"),
               ("ln_2", "post_attention_layernorm"), (".attn.", ".self_attn."),
               ("out_proj", "o_proj"), ("self_attn.c_proj", "self_attn.o_proj"),
               ("mlp.fc_in", "mlp.up_proj"), ("mlp.fc_out", "mlp.down_proj"),
               ("mlp.c_fc", "mlp.up_proj"), ("mlp.c_proj", "mlp.down_proj"))  # fmt: skip
    out = {}
    for key, value in state.items():
        conv = ".c_" in key  # GPT-2's Conv1D
        for a, b in renames:
            key = key.replace(a, b)
        value = value.T if conv and value.dim() == 2 else value
        if ".c_attn." in key:
            for n, part in zip("qkv", value.split(cfg.hidden_size, 0), strict=True):
                out[key.replace("c_attn", f"{n}_proj")] = part
        else:
            out[key] = value
    return out


@pytest.mark.parametrize("name", sorted(CASES))
def test_logits_match_transformers(name):
    raw = {**tiny(name), "pad_token_id": 0, "torch_dtype": "float32"}
    cfg = load_arch_dict(raw)
    fields = {k: v for k, v in raw.items() if k != "model_type"}
    ref_cfg = transformers.AutoConfig.for_model(raw["model_type"], **fields)
    torch.manual_seed(0)
    ref = transformers.AutoModelForCausalLM.from_config(ref_cfg, attn_implementation="eager")
    with torch.no_grad():
        for p in ref.parameters():  # random norms and biases too, not their ones/zeros
            p.normal_(0.0, 0.2)
    ours = LlamaForCausalLM(cfg)
    ours.load_state_dict(_hf_to_ours(cfg, ref.state_dict()))
    ids = torch.randint(0, cfg.vocab_size, (1, 12), generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        expect = ref.eval()(ids).logits
        got, cache = ours.eval()(ids[:, :9])  # 9 > phi3-128k's 8: long factors in both
        more, _ = ours(ids[:, 9:], cache)  # the KV-cache path gives the same logits
    torch.testing.assert_close(got, expect[:, :9], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(more, expect[:, 9:], atol=1e-4, rtol=1e-4)


def load_arch_dict(raw: dict) -> LlamaConfig:
    from edgenav.arch.config import llama_from_dict

    return llama_from_dict(raw, "test")


# ----------------------------------------------------------------------------- export + emulate


def _ops(folder) -> dict[str, set[str]]:
    manifest = json.loads((folder / "manifest.json").read_text())
    return {s["name"]: {n.op_type for n in onnx.load(folder / s["onnx"]).graph.node}
            for s in manifest["segments"]}  # fmt: skip


@pytest.mark.parametrize("name", ["mistral", "qwen2", "phi3-4k", "gemma", "gemma2", "gpt2", "gptj"])
def test_family_exports_its_ops_and_emulates(tmp_path, capsys, name):
    path = write(tmp_path, tiny(name))
    argv = ["--debug", "emulate", "--arch", str(path), "--profile", "jetson-orin-nx-16gb",
            "--workload", "llm-decode", "--prompt-tokens", "16", "--new-tokens", "4",
            "--steps", "2", "--json", "--breakdown"]  # fmt: skip
    assert main(argv) == 0
    out, err = capsys.readouterr()
    assert "ignored config keys" in err  # --debug lists what was accepted without a model
    result = json.loads(out)
    assert result["latency_ms"]["mean"] > 0
    from edgenav.model.arch_export import export_arch

    folder = export_arch(str(path)).parent
    ops = _ops(folder)
    decoders = [k for k in ops if k.startswith("decoder")]
    assert CASES[name][2] <= set().union(*(ops[k] for k in decoders))
    priced = {k["segment"] for k in result["breakdown"]}  # every graph got kernels
    assert priced == {"embed", "lm_head", *decoders}


def _emulate_json(capsys, path, *extra) -> dict:
    argv = ["emulate", "--arch", str(path), "--profile", "jetson-orin-nx-16gb", "--workload",
            "llm-decode", "--steps", "2", "--json", *extra]  # fmt: skip
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_sliding_window_caps_kv_cache_and_decode_cost(tmp_path, capsys):
    """Mistral's window: a decode step past W tokens reads W keys, the cache holds W."""
    tokens = ["--prompt-tokens", "60", "--new-tokens", "4"]
    (tmp_path / "w").mkdir(), (tmp_path / "f").mkdir()
    windowed = _emulate_json(capsys, write(tmp_path / "w", tiny("mistral")), *tokens)
    full = _emulate_json(
        capsys, write(tmp_path / "f", {**tiny("mistral"), "sliding_window": None}), *tokens
    )
    kv_w, kv_f = windowed["memory"]["kv_cache_gb"], full["memory"]["kv_cache_gb"]
    per_token = 2 * 2 * TINY["num_key_value_heads"] * 16 * 2  # layers x (k, v) x heads x hd x FP16
    assert kv_w * 1e9 == pytest.approx(WINDOW * per_token)  # a rolling buffer of W entries
    assert kv_f > 10 * kv_w  # the full cache holds the ~60 tokens of the context
    # a tiny model's decode is host-bound (its rate is the same), but its attention reads and
    # computes over W keys instead of the whole context: less GPU energy per step
    assert windowed["energy_mj_per_step"] < full["energy_mj_per_step"]


def test_gemma2_alternates_window_and_full_layers(tmp_path):
    from edgenav.model.arch_export import export_arch
    from orin_emu.manifest import Manifest

    path = export_arch(str(write(tmp_path, tiny("gemma2"))))
    manifest, _ = Manifest.read(path)  # orin_emu reads the window back
    decoders = {s.name: (s.layers, s.kv_window) for s in manifest.by_role("decoder")}
    assert decoders == {"decoder": ((1,), WINDOW), "decoder_full": ((2,), None)}


def test_readme_lists_every_built_in_arch_and_family():
    from pathlib import Path

    from edgenav.arch.config import list_archs

    readme = (Path(__file__).parent.parent / "README.md").read_text()
    names = [*list_archs(), *FAMILIES.names()]
    assert [n for n in names if f"`{n}`" not in readme] == []


@pytest.mark.parametrize(
    "scaling, words",
    [
        ({"type": "longrope", "short_factor": [1.0] * 3, "long_factor": [1.0] * 48},
         ["short_factor", "48"]),
        ({"type": "longrope"}, ["short_factor and long_factor"]),
    ],
)  # fmt: skip
def test_longrope_factors_are_checked_at_load(tmp_path, scaling, words):
    with pytest.raises(EdgeNavError) as err:
        load_arch(write(tmp_path, {**hf.PHI_3_MINI_128K, "rope_scaling": scaling}))
    assert all(w in str(err.value) for w in words), str(err.value)
