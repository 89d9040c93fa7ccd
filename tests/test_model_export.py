"""Exports: nano graphs run in onnxruntime and match torch; weight memory = params x bits; CLI."""

import json
from collections import Counter

import onnx
import pytest
import torch
from test_model_common import one_thread, perturb_lora  # noqa: F401  (autouse fixture)

from edgenav.cli import main
from edgenav.model.checkpoint import save_checkpoint
from edgenav.model.export import build_export_model, export_variant
from edgenav.model.lam import build_lam, random_observations
from edgenav.model.memory import emulated_weight_bytes, expected_weight_bytes
from edgenav.model.ort import OrtLAM
from edgenav.model.variants import build_variant, calibration_batches
from edgenav.quant import add_lora, dequantized_copy, merge_lora

N_OBS = 32  # fixed batch: >= 99% agreement means every one of them


@pytest.fixture(autouse=True)
def private_emu_cache(tmp_path, monkeypatch):
    """orin_emu caches traces on disk: keep the tests' out of the user's ~/.cache."""
    monkeypatch.setenv("ORIN_EMU_CACHE", str(tmp_path / "orin-emu-cache"))


def ops_of(path) -> Counter:
    return Counter(n.op_type for n in onnx.load(path).graph.node)


def check_against_torch(lam, export_dir, rel_tol: float) -> dict:
    """All heads: ORT logits close to torch's and the same argmax on the fixed batch."""
    x = lam.prepare(random_observations(lam.config, N_OBS, seed=11))
    with torch.no_grad():
        ref = lam(*x)
    got = OrtLAM(export_dir).logits(lam, *x)
    rel = float((got - ref).abs().max() / ref.abs().max())
    agree = float((got.argmax(-1) == ref.argmax(-1)).float().mean())
    assert rel < rel_tol, f"relative error {rel:.2e}"
    assert agree >= 0.99, f"argmax agreement {agree:.3f}"
    return {"rel": rel, "agree": agree}


def check_weight_memory(lam, export_dir) -> None:
    """The emulator's weight memory per role = params x stored bits (+ scales, LoRA, heads)."""
    expected = expected_weight_bytes(dequantized_copy(lam), lam.variant.weights, float_bytes=4)
    measured = emulated_weight_bytes(export_dir)
    assert set(measured) == set(expected)
    for role, value in expected.items():
        # 1%: the graphs' own constants (shape tensors, ~250 B per nano layer) are measured too
        assert abs(measured[role] / value - 1) < 1e-2, (role, measured[role], value)


# variant -> (relative tolerance, quantized operator in every decoder graph)
CASES = {  # fp16's graphs are these minus the rewrite: covered by every case below
    "int8-ptq": (5e-2, "QuantizeLinear"),  # int32 accumulate vs float QDQ: rounding differs
    "gptq-4bit": (1e-4, "MatMulNBits"),
    "edgenav-qe": (1e-4, "MatMulBnb4"),
}


@pytest.mark.parametrize("variant", list(CASES))
def test_nano_export_matches_torch_in_onnxruntime(tmp_path, variant):
    rel_tol, op = CASES[variant]
    lam = build_variant(variant, calib=calibration_batches(build_lam("nano"), n=4, batch=4))
    perturb_lora(lam, seed=4)  # trained-like adapters, so the LoRA path counts
    manifest_path = export_variant(variant, "nano", tmp_path, lam=lam)
    manifest = json.loads(manifest_path.read_text())

    decoders = [s for s in manifest["segments"] if s["role"] == "decoder"]
    assert [s["layers"] for s in decoders] == [[i] for i in range(1, 25)]
    exits = [
        (s["name"], s["after_layer"]) for s in manifest["segments"] if s["role"] == "exit_head"
    ]
    assert exits == [("exit_6", 6), ("exit_12", 12), ("exit_18", 18)]
    assert manifest["order"][:8] == ["vision", "embed", *[f"decoder_{i}" for i in range(1, 7)]]
    assert manifest["order"][8] == "exit_6" and manifest["order"][-1] == "final"
    assert manifest["precision"] == lam.variant.precision
    assert not (tmp_path / "lm_head.onnx").exists()
    assert manifest["lam"]["total_params"] == sum(
        p.numel() for p in dequantized_copy(lam).parameters()
    )

    ops = ops_of(tmp_path / "decoder_7.onnx")
    assert ops[op] == 7 and ops["Gemm"] == 0
    if variant == "edgenav-qe":
        assert ops["MatMul"] == 2 + 4  # attention scores/values + lora_A, lora_B on q and v
        node = next(n for n in onnx.load(tmp_path / "decoder_7.onnx").graph.node
                    if n.op_type == "MatMulBnb4")  # fmt: skip
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        assert attrs["quant_type"] == 1 and attrs["block_size"] == 64
    check_against_torch(lam, tmp_path, rel_tol)
    check_weight_memory(lam, tmp_path)


