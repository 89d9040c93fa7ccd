"""Segment export: weighted graphs run in onnxruntime like torch; weightless ones declare shapes."""

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from test_arch_vit import tiny_vla
from torch import nn

from edgenav.arch.config import LlamaConfig, segment_params
from edgenav.arch.vla import PrismaticVLA
from edgenav.errors import EdgeNavError
from edgenav.export import Segment, export_segments
from edgenav.export.segments import KEY_FILE
from orin_emu.onnx_trace import ACTIVATION_INPUTS_KEY, SEGMENT_KEY, trace_onnx

TEXT = LlamaConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=3,
                   num_attention_heads=4, num_key_value_heads=2, vocab_size=40,
                   tie_word_embeddings=True, name="tiny-llm")  # fmt: skip


@pytest.fixture(scope="module")
def weighted(tmp_path_factory):
    out = tmp_path_factory.mktemp("weighted")
    torch.manual_seed(0)
    vla = PrismaticVLA(tiny_vla()).eval()
    return vla, export_segments(tiny_vla(), out, weightless=False, model=vla, tokens={"prompt": 3})


@pytest.fixture(scope="module")
def weightless(tmp_path_factory):
    out = tmp_path_factory.mktemp("weightless")
    return export_segments(tiny_vla(), out, tokens={"prompt": 5})


def session(manifest, name):
    seg = next(s for s in json.loads(manifest.read_text())["segments"] if s["name"] == name)
    return ort.InferenceSession(
        str(manifest.parent / seg["onnx"]), providers=["CPUExecutionProvider"]
    )


def run_backbone(manifest, vla, hidden, past):
    """The decoder graphs in manifest order, feeding each layer its own cache."""
    bb = vla.backbone
    cos, sin = bb.rope(hidden.shape[1], past[0][0].shape[2])
    presents = []
    for i, (k, v) in enumerate(past, start=1):
        hidden, k, v = session(manifest, f"decoder_{i}").run(None, {
            "hidden": hidden, "cos": cos.numpy(), "sin": sin.numpy(), "past_key": k,
            "past_value": v})  # fmt: skip
        presents.append((k, v))
    return hidden, presents


def test_weighted_graphs_chain_to_the_torch_logits(weighted):
    vla, manifest = weighted
    cfg = vla.config.text
    pixels = torch.randn(1, 3, 28, 28, generator=torch.Generator().manual_seed(5))
    ids = torch.tensor([[3, 17, 8]])
    with torch.no_grad():
        expected, cache = vla(pixels, ids)
        next_logits, _ = vla.backbone(inputs_embeds=vla.backbone.embed_tokens(ids[:, :1]),
                                      cache=cache)  # fmt: skip
        next_logits = vla.lm_head(next_logits[:, -1])
    (vision,) = session(manifest, "vision").run(None, {"pixels": pixels.numpy()})
    (text,) = session(manifest, "embed").run(None, {"input_ids": ids.numpy()})
    empty = np.zeros((1, cfg.num_key_value_heads, 0, cfg.head_dim), np.float32)
    hidden, presents = run_backbone(manifest, vla, np.concatenate([vision, text], 1),
                                    [(empty, empty)] * cfg.num_hidden_layers)  # fmt: skip
    (logits,) = session(manifest, "lm_head").run(None, {"hidden": hidden})
    np.testing.assert_allclose(logits, expected.numpy(), atol=1e-4)
    # one decoding step with the exported KV cache (past = 7 tokens)
    (step,) = session(manifest, "embed").run(None, {"input_ids": ids[:, :1].numpy()})
    hidden, presents = run_backbone(manifest, vla, step, presents)
    (logits,) = session(manifest, "lm_head").run(None, {"hidden": hidden})
    np.testing.assert_allclose(logits, next_logits.numpy(), atol=1e-4)
    assert presents[0][0].shape[2] == 8


def test_weighted_manifest_lists_every_layer(weighted):
    vla, manifest = weighted
    m = json.loads(manifest.read_text())
    assert m["format"] == "orin-emu-segments/1" and m["num_layers"] == 2
    assert m["tokens"] == {"vision": 4, "prompt": 3}
    decoders = [s for s in m["segments"] if s["role"] == "decoder"]
    assert [s["layers"] for s in decoders] == [[1], [2]]
    assert decoders[0]["params"] == segment_params(vla.config)["decoder"]
    assert [s["role"] for s in m["segments"]] == ["vision", "embed", "decoder", "decoder",
                                                  "lm_head"]  # fmt: skip


