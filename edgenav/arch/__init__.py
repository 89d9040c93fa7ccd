"""Architecture definitions: configs (HF-style JSON) and the torch modules built from them.

One definition is used by everything: training the nano model, the ONNX exports, and the
weightless 7B-scale graphs the emulator traces.
"""

from edgenav.arch.config import (
    LlamaConfig,
    ProjectorConfig,
    RopeScaling,
    ViTConfig,
    VLAConfig,
    list_archs,
    load_arch,
    segment_params,
    total_params,
)

__all__ = [
    "LlamaConfig",
    "ProjectorConfig",
    "RopeScaling",
    "ViTConfig",
    "VLAConfig",
    "list_archs",
    "load_arch",
    "segment_params",
    "total_params",
]
