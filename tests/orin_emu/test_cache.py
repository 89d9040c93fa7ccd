"""The kernel cache never prices from a damaged entry: it warns, rebuilds and overwrites it."""

from __future__ import annotations

import json
import warnings

import onnx
import pytest
from onnx import TensorProto, helper

from orin_emu.cache import DiskCache
from orin_emu.errors import EmuWarning
from orin_emu.runtime import get_runtime
from orin_emu.segments import SegmentedModel

TRT = get_runtime("tensorrt")


@pytest.fixture
def graph(tmp_path):
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT16, [64, 256])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT16, [64, 512])
    w = helper.make_tensor("w", TensorProto.FLOAT16, [256, 512], [0.0] * (256 * 512))
    nodes = [helper.make_node("MatMul", ["x", "w"], ["m"]), helper.make_node("Relu", ["m"], ["y"])]
    model = helper.make_model(
        helper.make_graph(nodes, "g", [x], [y], [w]), opset_imports=[helper.make_opsetid("", 17)]
    )
    path = tmp_path / "mm.onnx"
    onnx.save(model, path)
    return path


def priced(graph, cache_dir):
    model = SegmentedModel.from_onnx(graph, cache=DiskCache(cache_dir))
    return model.kernels("single", seq=1, runtime=TRT), model.weight_bytes(), model.fallback_ops()


def entries(cache_dir) -> dict[str, list]:
    """Cache files by what they hold: kernel lists, weight byte counts, fallback scans."""
    out = {"kernels": [], "weights": [], "fallback": []}
    for path in cache_dir.rglob("*.json"):
        value = json.loads(path.read_text())["value"]
        kind = "fallback" if isinstance(value, dict) else "weights"
        out["kernels" if isinstance(value, list) else kind].append(path)
    return out


def tamper(path, change) -> None:
    entry = json.loads(path.read_text())
    entry["value"] = change(entry["value"])
    path.write_text(json.dumps(entry))


def first_kernel(field, value):
    def change(kernels):
        kernels[0][field] = value
        return kernels

    return change


DAMAGE = {
    "empty-list": ("kernels", lambda ks: []),  # well-formed, wrong: a 1.8 ms step, not 237 ms
    "string-flops": ("kernels", first_kernel("flops", "lots")),
    "null-flops": ("kernels", first_kernel("flops", None)),
    "negative-bytes": ("kernels", first_kernel("bytes_read", -1.0)),
    "unknown-launch": ("kernels", first_kernel("launch_class", "warp-speed")),
    "negative-weights": ("weights", lambda n: -37_999 * 10**9),  # -37,999 GB, fits: true
    "string-weights": ("weights", lambda n: "big"),
    "short-fallback-pair": ("fallback", lambda v: {"fallback": [["node-without-op"]]}),
}


@pytest.mark.parametrize("kind, change", DAMAGE.values(), ids=DAMAGE)
def test_damaged_entries_are_rebuilt_with_a_warning(graph, tmp_path, kind, change):
    cache_dir = tmp_path / "cache"
    fresh = priced(graph, cache_dir)
    target = entries(cache_dir)[kind][0]
    tamper(target, change)
    with pytest.warns(EmuWarning, match=rf"{target}.*damaged.*rebuilding"):
        again = priced(graph, cache_dir)
    assert again == fresh
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the rebuilt entry is good again
        assert priced(graph, cache_dir) == fresh


@pytest.mark.parametrize("garbage", [b"", b"\xff\xfe not json", b"[1, 2]", b'{"key": "other"}'])
def test_unreadable_entries_are_misses_with_a_warning(tmp_path, garbage):
    cache = DiskCache(tmp_path)
    key = "ab" * 32
    cache.path(key).parent.mkdir(parents=True)
    cache.path(key).write_bytes(garbage)
    with pytest.warns(EmuWarning, match="damaged"):
        assert cache.get(key) is None
    assert DiskCache(tmp_path / "empty").get(key) is None  # absent: a plain miss


def test_cli_prices_a_damaged_cache_as_a_fresh_one_and_says_so_in_one_line(
    graph, tmp_path, monkeypatch, capsys
):
    from edgenav.cli import main

    monkeypatch.setenv("ORIN_EMU_CACHE", str(tmp_path / "cli-cache"))
    argv = ["emulate", "--onnx", str(graph), "--profile", "jetson-agx-orin-64gb",
            "--workload", "single-pass", "--steps", "5", "--no-thermal", "--json"]  # fmt: skip
    assert main(argv) == 0
    fresh = capsys.readouterr().out
    tamper(entries(tmp_path / "cli-cache")["kernels"][0], lambda ks: [])
    assert main(argv) == 0
    out, err = capsys.readouterr()
    assert out == fresh
    assert err.startswith("edgenav: warning: orin_emu cache entry") and err.count("\n") == 1
