"""Property tests (hypothesis) of the bad-input contract: whatever the CLI's numeric options,
whatever a profile, manifest, episode file or cache entry holds, the result is numbers that make
sense or one error line (exit 2) - never a traceback, never a number from a damaged file."""

from __future__ import annotations

import dataclasses
import gzip
import itertools
import json
import math
import shutil
import warnings
from pathlib import Path

import numpy as np
import onnx
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from onnx import TensorProto, helper

import orin_emu
from edgenav.cli import main
from edgenav.env.episodes import EpisodeDataset, generate_dataset
from edgenav.errors import EdgeNavError
from orin_emu.cache import DiskCache, kernels_to_json
from orin_emu.errors import EmuError, EmuWarning
from orin_emu.manifest import Manifest
from orin_emu.profile import PROFILES_DIR, load_profile
from orin_emu.runtime import get_runtime
from orin_emu.segments import SegmentedModel

SETTINGS = settings(
    max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
FRESH = itertools.count()  # a new file name per example (loaders cache by path)
JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),  # fmt: skip
    max_leaves=12,
)
NUMBER_TEXT = st.one_of(
    st.integers(0, 60).map(str),  # plausible values, so that runs happen too
    st.floats(0, 1).map(repr),
    st.integers(-(10**12), 10**12).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["nan", "-inf", "1e309", "0x10", "", " ", "1,2", "--", "0.5.5", "٣"]),
    st.text(max_size=6),
)


def one_error_line(err: str) -> bool:
    """``edgenav: error: ...`` (or argparse's ``edgenav emulate: error: ...``), one line."""
    return err.startswith("edgenav") and ": error: " in err and err.count("\n") == 1


def finite_numbers(value) -> bool:
    """Every number in a (nested) JSON value is finite."""
    if isinstance(value, dict):
        return all(finite_numbers(v) for v in value.values())
    if isinstance(value, list):
        return all(finite_numbers(v) for v in value)
    return not isinstance(value, float) or math.isfinite(value)


@pytest.fixture(scope="module")
def graph(tmp_path_factory):
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT16, [16, 64])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT16, [16, 64])
    w = helper.make_tensor("w", TensorProto.FLOAT16, [64, 64], [0.0] * 64 * 64)
    nodes = [helper.make_node("MatMul", ["x", "w"], ["m"]), helper.make_node("Relu", ["m"], ["y"])]
    path = tmp_path_factory.mktemp("graph") / "mm.onnx"
    onnx.save(helper.make_model(helper.make_graph(nodes, "g", [x], [y], [w]),
                                opset_imports=[helper.make_opsetid("", 17)]), path)  # fmt: skip
    return path


EMULATE_FLAGS = ["--steps", "--cpu-load", "--ambient-c", "--clock-cap", "--period-ms",
                 "--seed", "--prompt-tokens"]  # fmt: skip


@SETTINGS
@given(st.dictionaries(st.sampled_from(EMULATE_FLAGS), NUMBER_TEXT, min_size=1, max_size=3))
def test_emulate_numeric_options_give_numbers_or_one_line(graph, capsys, options):
    try:
        steps = int(options.get("--steps", "x"))  # as argparse reads it
    except ValueError:
        pass
    else:
        options["--steps"] = str(min(steps, 30))  # a valid count: keep the run short
    argv = ["emulate", "--onnx", str(graph), "--profile", "jetson-orin-nano-8gb",
            "--workload", "single-pass", "--json"]  # fmt: skip
    argv += [f"{flag}={value}" for flag, value in options.items()]
    try:
        code = main(argv)
    except SystemExit as stop:  # argparse's own errors
        code = stop.code
    out, err = capsys.readouterr()
    assert code in (0, 2), (argv, err)
    event(f"exit {code}")
    if code == 2:
        assert out == "" and one_error_line(err), (argv, err)
        return
    summary = json.loads(out)
    assert err == "" and finite_numbers({k: v for k, v in summary.items() if k != "timeline"})
    assert 0 < summary["latency_ms"]["min"] <= summary["latency_ms"]["p50"]
    assert summary["latency_ms"]["p99"] <= summary["latency_ms"]["max"]


TOML_VALUES = st.one_of(
    st.integers(-(10**9), 10**9).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(
        lambda f: (
            "nan" if math.isnan(f) else ("inf" if f > 0 else "-inf") if math.isinf(f) else repr(f)
        )
    ),
    st.sampled_from(['"text"', "true", "[1, 2]", "[]", "{}", "", "0", "-1"]),
)


@SETTINGS
@given(st.data())
def test_profile_loader_gives_a_valid_profile_or_one_error(tmp_path, data):
    text = (PROFILES_DIR / "jetson-orin-nano-8gb.toml").read_text()
    values = text.split("value = ")
    i = data.draw(st.integers(1, len(values) - 1))
    rest = values[i].split(",", 1) if values[i][:1] != "[" else values[i].split("],", 1)
    values[i] = data.draw(TOML_VALUES) + ("," + rest[1] if len(rest) > 1 else "")
    mutated = "value = ".join(values)
    if data.draw(st.booleans()):
        mutated = mutated[: data.draw(st.integers(0, len(mutated)))]  # or a truncated file
    path = tmp_path / f"p{next(FRESH)}.toml"
    path.write_text(mutated)
    try:
        profile = load_profile(path)
    except EmuError as err:
        assert "\n" not in str(err) and str(path) in str(err)
        return
    numbers = [v for v in dataclasses.asdict(profile).values() if isinstance(v, float | int)]
    assert all(math.isfinite(v) for v in numbers) and profile.dram_gb > profile.os_reserved_gb


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    source = Path(orin_emu.__file__).parent / "data" / "decode_graphs" / "llama-3.2-1b"
    folder = tmp_path_factory.mktemp("export") / "m"
    shutil.copytree(source, folder)
    return folder