def test_cli_export_merged_qlora_with_trained_adapters(tmp_path, capsys):
    """A float checkpoint with LoRA adapters (as training writes it), merged at export."""
    trained = build_lam("nano", seed=5)
    add_lora(trained, r=64, alpha=16, targets=("q_proj", "v_proj"))
    perturb_lora(trained, seed=6)
    ckpt = save_checkpoint(trained, tmp_path / "lam.safetensors")
    out = tmp_path / "export"
    argv = ["export", "--variant", "static-qlora", "--scale", "nano", "--out", str(out),
            "--merge-lora", "--checkpoint", str(ckpt)]  # fmt: skip
    assert main(argv) == 0
    assert "manifest.json" in capsys.readouterr().out
    ops = ops_of(out / "decoder_1.onnx")
    assert ops["MatMulBnb4"] == 7 and ops["MatMul"] == 2  # merged: no low-rank MatMuls left
    unmerged = build_variant("static-qlora", checkpoint=str(ckpt))
    b = unmerged.backbone.layers[0].self_attn.q_proj.lora_B["default"].weight
    assert torch.equal(b, trained.backbone.layers[0].self_attn.q_proj.lora_B["default"].weight)
    lam = merge_lora(unmerged)
    assert json.loads((out / "manifest.json").read_text())["lam"]["lora"]["merged"] is True
    check_against_torch(lam, out, 1e-4)
    check_weight_memory(lam, out)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--variant", "int4"], "unknown variant 'int4'; valid: fp16, deer-vla"),
        (["--variant", "fp16", "--merge-lora"], "'fp16' has no LoRA adapters"),
        (["--variant", "fp16", "--scale", "70b"], "invalid choice: '70b'"),
        (["--variant", "fp16", "--checkpoint", "CKPT"], "the config needs [192, 64]"),
        (["--variant", "fp16", "--scale", "openvla-7b", "--checkpoint", "CKPT"], "weighted scale"),
        (
            ["--variant", "gptq-4bit", "--scale", "openvla-7b", "--calib-episodes", "x.json.gz"],
            "needs --scale nano",
        ),  # fmt: skip
    ],
)
def test_cli_bad_input_exit_2(tmp_path, capsys, argv, message):
    bad = build_lam("nano").state_dict()
    bad["backbone.layers.0.mlp.up_proj.weight"] = torch.zeros(3, 64)
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in bad.items()}, tmp_path / "bad.safetensors")
    argv = [str(tmp_path / "bad.safetensors") if a == "CKPT" else a for a in argv]
    out = tmp_path / "out"
    with pytest.raises(SystemExit) if "invalid choice" in message else _no_raise() as exc:
        rc = main(["export", *argv, "--out", str(out)])
    rc = exc.value.code if exc is not None and hasattr(exc, "value") else rc
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and message in err[-1] and err[-1].startswith("edgenav")
    assert not (out / "manifest.json").exists()


class _no_raise:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False


def test_openvla_7b_weightless_qe_memory_is_params_times_bits(tmp_path):
    """The real scale: meta-device export, NF4 + LoRA operators, weight memory identity."""
    manifest = json.loads(export_variant("edgenav-qe", "openvla-7b", tmp_path).read_text())
    decoder = next(s for s in manifest["segments"] if s["role"] == "decoder")
    assert decoder["layers"] == list(range(1, 33)) and manifest["tokens"] == {
        "vision": 256 + 4,  # OpenVLA's patches + the egomap tower's merged tokens
        "prompt": 2,  # BOS, goal
    }
    vision = onnx.load(tmp_path / "vision.onnx")
    assert {"pixels", "egomap"} <= {i.name for i in vision.graph.input}  # the map is priced
    assert {s["onnx"] for s in manifest["segments"] if s["role"] == "exit_head"} == {
        "exit_head.onnx"
    }
    graph = onnx.load(tmp_path / "decoder.onnx")
    assert not graph.graph.initializer or max(len(t.raw_data) for t in graph.graph.initializer) < 64
    ops = Counter(n.op_type for n in graph.graph.node)
    assert ops["MatMulBnb4"] == 7 and ops["MatMul"] == 2 + 4
    assert sum(f.stat().st_size for f in tmp_path.glob("*.onnx")) < 8 * 2**20  # weightless

    _, flat, _ = build_export_model("edgenav-qe", "openvla-7b")
    expected = expected_weight_bytes(flat, "nf4", float_bytes=2)
    measured = emulated_weight_bytes(tmp_path)
    for role, value in expected.items():
        assert abs(measured[role] / value - 1) < 1e-4, (role, measured[role], value)
    layer_params = decoder["params"]
    assert 0.53 < measured["decoder"] / (32 * layer_params) < 0.545  # ~0.5 B/param + absmax
    assert abs(measured["vision"] / manifest["segments"][0]["params"] - 2) < 1e-4  # FP16
