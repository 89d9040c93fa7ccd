"""Hermetic caches: tests never read or write the user's ~/.cache (a warm cache there would also
hide how long a fresh machine takes)."""

import pytest


@pytest.fixture(scope="session", autouse=True)
def _private_caches(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("EDGENAV_CACHE", str(tmp_path_factory.mktemp("edgenav-cache")))
    mp.setenv("ORIN_EMU_CACHE", str(tmp_path_factory.mktemp("orin-emu-cache")))
    yield
    mp.undo()
