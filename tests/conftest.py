"""Hermetic caches: tests never read or write the user's ~/.cache (a warm cache there would also
hide how long a fresh machine takes). ``char_device`` gives output-path tests a device target."""

import os
import stat
from pathlib import Path

import pytest


@pytest.fixture(scope="session", autouse=True)
def _private_caches(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("EDGENAV_CACHE", str(tmp_path_factory.mktemp("edgenav-cache")))
    mp.setenv("ORIN_EMU_CACHE", str(tmp_path_factory.mktemp("orin-emu-cache")))
    yield
    mp.undo()


@pytest.fixture
def char_device(tmp_path):
    """A private clone of /dev/null or /dev/full (mknod, where allowed), else the real device:
    the old replace-by-rename would turn a root user's real device into a regular file."""

    def make(name: str, minor: int):
        clone = tmp_path / name
        try:
            os.mknod(clone, stat.S_IFCHR | 0o666, os.makedev(1, minor))
            return clone
        except PermissionError:
            return Path("/dev") / name  # not root: nobody can replace it, so it is safe

    return make
