"""ONNX export of architectures as segment graphs for orin_emu (see ``segments``)."""

from edgenav.export.segments import ExportContext, Segment, export_segments

__all__ = ["ExportContext", "Segment", "export_segments"]
