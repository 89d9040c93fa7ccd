"""SegmentedModel (manifest loading, kernels per pass, weight bytes) and the disk cache."""

from __future__ import annotations

import json
from pathlib import Path

import onnx
import pytest
from onnx import helper
from test_graphs import F16, matmul_model, model, tiny_llama_onnx, weight

from orin_emu import segments as segments_mod
from orin_emu.cache import DiskCache, default_dir
from orin_emu.errors import EmuError
from orin_emu.formats import get_format
from orin_emu.manifest import write_manifest
from orin_emu.runtime import get_runtime
from orin_emu.segments import SegmentedModel

D, F = 32, 64


def conv_model():
    return model(
        [helper.make_node("Conv", ["pixels", "w"], ["y"], name="patch", strides=[4, 4])],
        [("pixels", F16, [1, 3, 16, 16])],
        [("y", F16, [1, 8, 4, 4])],
        [weight("w", (8, 3, 4, 4))],
    )


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("segments")
    tiny_llama_onnx(root / "decoder.onnx", d=D, f=F)  # a 2-layer template
    onnx.save(matmul_model(k=D, n=100, seq_param="seq"), root / "lm_head.onnx")
    onnx.save(conv_model(), root / "vision.onnx")
    manifest = {
        "format": "orin-emu-segments/1",
        "model": "tiny",
        "variant": "test",
        "precision": "fp16",
        "num_layers": 4,
        "exit_layers": [2],
        "tokens": {"vision": 16, "prompt": 4},
        "segments": [
            {"name": "vision", "role": "vision", "onnx": "vision.onnx", "params": 384},
            {
                "name": "decoder",
                "role": "decoder",
                "onnx": "decoder.onnx",
                "layers": [1, 2, 3, 4],
                "params": 0,
            },
            {
                "name": "exit_2",
                "role": "exit_head",
                "onnx": "lm_head.onnx",
                "after_layer": 2,
                "params": 0,
            },
            {"name": "lm_head", "role": "lm_head", "onnx": "lm_head.onnx", "params": 0},
        ],
    }
    write_manifest(root, manifest)
    return root


def load(export_dir, tmp_path):
    return SegmentedModel.load(export_dir, cache=DiskCache(tmp_path / "cache"))


def test_load_and_kernels(export_dir, tmp_path):
    m = load(export_dir, tmp_path)
    assert m.manifest.num_layers == 4 and m.manifest.exit_layers == (2,)
    assert [s.name for s in m.manifest.segments] == ["vision", "decoder", "exit_2", "lm_head"]
    ks = m.kernels(
        "decoder", seq=5, past=3, runtime=get_runtime("tensorrt"), precision=get_format("nf4")
    )
    assert any(k.kind == "attention" for k in ks)
    assert (
        m.kernels(
            "decoder", seq=5, past=3, runtime=get_runtime("tensorrt"), precision=get_format("nf4")
        )
        is ks
    )
    decode = m.kernels(
        "decoder", seq=1, past=8, runtime=get_runtime("tensorrt"), precision=get_format("nf4")
    )
    assert sum(k.flops for k in decode) < sum(k.flops for k in ks)
    # segments sharing one graph carry their own name
    assert {k.segment for k in m.kernels("exit_2", seq=1, runtime=get_runtime("torch-eager"))} == {
        "exit_2"
    }
    # a graph without seq/past ignores them: one trace serves every binding
    assert m.kernels("vision", seq=1, runtime=get_runtime("mlc")) == m.kernels(
        "vision", seq=99, runtime=get_runtime("mlc")
    )


def test_weight_bytes_per_precision(export_dir, tmp_path):
    m = load(export_dir, tmp_path)
    fp16, nf4 = m.weight_bytes(get_format("fp16")), m.weight_bytes(get_format("nf4"))
    linear = 4 * D * D + 3 * D * F
    assert fp16["decoder"] >= 2 * linear and fp16["vision"] == 8 * 3 * 16 * 2
    assert nf4["decoder"] < 0.3 * fp16["decoder"]
    assert nf4["vision"] == fp16["vision"]  # 4-bit formats leave convs in FP16
    assert nf4["exit_2"] < fp16["exit_2"] and nf4["lm_head"] == fp16["lm_head"] == D * 100 * 2
    assert m.weight_bytes() == fp16  # the manifest's precision


def test_lm_head_precision_follows_the_runtime(export_dir, tmp_path):
    """MLC's q4f16 quantizes lm_head too; bitsandbytes/TensorRT keep it FP16 (kernels, memory)."""
    m = load(export_dir, tmp_path)

    def head(runtime):
        rt = get_runtime(runtime)
        ks = m.kernels("lm_head", seq=1, runtime=rt, precision=get_format("w4a16"))
        return sum(k.weight_bytes for k in ks)

    fp16 = D * 100 * 2
    assert head("tensorrt") == head("torch-eager") == fp16
    assert head("mlc") < 0.35 * fp16
    mlc = m.weight_bytes(get_format("w4a16"), runtime=get_runtime("mlc"))
    assert mlc["lm_head"] == head("mlc") == mlc["exit_2"]  # same graph: the role decides
    assert m.weight_bytes(get_format("w4a16"), runtime=get_runtime("tensorrt")) == m.weight_bytes(
        get_format("w4a16")
    )
    assert m.weight_bytes(get_format("w4a16"))["lm_head"] == fp16


