"""ONNX export of architectures as segment graphs for orin_emu (see ``segments``).

The names below load on first use (PEP 562), so the torch-free parts (``options``: what an
export is and whether it is cached) can be imported without torch.
"""

from __future__ import annotations

import importlib

__all__ = ["ExportContext", "ExportOptions", "Segment", "export_segments"]
_HOME = {"ExportContext": "segments", "Segment": "segments", "export_segments": "segments",
         "ExportOptions": "options"}  # fmt: skip


def __getattr__(name: str):
    if name not in _HOME:
        raise AttributeError(f"module 'edgenav.export' has no attribute {name!r}")
    return getattr(importlib.import_module(f"edgenav.export.{_HOME[name]}"), name)
