"""The navigation LAM: ARCH's Prismatic/OpenVLA model with an action space of four and exits.

Inputs per step (Habitat observation keys, batched: a vectorised env stacks them on axis 0):
- ``rgb`` uint8 [B, H, W, 3] and ``depth`` float32 [B, H, W, 1] (already in [0, 1]) at the env's
  160x120. They are stacked as channels (RGB-D when the vision config has 4 input channels, RGB
  only when it has 3, as OpenVLA-7B does), resized bilinearly (antialiased) to the ViT's square
  input WITHOUT cropping, so the whole 79 deg HFOV is kept (objects at the image edge matter for
  search; the aspect squeeze is a fixed warp the model learns), then mapped to [-1, 1].
- ``objectgoal`` int64 [B, 1]: the goal category, as one prompt token.
- ``egomap`` uint8 [B, S, S, C]: the agent's egocentric map (``edgenav.env.egomap``: local
  and global scales of explored / obstacle / visited / colour / height, built from depth, rgb,
  gps and compass), the LAM's memory. It has its own small ViT tower (``MAP_TOWER``) whose
  pooled tokens follow the frame's: a multi-room search needs to know where it has been and
  what it has seen, which neither the current frame nor a few past actions tell.
- No action history. An earlier prompt carried the last four actions as one token; the student
  learned to repeat its previous action (the copycat shortcut of behaviour cloning: the expert's
  next action equals its last most of the time). Measured on DAgger states: dropping the history
  changed 60% of its actions and its accuracy fell 0.61 -> 0.38, dropping the map only
  0.61 -> 0.59, and in closed loop it walked into walls for hundreds of steps (val SR 0.025).
  The map's visited trail is the memory instead.
Prompt tokens sit at the top of the vocabulary (as OpenVLA's action tokens do): BOS, goal. The
sequence is [frame tokens; map tokens; BOS, goal], one KV-free pass per step.

Output: logits over (STOP, FORWARD, LEFT, RIGHT) from an exit head after any of ``exit_layers``
or from the final head (backbone final norm + the same 2-layer MLP). The 32k-vocabulary lm_head
of OpenVLA is removed: four discrete actions need no token de-tokenisation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from edgenav.arch.config import ProjectorConfig, ViTConfig, VLAConfig, load_arch
from edgenav.arch.llama import RMSNorm
from edgenav.arch.vla import PrismaticVLA
from edgenav.env.egomap import EgoMapConfig
from edgenav.errors import EdgeNavError
from edgenav.model.exits import DEFAULT_EXIT_LAYERS, ActionHead, check_exit_layers
from edgenav.model.policies import DecisionLog, ExitPolicy, PolicyStep

NUM_CATEGORIES = 6  # HM3D ObjectNav: chair, bed, plant, toilet, tv_monitor, sofa
HISTORY = 4  # the executed actions an agent keeps (observation ``prev_actions``); not a model input
PROMPT_TOKENS = 2  # BOS, goal
BOS = 1  # Llama's BOS id
NAV_TOKENS = NUM_CATEGORIES  # goal ids at the top of the vocabulary
EGOMAP = EgoMapConfig()  # the map the LAM is built for (the env's default map)
# Small at every scale: the map is a coarse, low-entropy image. 4 x 4-cell patches, merged 4 x 4
# into 4 tokens (Qwen2-VL's concat merger): with 8-cell patches pooled 2 x 2 the agent sat on the
# corner of four patches and the student learned nothing from the map (val accuracy with the map
# zeroed unchanged); with 4-cell patches a map-only student reaches 0.94 on held-out expert steps
# after 100 steps (a small CNN: 0.98), the same 4 prefill tokens either way.
MAP_TOWER = ViTConfig(
    hidden_size=64, num_hidden_layers=2, num_attention_heads=2, intermediate_size=256,
    image_size=EGOMAP.size, patch_size=4, num_channels=EGOMAP.channels, pool_grid=2,
    pool_mode="concat", name="egomap-vit",
)  # fmt: skip


def lam_config(cfg: VLAConfig) -> VLAConfig:
    """The architecture with the LAM's map tower attached (unless it declares its own)."""
    if cfg.map_vision is not None:
        return cfg
    proj = ProjectorConfig("gelu-mlp", MAP_TOWER.out_dim, cfg.text.hidden_size)
    return dataclasses.replace(cfg, map_vision=MAP_TOWER, map_projector=proj)


