"""A pre-norm ViT encoder in timm's layout (DINOv2 and SigLIP towers of Prismatic/OpenVLA).

Parameter names follow timm's VisionTransformer (``patch_embed.proj``, ``blocks.N.attn.qkv``,
``blocks.N.ls1.gamma`` ...), the library OpenVLA's vision towers come from. Only the blocks up to
the feature layer are built: Prismatic reads the second-to-last block's patch tokens, so the last
block, the final norm and any pooling head never influence the output.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from edgenav.arch.config import ViTConfig
from edgenav.arch.llama import attention

ACTIVATIONS = {"gelu": lambda: nn.GELU(), "gelu_pytorch_tanh": lambda: nn.GELU(approximate="tanh")}


class LayerScale(nn.Module):
    """Per-channel residual gain (DINOv2 initialises it at 1e-5)."""

    def __init__(self, dim: int, init: float = 1e-5):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class ViTAttention(nn.Module):
    def __init__(self, cfg: ViTConfig):
        super().__init__()
        self.num_heads = cfg.num_attention_heads
        self.qkv = nn.Linear(cfg.hidden_size, 3 * cfg.hidden_size, bias=cfg.qkv_bias)
        self.proj = nn.Linear(cfg.hidden_size, cfg.hidden_size)

    def forward(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        qkv = self.qkv(x).view(b, n, 3, self.num_heads, d // self.num_heads)
        qkv = qkv.permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # not unbind(): it exports as an ONNX sequence op
        return self.proj(attention(q, k, v).transpose(1, 2).reshape(b, n, d))


class ViTMLP(nn.Module):
    def __init__(self, cfg: ViTConfig):
        super().__init__()
        self.fc1 = nn.Linear(cfg.hidden_size, cfg.intermediate_size)
        self.act = ACTIVATIONS[cfg.hidden_act]()
        self.fc2 = nn.Linear(cfg.intermediate_size, cfg.hidden_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class ViTBlock(nn.Module):
    def __init__(self, cfg: ViTConfig):
        super().__init__()
        d, eps = cfg.hidden_size, cfg.layer_norm_eps
        self.norm1 = nn.LayerNorm(d, eps=eps)
        self.attn = ViTAttention(cfg)
        self.ls1 = LayerScale(d) if cfg.layerscale else nn.Identity()
        self.norm2 = nn.LayerNorm(d, eps=eps)
        self.mlp = ViTMLP(cfg)
        self.ls2 = LayerScale(d) if cfg.layerscale else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, cfg: ViTConfig):
        super().__init__()
        p = cfg.patch_size
        self.proj = nn.Conv2d(cfg.num_channels, cfg.hidden_size, kernel_size=p, stride=p)

    def forward(self, pixels: Tensor) -> Tensor:
        return self.proj(pixels).flatten(2).transpose(1, 2)


class ViTEncoder(nn.Module):
    """pixels [B, C, H, W] -> patch features [B, num_tokens, hidden] of ``cfg.feature_layer``
    (``num_patches``, or the ``pool_grid`` x ``pool_grid`` average-pooled grid).

    The position embedding covers the patches only and prefix tokens (CLS, registers) are
    appended after it, as in timm's ``no_embed_class`` DINOv2-reg and SigLIP (no CLS); prefix
    tokens attend with the patches but are dropped from the output.
    """

    def __init__(self, cfg: ViTConfig):
        super().__init__()
        self.config = cfg
        d = cfg.hidden_size
        self.patch_embed = PatchEmbed(cfg)
        self.pos_embed = nn.Parameter(torch.randn(1, cfg.num_patches, d) * 0.02)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d)) if cfg.class_token else None
        self.reg_token = (
            nn.Parameter(torch.zeros(1, cfg.register_tokens, d)) if cfg.register_tokens else None
        )
        self.blocks = nn.ModuleList(ViTBlock(cfg) for _ in range(cfg.used_layers))

    def forward(self, pixels: Tensor) -> Tensor:
        x = self.patch_embed(pixels) + self.pos_embed
        prefix = [
            t.expand(x.shape[0], -1, -1) for t in (self.cls_token, self.reg_token) if t is not None
        ]
        x = torch.cat([*prefix, x], dim=1)
        for block in self.blocks:
            x = block(x)
        return self._pool(x[:, self.config.num_prefix_tokens :])

    def _pool(self, x: Tensor) -> Tensor:
        """Merge the square patch grid to ``pool_grid`` x ``pool_grid`` tokens: the mean of
        each k x k block, or its k*k features concatenated (Qwen2-VL's patch merger)."""
        g = self.config.pool_grid
        if not g:
            return x
        b, n, d = x.shape
        k = int(round(n**0.5)) // g
        x = x.reshape(b, g, k, g, k, d)
        if self.config.pool_mode == "mean":
            return x.mean(dim=(2, 4)).reshape(b, g * g, d)
        return x.permute(0, 1, 3, 2, 4, 5).reshape(b, g * g, k * k * d)