def test_disk_cache_hit_and_corrupt_entry_rebuilt(export_dir, tmp_path, monkeypatch):
    first = load(export_dir, tmp_path).kernels(
        "decoder", seq=4, past=2, runtime=get_runtime("tensorrt")
    )
    files = list((tmp_path / "cache").rglob("*.json"))
    assert files and not list((tmp_path / "cache").rglob(".tmp-*"))

    def no_trace(*args, **kwargs):
        raise AssertionError("traced although cached")

    monkeypatch.setattr(segments_mod, "trace_onnx", no_trace)
    again = load(export_dir, tmp_path).kernels(
        "decoder", seq=4, past=2, runtime=get_runtime("tensorrt")
    )
    assert again == first
    monkeypatch.undo()
    for f in files:
        f.write_text('{"key": "trunc')
    rebuilt = load(export_dir, tmp_path).kernels(
        "decoder", seq=4, past=2, runtime=get_runtime("tensorrt")
    )
    assert rebuilt == first
    assert json.loads(files[0].read_text())["key"]  # rewritten whole


def test_cache_dir_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("ORIN_EMU_CACHE", str(tmp_path / "c"))
    assert default_dir() == tmp_path / "c" and DiskCache().directory == tmp_path / "c"
    monkeypatch.delenv("ORIN_EMU_CACHE")
    assert default_dir() == Path.home() / ".cache" / "orin_emu"


def test_from_onnx_single_segment(tmp_path):
    path = tmp_path / "g.onnx"
    onnx.save(matmul_model(seq_param="seq"), path)
    m = SegmentedModel.from_onnx(path, cache=DiskCache(tmp_path / "cache"))
    assert [s.name for s in m.manifest.segments] == ["single"]
    (k,) = m.kernels("single", seq=7, runtime=get_runtime("tensorrt"))
    assert k.gemm_mnk == (7, 16, 32) and k.weight_bytes == 32 * 16 * 2
    (q,) = m.kernels(
        "single", seq=7, runtime=get_runtime("tensorrt"), precision=get_format("w4a16")
    )
    assert q.weight_bytes == 32 * 16 // 2 + 16 * 2


def bad_manifest(export_dir, tmp_path, **change):
    manifest = json.loads((export_dir / "manifest.json").read_text())
    seg_change = change.pop("segment", None)
    manifest.update(change)
    if seg_change:
        manifest["segments"][1].update(seg_change)
    folder = tmp_path / "bad"
    folder.mkdir(exist_ok=True)
    for f in export_dir.glob("*.onnx"):
        (folder / f.name).write_bytes(f.read_bytes())
    write_manifest(folder, {k: v for k, v in manifest.items() if k != "graphs"})
    return folder


@pytest.mark.parametrize(
    "change,message",
    [
        ({"format": "other/2"}, "format must be"),
        ({"num_layers": 0}, "num_layers"),
        ({"exit_layers": [4]}, r"exit_layers: 4 outside 1\.\.3"),
        ({"precision": "int3"}, "precision 'int3'"),
        (
            {"segment": {"onnx": "../decoder.onnx"}},
            r"segments\[1\]\.onnx: '\.\./decoder\.onnx' leaves",
        ),
        ({"segment": {"onnx": "absent.onnx"}}, "not found"),
        ({"segment": {"role": "encoder"}}, r"segments\[1\]\.role: 'encoder'"),
        ({"segment": {"layers": [0, 1]}}, r"layers: 0 outside 1\.\.4"),
        ({"segment": {"name": "vision"}}, "duplicate segment name"),
    ],
)
def test_manifest_errors(export_dir, tmp_path, change, message):
    with pytest.raises(EmuError, match=message):
        SegmentedModel.load(bad_manifest(export_dir, tmp_path, **change))


def test_bad_calls(export_dir, tmp_path):
    m = load(export_dir, tmp_path)
    with pytest.raises(EmuError, match="unknown segment 'nope'"):
        m.kernels("nope", seq=1, runtime=get_runtime("tensorrt"))
    with pytest.raises(EmuError, match="seq must be"):
        m.kernels("decoder", seq=0, runtime=get_runtime("tensorrt"))
    with pytest.raises(EmuError, match="unknown nf4_kernel 'magic'"):
        m.kernels("decoder", seq=1, runtime=get_runtime("tensorrt"), nf4_kernel="magic")
    with pytest.raises(EmuError, match="manifest not found"):
        SegmentedModel.load(tmp_path / "nowhere")
    (tmp_path / "m.json").write_text("{not json")
    with pytest.raises(EmuError, match="not valid JSON"):
        SegmentedModel.load(tmp_path / "m.json")


def test_a_folder_is_an_export_only_with_its_graph_hashes(export_dir, tmp_path, capsys):
    """A manifest without hashes is what a kill between an exporter's writes left (graphs
    plus a manifest missing its last additions): refused, as is a graph changed since."""
    folder = bad_manifest(export_dir, tmp_path)
    data = json.loads((folder / "manifest.json").read_text())
    del data["graphs"]
    (folder / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(EmuError, match="no 'graphs'.*export it again"):
        SegmentedModel.load(folder)
    from edgenav.cli import main

    argv = ["emulate", "--onnx", str(folder), "--profile", "jetson-agx-orin-64gb",
            "--workload", "single-pass", "--steps", "2"]  # fmt: skip
    assert main(argv) == 2
    assert capsys.readouterr().err.count("\n") == 1
    folder = bad_manifest(export_dir, tmp_path)
    onnx.save(matmul_model(k=D, n=101, seq_param="seq"), folder / "lm_head.onnx")  # valid, other
    with pytest.raises(EmuError, match=r"graphs\['lm_head.onnx'\].*not the graph"):
        SegmentedModel.load(folder)


def test_shipped_decode_graphs_carry_their_hashes():
    import orin_emu

    for folder in (Path(orin_emu.__file__).parent / "data" / "decode_graphs").iterdir():
        assert set(SegmentedModel.load(folder).manifest.graphs) == {
            "decoder.onnx",
            "embed.onnx",
            "lm_head.onnx",
        }