def graph(manifest, name) -> onnx.ModelProto:
    seg = next(s for s in json.loads(manifest.read_text())["segments"] if s["name"] == name)
    return onnx.load(manifest.parent / seg["onnx"])


def dims(value) -> list:
    return [d.dim_param or d.dim_value for d in value.type.tensor_type.shape.dim]


@pytest.mark.parametrize("name", ["vision", "embed", "decoder", "lm_head"])
def test_weightless_graphs_declare_weights_without_data(weightless, name):
    m = graph(weightless, name)
    props = {p.key: p.value for p in m.metadata_props}
    real = props[ACTIVATION_INPUTS_KEY].split(",")
    assert props[SEGMENT_KEY] == name
    weights = [i for i in m.graph.input if i.name not in real]
    assert weights and not m.graph.initializer  # declared, no data
    assert all(all(isinstance(d, int) and d > 0 for d in dims(w)) for w in weights)
    params = {s["name"]: s["params"] for s in json.loads(weightless.read_text())["segments"]}
    assert sum(int(np.prod(dims(w))) for w in weights) == params[name]
    shaped = {v.name for v in (*m.graph.value_info, *m.graph.input, *m.graph.output)
              if v.type.tensor_type.HasField("shape")}  # fmt: skip
    produced = {o for n in m.graph.node for o in n.output if o}
    assert produced <= shaped, f"unshaped: {sorted(produced - shaped)[:5]}"
    assert m.ByteSize() < 200_000


def test_weightless_decoder_has_seq_and_past_dims(weightless):
    m = graph(weightless, "decoder")
    io = {v.name: dims(v) for v in (*m.graph.input, *m.graph.output)}
    text = tiny_vla().text
    assert io["hidden"] == [1, "seq", text.hidden_size]
    assert io["cos"] == io["sin"] == [1, "seq", text.head_dim]
    assert io["past_key"] == io["past_value"] == [1, 2, "past", text.head_dim]
    assert io["present_key"] == io["present_value"] == [1, 2, "past + seq", text.head_dim]
    assert m.graph.input[5].name == "self_attn.q_proj.weight"  # HF names, as peft/quant see them
    assert io["self_attn.k_proj.weight"] == [2 * text.head_dim, text.hidden_size]
    manifest = json.loads(weightless.read_text())
    decoder = next(s for s in manifest["segments"] if s["role"] == "decoder")
    assert decoder["layers"] == [1, 2] and decoder["onnx"] == "decoder.onnx"


def test_weightless_decoder_traces_in_orin_emu(weightless):
    """The emulator's tracer binds seq/past and finds all the layer's linear FLOPs."""
    text = tiny_vla().text
    nodes = trace_onnx(weightless.parent / "decoder.onnx", {"seq": 9, "past": 0})
    matmul = sum(n.flops for n in nodes if n.op_type == "MatMul")
    linear = segment_params(tiny_vla())["decoder"] - 2 * text.hidden_size
    assert matmul >= 2 * 9 * linear


def test_export_is_cached_by_content(weightless):
    before = {p.name: p.stat().st_mtime_ns for p in weightless.parent.iterdir()}
    assert export_segments(tiny_vla(), weightless.parent, tokens={"prompt": 5}) == weightless
    after = {p.name: p.stat().st_mtime_ns for p in weightless.parent.iterdir()}
    assert after == before and KEY_FILE in after


