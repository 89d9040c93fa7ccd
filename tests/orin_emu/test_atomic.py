import errno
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


def test_symlink_is_followed_not_replaced(tmp_path):
    real = atomic_write(tmp_path / "real.json", "old")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    atomic_write(link, "new")
    assert link.is_symlink() and real.read_text() == "new"


def test_fifo_is_written_through(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)  # a reader, so opening for write works
    try:
        atomic_write(fifo, b"through the pipe")
        assert os.read(reader, 100) == b"through the pipe"
    finally:
        os.close(reader)
    assert stat.S_ISFIFO(fifo.stat().st_mode)


def test_devices_are_written_through_and_a_full_disk_is_reported(char_device):
    null, full = char_device("null", 3), char_device("full", 7)
    assert atomic_write(null, b"discarded") == null and stat.S_ISCHR(null.stat().st_mode)
    with pytest.raises(OSError) as err:
        atomic_write(full, b"x" * 10_000)
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(full)
    assert stat.S_ISCHR(full.stat().st_mode)


def test_write_errors_name_the_target_not_the_temp_file(tmp_path):
    target = tmp_path / "no" / "such" / "f"
    with pytest.raises(FileNotFoundError) as err:
        atomic_write(target, "x")
    assert err.value.filename == str(target)


def test_stale_temps_of_a_killed_writer_are_removed(tmp_path):
    from orin_emu.atomic import remove_stale_temps

    stale = tmp_path / ".decoder.onnx.0123456789ab.tmp"
    stale.write_bytes(b"half")
    other = tmp_path / ".decoder.onnx.notmine.tmp"
    other.write_bytes(b"someone else's")
    remove_stale_temps(tmp_path, ["decoder.onnx"])
    assert not stale.exists() and other.exists()
