"""Run an exported weighted LAM segment by segment in onnxruntime (the export's own check).

The host side does what a deployment runtime does between graphs: concatenate vision tokens
and prompt embeddings, compute the rotary tables, pick the last token for the heads.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from edgenav.errors import EdgeNavError
from edgenav.model.lam import NavLAM
from edgenav.quant.onnx_ops import cpu_session


class OrtLAM:
    """All heads' logits [B, K + 1, 4] from the graphs in an export folder (CPU provider)."""

    def __init__(self, export_dir: str | Path):
        root = Path(export_dir)
        self.manifest = json.loads((root / "manifest.json").read_text())
        self.sessions = {
            seg["name"]: cpu_session(str(root / seg["onnx"])) for seg in self.manifest["segments"]
        }
        self.order = self.manifest["order"]
        self.roles = {s["name"]: s["role"] for s in self.manifest["segments"]}

    def _run(self, name: str, **feeds: np.ndarray) -> list[np.ndarray]:
        return self.sessions[name].run(None, feeds)

    def logits(
        self, lam: NavLAM, pixels: torch.Tensor, ids: torch.Tensor, egomap: torch.Tensor
    ) -> torch.Tensor:
        """``lam`` supplies only the rotary tables and shapes (host-side constants)."""
        cos, sin = (t.numpy() for t in lam.backbone.rope(lam.seq_len))
        text = lam.config.text
        empty = np.zeros((1, text.num_key_value_heads, 0, text.head_dim), np.float32)
        rows = []
        for i in range(pixels.shape[0]):
            vis = self._run("vision", pixels=pixels[i : i + 1].numpy(),
                            egomap=egomap[i : i + 1].numpy())[0]  # fmt: skip
            emb = self._run("embed", input_ids=ids[i : i + 1].numpy())[0]
            h = np.concatenate([vis, emb], axis=1)
            heads = []
            for name in self.order[2:]:
                if self.roles[name] == "decoder":
                    h = self._run(name, hidden=h, cos=cos, sin=sin, past_key=empty,
                                  past_value=empty)[0]  # fmt: skip
                else:
                    heads.append(self._run(name, last_hidden=h[:, -1])[0][0])
            rows.append(np.stack(heads))
        if not rows:
            raise EdgeNavError("OrtLAM.logits: empty batch")
        return torch.from_numpy(np.stack(rows))
