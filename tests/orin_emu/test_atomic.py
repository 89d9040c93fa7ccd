import os
import stat

import numpy as np
import pytest

from orin_emu.atomic import atomic_path, atomic_write


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def mode(path):
    return stat.S_IMODE(path.stat().st_mode)


def test_written_file_gets_umask_default_mode(tmp_path, umask_022):
    out = atomic_write(tmp_path / "manifest.json", '{"a": 1}\n')
    assert out.read_text() == '{"a": 1}\n' and mode(out) == 0o644
    with atomic_path(tmp_path / "w.bin") as tmp:
        tmp.write_bytes(b"\x00\x01")
    assert mode(tmp_path / "w.bin") == 0o644
    os.umask(0o077)
    assert mode(atomic_write(tmp_path / "private", b"x")) == 0o600  # the umask decides


def test_failure_keeps_old_file_and_leaves_no_temp(tmp_path):
    target = atomic_write(tmp_path / "scene.npz", b"old")
    with pytest.raises(RuntimeError, match="boom"), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("boom")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.npz"]


def test_suffix_kept_for_format_inferring_writers(tmp_path):
    target = tmp_path / "scene.npz"
    with atomic_path(target, suffix=".tmp.npz") as tmp:
        assert tmp.parent == tmp_path and tmp.name.endswith(".tmp.npz") and tmp.exists()
        np.savez_compressed(tmp, x=np.arange(3))  # numpy would append .npz to any other name
    with np.load(target) as data:
        np.testing.assert_array_equal(data["x"], np.arange(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.npz"]


def test_temp_prefix_and_missing_folder(tmp_path):
    with atomic_path(tmp_path / "k.json", prefix=".tmp-", suffix=".json") as tmp:
        assert tmp.name.startswith(".tmp-") and tmp.name.endswith(".json")
    with atomic_path(tmp_path / "k.json") as tmp:
        assert tmp.name.startswith(".k.json.") and tmp.name.endswith(".tmp")
    with pytest.raises(FileNotFoundError):
        atomic_write(tmp_path / "no" / "such" / "f", "x")


def test_toolkit_writers_leave_readable_files(tmp_path, umask_022):
    from edgenav.model.policies import write_depth_trace
    from orin_emu.cache import DiskCache
    from orin_emu.chrome_trace import write_trace

    cache = DiskCache(tmp_path / "cache")
    cache.put("ab" * 8, {"v": 1})
    outs = [
        write_trace(tmp_path / "t" / "trace.json", []),
        write_depth_trace(tmp_path / "depth.txt", [1, 2]),
        cache.path("ab" * 8),
    ]
    assert [mode(p) for p in outs] == [0o644] * 3
    assert cache.get("ab" * 8) == {"v": 1}