def prompt_ids(objectgoal: Tensor, vocab_size: int) -> Tensor:
    """[B, PROMPT_TOKENS] token ids: BOS, goal token (top of the vocabulary)."""
    goal = objectgoal.reshape(-1).long()
    if ((goal < 0) | (goal >= NUM_CATEGORIES)).any():
        raise EdgeNavError(f"objectgoal {goal.tolist()} outside 0..{NUM_CATEGORIES - 1}")
    bos = torch.full_like(goal, BOS)
    return torch.stack([bos, vocab_size - NAV_TOKENS + goal], 1)


def frame_uint8(rgb: Tensor, depth: Tensor, image_size: int, channels: int) -> Tensor:
    """[B, H, W, 3] uint8 + [B, H, W, 1] float -> [B, S, S, channels] uint8: the resized frame
    a host sends the accelerator (depth in 1/255 steps of the 4.5 m range, ~1.8 cm). Storing
    exactly this lets training see the bytes evaluation feeds."""
    if channels not in (3, 4):
        raise EdgeNavError(f"vision encoder has {channels} input channels; the LAM feeds 3 or 4")
    x = rgb.float() / 255.0
    if channels == 4:
        x = torch.cat([x, depth.float()], dim=-1)
    x = x.permute(0, 3, 1, 2)
    x = F.interpolate(x, size=(image_size, image_size), mode="bilinear", antialias=True)
    return (x.clamp(0, 1) * 255.0).round().to(torch.uint8).permute(0, 2, 3, 1)


def image_tensor(image: Tensor) -> Tensor:
    """[B, S, S, C] uint8 -> [B, C, S, S] float32 in [-1, 1] (frames and maps alike)."""
    return image.float().permute(0, 3, 1, 2) * (2.0 / 255.0) - 1.0


@dataclass
class NavInput:
    """One step's host-preprocessed inputs, batched: what the policy sees (and datasets keep)."""

    frame: Tensor  # uint8 [B, S, S, C]: RGB-D resized to the ViT input
    egomap: Tensor  # uint8 [B, M, M, C']: the egocentric map
    ids: Tensor  # int64 [B, PROMPT_TOKENS]: BOS, goal, previous actions

    def tensors(self, dtype: torch.dtype = torch.float32) -> tuple[Tensor, Tensor, Tensor]:
        """(pixels, prompt ids, map): the arguments of ``NavLAM.forward`` / ``act``."""
        return image_tensor(self.frame).to(dtype), self.ids, image_tensor(self.egomap).to(dtype)


def _as_batch(value, dtype) -> Tensor:
    return torch.as_tensor(np.asarray(value), dtype=dtype)


