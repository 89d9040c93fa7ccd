"""Prismatic / OpenVLA: vision encoder(s) -> projector -> Llama backbone -> lm_head.

The token sequence is [vision tokens; map tokens; prompt tokens] (map tokens only when the
config has a map tower: a second image, e.g. a navigation agent's egocentric map, with its own
encoder and projector). (OpenVLA puts the BOS token before the
patches; the compute is the same, only the position of one token differs.) Each encoder gets the
same pixels here; per-tower normalisation (OpenVLA feeds two differently normalised copies) is
host-side preprocessing, not part of the graph.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from edgenav.arch.config import ProjectorConfig, VLAConfig
from edgenav.arch.llama import KVCache, LlamaBackbone, make_lm_head, softcap
from edgenav.arch.vit import ViTEncoder


class Projector(nn.Module):
    """A chain of linears with GELU between them (OpenVLA's fc1, act_fn1, fc2, act_fn2, fc3)."""

    def __init__(self, cfg: ProjectorConfig):
        super().__init__()
        dims = cfg.dims
        self.depth = len(dims) - 1
        for i, (a, b) in enumerate(zip(dims, dims[1:], strict=False), start=1):
            setattr(self, f"fc{i}", nn.Linear(a, b))
            if i < self.depth:
                setattr(self, f"act_fn{i}", nn.GELU())

    def forward(self, x: Tensor) -> Tensor:
        for i in range(1, self.depth + 1):
            x = getattr(self, f"fc{i}")(x)
            if i < self.depth:
                x = getattr(self, f"act_fn{i}")(x)
        return x


class PrismaticVLA(nn.Module):
    """``vision`` (encoders), ``projector``, ``backbone`` (LlamaBackbone), ``lm_head``.

    Build it on ``torch.device("meta")`` (``with torch.device("meta"): PrismaticVLA(cfg)``) to
    get a 7B-scale model without allocating weights, for weightless export.
    """

    def __init__(self, cfg: VLAConfig):
        super().__init__()
        self.config = cfg
        self.vision = nn.ModuleList(ViTEncoder(v) for v in cfg.vision)
        self.projector = Projector(cfg.projector)
        if cfg.map_vision is not None:
            self.map_vision = ViTEncoder(cfg.map_vision)
            self.map_projector = Projector(cfg.map_projector)
        self.backbone = LlamaBackbone(cfg.text)
        self.lm_head = make_lm_head(cfg.text, self.backbone)

    def vision_tokens(self, pixels: Tensor, egomap: Tensor | None = None) -> Tensor:
        """pixels [B, C, H, W] (+ map [B, C', H', W']) -> tokens [B, vision_tokens, hidden]."""
        tokens = self.projector(torch.cat([enc(pixels) for enc in self.vision], dim=-1))
        if self.config.map_vision is None:
            return tokens
        return torch.cat([tokens, self.map_projector(self.map_vision(egomap))], dim=1)

    def embed(self, pixels: Tensor, input_ids: Tensor, egomap: Tensor | None = None) -> Tensor:
        """The backbone's input sequence [vision tokens; map tokens; prompt tokens]."""
        vision = self.vision_tokens(pixels, egomap)
        return torch.cat([vision, self.backbone.embed(input_ids)], 1)

    def forward(
        self, pixels: Tensor, input_ids: Tensor, cache: KVCache | None = None
    ) -> tuple[Tensor, KVCache]:
        """Full depth: next-token logits of the last position [B, vocab] and the cache."""
        hidden, cache = self.backbone(inputs_embeds=self.embed(pixels, input_ids), cache=cache)
        logits = self.lm_head(hidden[:, -1])
        return softcap(logits, self.config.text.final_logit_softcapping), cache