@SETTINGS
@given(st.sampled_from(["num_layers", "tokens", "segments", "exit_layers", "precision",
                        "graphs", "format", "model"]), JSON)  # fmt: skip
def test_manifest_loader_gives_a_valid_manifest_or_one_error(export, tmp_path, key, value):
    folder = tmp_path / f"m{next(FRESH)}"
    shutil.copytree(export, folder)
    data = json.loads((folder / "manifest.json").read_text())
    data[key] = value
    (folder / "manifest.json").write_text(json.dumps(data))
    try:
        manifest, _ = Manifest.read(folder)
    except EmuError as err:
        assert "\n" not in str(err)
        return
    assert 1 <= manifest.num_layers and all(0 <= v for v in manifest.tokens.values())
    assert set(manifest.graphs) == {s.onnx for s in manifest.segments}


@SETTINGS
@given(st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), min_size=1, max_size=4))
def test_a_damaged_graph_is_never_priced(export, tmp_path, flips):
    folder = tmp_path / f"g{next(FRESH)}"
    shutil.copytree(export, folder)
    graph = folder / "embed.onnx"
    raw = bytearray(graph.read_bytes())
    for where, byte in flips:
        raw[int(where * (len(raw) - 1))] = byte
    if bytes(raw) == (export / "embed.onnx").read_bytes():
        return  # the flips wrote the bytes that were there
    graph.write_bytes(bytes(raw))
    with pytest.raises(EmuError, match="not the graph this manifest was written with"):
        Manifest.read(folder)


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    out = tmp_path_factory.mktemp("episodes")
    paths = generate_dataset(out, ("cluttered",), {"test": 1}, episodes_per_scene=3, seed=1)
    with gzip.open(paths["test"], "rt") as f:
        return out, json.load(f)


EPISODE_KEYS = ["start_position", "start_rotation", "object_category", "scene_id", "episode_id"]


@SETTINGS
@given(st.sampled_from(EPISODE_KEYS), JSON | st.lists(st.floats(), min_size=3, max_size=4))
def test_episode_loader_gives_valid_episodes_or_one_error(episodes, key, value):
    out, raw = episodes
    raw = json.loads(json.dumps(raw))
    raw["episodes"][1][key] = value
    path = out / f"e{next(FRESH)}.json.gz"
    path.write_bytes(gzip.compress(json.dumps(raw).encode()))
    try:
        dataset = EpisodeDataset(path)
    except EdgeNavError as err:
        assert "\n" not in str(err) and str(path) in str(err)
        return
    for ep in dataset.episodes:
        assert all(math.isfinite(v) for v in [*ep.start_position, *ep.start_rotation])
        assert dataset.scene(ep.scene_id).is_navigable(ep.start_position[0], ep.start_position[2])


@pytest.fixture(scope="module")
def cached(graph, tmp_path_factory):
    """A cache holding the graph's kernels, and those kernels."""
    folder = tmp_path_factory.mktemp("cache")
    model = SegmentedModel.from_onnx(graph, cache=DiskCache(folder))
    kernels = model.kernels("single", seq=1, runtime=get_runtime("tensorrt"))
    (entry,) = [p for p in folder.rglob("*.json") if isinstance(json.loads(p.read_text())["value"],
                                                                 list)]  # fmt: skip
    return folder, entry.relative_to(folder), kernels


@SETTINGS
@given(st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), min_size=1, max_size=4))
def test_a_cache_entry_read_back_is_the_original_or_a_miss(cached, tmp_path, flips):
    folder, entry, kernels = cached
    copy = tmp_path / f"c{next(FRESH)}"
    shutil.copytree(folder, copy)
    raw = bytearray((copy / entry).read_bytes())
    for where, byte in flips:
        raw[int(where * (len(raw) - 1))] = byte
    (copy / entry).write_bytes(bytes(raw))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EmuWarning)
        got = DiskCache(copy).kernels(entry.stem)
    assert got is None or got == kernels


@SETTINGS
@given(st.lists(JSON, max_size=3))
def test_schema_of_a_checksummed_entry_never_lets_a_bad_kernel_through(cached, tmp_path, junk):
    """A value that carries a valid checksum but not a kernel's fields, types or ranges."""
    _, _, kernels = cached
    value = kernels_to_json(kernels)
    value[0] = {**value[0], **dict(zip(("flops", "bytes_read", "gemm_mnk"), junk, strict=False))}
    cache = DiskCache(tmp_path / f"s{next(FRESH)}")
    cache.put("ab" * 32, json.loads(json.dumps(value)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EmuWarning)
        got = cache.kernels("ab" * 32)
    if got is not None:
        assert all(np.isfinite([k.flops, k.bytes_read]).all() and k.flops >= 0 for k in got)