class NavLAM(PrismaticVLA):
    """PrismaticVLA + navigation prompt + exit heads; ``act`` really stops at the exit layer."""

    def __init__(self, cfg: VLAConfig, exit_layers: Sequence[int] = DEFAULT_EXIT_LAYERS):
        super().__init__(cfg)
        text = cfg.text
        if text.vocab_size <= NAV_TOKENS + BOS:
            raise EdgeNavError(f"vocab_size={text.vocab_size} too small for the nav prompt")
        self.exit_layers = check_exit_layers(exit_layers, text.num_hidden_layers)
        del self.lm_head  # replaced by the 4-action heads
        d = text.hidden_size
        self.exits = nn.ModuleList(
            ActionHead(d, RMSNorm(d, text.rms_norm_eps)) for _ in self.exit_layers
        )
        self.final_head = ActionHead(d, nn.Identity())  # behind backbone.norm

    @property
    def num_layers(self) -> int:
        return self.config.text.num_hidden_layers

    @property
    def seq_len(self) -> int:
        return self.config.vision_tokens + PROMPT_TOKENS

    def prepare(self, obs: Mapping) -> tuple[Tensor, Tensor, Tensor]:
        """Habitat observations (batched, numpy or torch) -> (pixels, prompt ids, map)."""
        return self.preprocess(obs).tensors(self._dtype)

    def preprocess(self, obs: Mapping) -> NavInput:
        """Habitat observations (batched, numpy or torch) -> the uint8 step inputs."""
        keys = ("rgb", "depth", "egomap", "objectgoal")
        missing = [k for k in keys if k not in obs]
        if missing:
            raise EdgeNavError(f"observation lacks {missing} (keys: {sorted(obs)})")
        rgb = _as_batch(obs["rgb"], torch.uint8)
        if rgb.dim() == 3:  # one unbatched observation
            obs = {k: np.asarray(v)[None] for k, v in obs.items()}
            rgb = _as_batch(obs["rgb"], torch.uint8)
        depth = _as_batch(obs["depth"], torch.float32)
        if rgb.dim() != 4 or rgb.shape[-1] != 3 or depth.shape[:3] != rgb.shape[:3]:
            raise EdgeNavError(f"rgb {list(rgb.shape)} / depth {list(depth.shape)}: need BxHxWx3/1")
        vision = self.config.vision[0]
        frame = frame_uint8(rgb, depth, vision.image_size, vision.num_channels)
        ids = prompt_ids(_as_batch(obs["objectgoal"], torch.int64), self.config.text.vocab_size)
        egomap = _as_batch(obs["egomap"], torch.uint8)
        m = self.config.map_vision
        if egomap.shape[1:] != (m.image_size, m.image_size, m.num_channels):
            raise EdgeNavError(
                f"egomap {list(egomap.shape)}: the LAM's map tower takes "
                f"[B, {m.image_size}, {m.image_size}, {m.num_channels}]"
            )
        return NavInput(frame, egomap, ids)

    @property
    def _dtype(self) -> torch.dtype:
        return self.backbone.norm.weight.dtype

    def _segments(self) -> list[tuple[int, int]]:
        """Decoder layer ranges [start, end) between consecutive decision points."""
        bounds = [0, *self.exit_layers, self.num_layers]
        return list(zip(bounds, bounds[1:], strict=False))

    def _head(self, k: int, hidden: Tensor) -> Tensor:
        last = hidden[:, -1]
        if k < len(self.exits):
            return self.exits[k](last)
        return self.final_head(self.backbone.norm(last))

    def forward(self, pixels: Tensor, input_ids: Tensor, egomap: Tensor) -> Tensor:
        """Full depth, every head: logits [B, K + 1, 4] (exits in order, then final)."""
        h = self.embed(pixels, input_ids, egomap)
        cos, sin = self.backbone.rope(h.shape[1], 0, 1, h.dtype)
        logits = []
        for k, (start, end) in enumerate(self._segments()):
            h, _ = self.backbone.run_layers(h, cos, sin, start, end)
            logits.append(self._head(k, h))
        return torch.stack(logits, 1)

    @torch.no_grad()
    def act(self, obs: Mapping | tuple[Tensor, Tensor], policy: ExitPolicy) -> PolicyStep:
        """One KV-free step for a batch; samples that exit leave the batch, so the layers after
        their exit are never run for them (and not at all once every sample has exited)."""
        pixels, ids, egomap = self.prepare(obs) if isinstance(obs, Mapping) else obs
        h = self.embed(pixels, ids, egomap)
        cos, sin = self.backbone.rope(h.shape[1], 0, 1, h.dtype)
        log = DecisionLog(h.shape[0], [*self.exit_layers, self.num_layers])
        alive, prev = torch.arange(h.shape[0]), None
        for k, (start, end) in enumerate(self._segments()):
            h, _ = self.backbone.run_layers(h, cos, sin, start, end)
            logits = self._head(k, h)
            keep = log.record(policy, k, alive, logits, prev)
            if not keep.any():
                break
            if not keep.all():
                h = h[keep]
            alive, prev = alive[keep], logits[keep]
        return log.result()


def build_lam(
    arch: str | VLAConfig = "nano",
    exit_layers: Sequence[int] = DEFAULT_EXIT_LAYERS,
    seed: int = 0,
    device: str | torch.device = "cpu",
) -> NavLAM:
    """A freshly initialised LAM (seeded); on ``meta`` for 7B-scale weightless export."""
    cfg = load_arch(arch) if isinstance(arch, str) else arch
    if not isinstance(cfg, VLAConfig):
        raise EdgeNavError(f"arch {cfg.name!r} is a language model, the LAM needs a VLA config")
    cfg = lam_config(cfg)
    with torch.random.fork_rng(), torch.device(device):
        torch.manual_seed(seed)  # nn.Module init draws from the (forked) global generator
        return NavLAM(cfg, exit_layers).eval()


def random_observations(cfg: VLAConfig, batch: int, seed: int = 0, hw=(120, 160)) -> dict:
    """Env-shaped observations (Habitat keys and dtypes) for tests and calibration."""
    rng = np.random.default_rng(seed)
    h, w = hw
    m = lam_config(cfg).map_vision
    return {
        "rgb": rng.integers(0, 256, (batch, h, w, 3), dtype=np.uint8),
        "depth": rng.random((batch, h, w, 1), dtype=np.float32),
        "egomap": rng.integers(
            0, 256, (batch, m.image_size, m.image_size, m.num_channels), dtype=np.uint8
        ),  # fmt: skip
        "objectgoal": rng.integers(0, NUM_CATEGORIES, (batch, 1), dtype=np.int64),
        "prev_actions": rng.integers(-1, 4, (batch, HISTORY), dtype=np.int64),
    }
