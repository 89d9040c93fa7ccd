"""Hermetic caches: tests never read or write the user's ~/.cache (a warm cache there would also
hide how long a fresh machine takes). ``char_device`` gives output-path tests a device target,
``tiny_vla`` a VLA config that exports in seconds."""

import copy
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


TINY_VLA = {
    "model_type": "openvla",
    "name": "tiny-vla",
    "vision_configs": [
        {
            "name": "tiny-vit",
            "hidden_size": 32,
            "num_hidden_layers": 1,
            "num_attention_heads": 2,
            "intermediate_size": 64,
            "image_size": 32,
            "patch_size": 8,
            "num_channels": 3,
            "layer_norm_eps": 1e-6,
            "hidden_act": "gelu",
            "class_token": False,
            "feature_layer": -1,
            "qkv_bias": True,
        }
    ],
    "projector_config": {"type": "gelu-mlp", "input_dim": 32, "output_dim": 64},
    "text_config": {
        "model_type": "llama",
        "hidden_size": 64,
        "intermediate_size": 128,
        "num_hidden_layers": 4,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "vocab_size": 128,
        "max_position_embeddings": 256,
        "rms_norm_eps": 1e-5,
        "rope_theta": 10000.0,
        "tie_word_embeddings": False,
        "hidden_act": "silu",
    },
    "n_action_bins": 4,
}


@pytest.fixture(scope="session")
def tiny_vla():
    """``TINY_VLA`` (an HF-style config.json object), shared: derive with ``{**tiny_vla, ...}``."""
    return copy.deepcopy(TINY_VLA)