def test_hooks_add_segments_and_rewrite_graphs(tmp_path):
    """An extra exit-head template shared by two exits, a post-process hook, a changed option."""
    seen = []

    def exits(ctx):
        head = nn.Sequential(nn.Linear(TEXT.hidden_size, 8), nn.GELU(), nn.Linear(8, 4))
        head = head.to(device=ctx.device, dtype=ctx.dtype)
        h = {"hidden": ctx.tensor(1, TEXT.hidden_size)}
        return [Segment("exit_1", "exit_head", head, h, ("logits",), onnx="exit_head.onnx",
                        fields={"after_layer": 1}),
                Segment("exit_2", "exit_head", None, onnx="exit_head.onnx",
                        fields={"after_layer": 2})]  # fmt: skip

    def post(model, seg):
        seen.append(seg.name)
        onnx.helper.set_model_props(model, {"quantized": "yes", SEGMENT_KEY: seg.name})
        return model

    manifest = export_segments(TEXT, tmp_path, exit_layers=(1, 2), extra_segments=exits,
                               post_process=post, variant="test")  # fmt: skip
    m = json.loads(manifest.read_text())
    assert seen == ["embed", "decoder", "lm_head", "exit_1"]
    assert m["exit_layers"] == [1, 2] and m["variant"] == "test" and m["tokens"] == {"prompt": 128}
    heads = [s for s in m["segments"] if s["role"] == "exit_head"]
    assert [(s["after_layer"], s["onnx"], s["params"]) for s in heads] == [
        (1, "exit_head.onnx", 8 * 32 + 8 + 4 * 8 + 4), (2, "exit_head.onnx", 300)]  # fmt: skip
    assert {p.key for p in onnx.load(tmp_path / "decoder.onnx").metadata_props} >= {"quantized"}
    lm = next(s for s in m["segments"] if s["name"] == "lm_head")
    assert lm["shares_weights_with"] == "embed"
    assert not (tmp_path / KEY_FILE).exists()  # hooks without cache_key: never cached
    # an option change on the plain export re-exports (new key), the graphs stay loadable
    export_segments(TEXT, tmp_path, tokens={"prompt": 6})
    key = (tmp_path / KEY_FILE).read_text()
    export_segments(TEXT, tmp_path, tokens={"prompt": 7})
    assert (tmp_path / KEY_FILE).read_text() != key
    assert json.loads(manifest.read_text())["tokens"] == {"prompt": 7}


def test_export_without_lm_head_is_its_own_cache_entry(tmp_path):
    manifest = export_segments(TEXT, tmp_path, lm_head=False)
    names = [s["name"] for s in json.loads(manifest.read_text())["segments"]]
    assert names == ["embed", "decoder"] and not (tmp_path / "lm_head.onnx").exists()
    key = (tmp_path / KEY_FILE).read_text()
    export_segments(TEXT, tmp_path)  # same options but the head: a new key, a re-export
    assert (tmp_path / KEY_FILE).read_text() != key
    assert [s["role"] for s in json.loads(manifest.read_text())["segments"]][-1] == "lm_head"


@pytest.mark.parametrize(
    "arch, kwargs, match",
    [
        (TEXT, {"precision": "int3"}, "precision 'int3'"),
        (TEXT, {"exit_layers": (3,)}, "exit layer 3 outside 1..2"),
        (TEXT, {"tokens": {"prompt": 0}}, r"tokens\['prompt'\]=0"),
        (tiny_vla(), {"tokens": {"vision": 9}}, r"tokens\['vision'\]=9: this arch makes 4"),
        ("llama-9", {}, "unknown arch 'llama-9'"),
    ],
)
def test_bad_export_options(tmp_path, arch, kwargs, match):
    with pytest.raises(EdgeNavError, match=match):
        export_segments(arch, tmp_path, **kwargs)
    assert not (tmp_path / "manifest.json").exists()


def test_bad_extra_segments_fail_before_writing(tmp_path):
    """Bad hooks fail before anything is written; an earlier export in the folder survives."""
    (tmp_path / "manifest.json").write_text("{}")
    orphan = [Segment("exit_9", "exit_head", None, onnx="nowhere.onnx")]
    with pytest.raises(EdgeNavError, match="no segment with a module exports nowhere.onnx"):
        export_segments(TEXT, tmp_path, extra_segments=lambda ctx: orphan)
    twice = [Segment("embed", "embed", nn.Identity())]
    with pytest.raises(EdgeNavError, match="'embed' appears twice"):
        export_segments(TEXT, tmp_path, extra_segments=lambda ctx: twice)
    assert not list(tmp_path.glob("*.onnx")) and (tmp_path / "manifest.json").read_text() == "{}"
