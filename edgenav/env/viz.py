"""Looking at episodes: a top-down map PNG and a GIF of map + agent camera side by side.

The map is drawn once with matplotlib (Agg) into an array; video frames then only stamp the
path and the agent onto a copy of it with numpy, so a 500-step video costs little more than
encoding. MP4 is written only where imageio has a video plugin installed (imageio-ffmpeg or
PyAV); otherwise ask for .gif.
"""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from edgenav.env.scene import Scene
from edgenav.errors import EdgeNavError
from orin_emu.atomic import atomic_path

MAP_PX = 480  # height of the map panel in video frames and PNGs
ROOM_COLOURS = {
    "bedroom": "#8fb8de",
    "bathroom": "#9fd8cb",
    "kitchen": "#f4c095",
    "living_room": "#e6a0c4",
    "hallway": "#d9d9d9",
    "office": "#c7b8ea",
}
PATH_RGB = np.array([30, 90, 220], np.uint8)
AGENT_RGB = np.array([220, 40, 40], np.uint8)


class MapCanvas:
    """A rendered top-down map and the world -> pixel transform that goes with it."""

    def __init__(self, scene: Scene, view_points_xz=None, goal_ids=(), height_px: int = MAP_PX):
        rows, cols = scene.shape
        x0, z0 = scene.origin_xz
        self.extent = (x0, x0 + cols * scene.cell_m, z0, z0 + rows * scene.cell_m)
        dpi = 100
        # An explicit Agg canvas: drawing never touches pyplot's global backend (notebooks keep
        # their inline plots).
        fig = Figure(figsize=(height_px * cols / rows / dpi, height_px / dpi), dpi=dpi)
        FigureCanvasAgg(fig)
        ax = fig.add_axes((0, 0, 1, 1))
        ax.set_axis_off()
        _draw_scene(ax, scene, self.extent, goal_ids)
        if view_points_xz is not None and len(view_points_xz):
            vp = np.asarray(view_points_xz)
            ax.scatter(vp[:, 0], vp[:, 1], s=9, c="#20b040", marker="s", linewidths=0)
        ax.set_xlim(self.extent[0], self.extent[1])
        ax.set_ylim(self.extent[3], self.extent[2])  # z grows downwards, as the grid rows
        fig.canvas.draw()
        self.image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        self.metres_per_px = (self.extent[3] - self.extent[2]) / self.image.shape[0]

    def to_px(self, xz: np.ndarray) -> np.ndarray:
        """World (x, z) [N, 2] -> integer pixel (row, col) [N, 2] in ``image``."""
        h, w = self.image.shape[:2]
        x0, x1, z0, z1 = self.extent
        xz = np.atleast_2d(np.asarray(xz, dtype=np.float64))
        col = (xz[:, 0] - x0) / (x1 - x0) * w
        row = (xz[:, 1] - z0) / (z1 - z0) * h
        return np.clip(np.stack([row, col], 1).astype(int), 0, [h - 1, w - 1])

    def stamp(self, path_xz, yaw: float | None = None) -> np.ndarray:
        """The map with the path drawn as a polyline and the agent (dot + heading) at its end."""
        img = self.image.copy()
        path = np.atleast_2d(np.asarray(path_xz, dtype=np.float64))
        if len(path) > 1:  # one sample per pixel along each leg: a continuous line
            step = np.linalg.norm(np.diff(path, axis=0), axis=1) / self.metres_per_px
            n = int(np.ceil(step.max())) + 2
            legs = np.linspace(path[:-1], path[1:], n).reshape(-1, 2)
            _paint(img, self.to_px(legs), PATH_RGB, radius=1)
        if len(path) and yaw is not None:
            end = path[-1]
            tip = end + 0.35 * np.array([-np.sin(yaw), -np.cos(yaw)])
            _paint(img, self.to_px(np.linspace(end, tip, 10)), AGENT_RGB, radius=1)
            _paint(img, self.to_px(end[None]), AGENT_RGB, radius=4)
        return img


def _draw_scene(ax, scene: Scene, extent, goal_ids) -> None:
    """Occupancy (dark), free but too close to walls (light grey), navigable (white), rooms."""
    img = np.full(scene.shape + (3,), 0.85)
    img[scene.navigable] = 1.0
    img[scene.occupancy] = 0.25
    ax.imshow(img, extent=(extent[0], extent[1], extent[3], extent[2]), interpolation="nearest")
    for room in scene.rooms:  # rooms are unions of rectangles (L shapes)
        colour = ROOM_COLOURS.get(room.type, "#cccccc")
        for x0, z0, x1, z1 in room.rects or [room.bbox_xz]:
            ax.add_patch(Rectangle((x0, z0), x1 - x0, z1 - z0, color=colour, alpha=0.25, lw=0))
        x0, z0, x1, z1 = room.rects[0] if room.rects else room.bbox_xz
        ax.text((x0 + x1) / 2, (z0 + z1) / 2, room.type, fontsize=6, ha="center", alpha=0.6)
    for inst_id in goal_ids:
        x0, z0, x1, z1 = scene.instance(inst_id).bbox_xz
        ax.add_patch(Rectangle((x0, z0), x1 - x0, z1 - z0, fill=False, ec="#d02020", lw=1.5))


def _paint(img: np.ndarray, px: np.ndarray, rgb: np.ndarray, radius: int) -> None:
    h, w = img.shape[:2]
    for dr in range(-radius, radius + 1):
        for dc in range(-radius, radius + 1):
            r = np.clip(px[:, 0] + dr, 0, h - 1)
            c = np.clip(px[:, 1] + dc, 0, w - 1)
            img[r, c] = rgb


def _atomic_write(path: Path, write) -> Path:
    """Run ``write(tmp)`` atomically; the temp name keeps the extension imageio infers from."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".tmp" + path.suffix) as tmp:
        write(tmp)
    return path


def save_map(path, scene: Scene, path_xz=(), yaw=None, view_points_xz=None, goal_ids=()) -> Path:
    """Top-down map PNG: occupancy, navigable area, rooms, goal view points, agent path."""
    canvas = MapCanvas(scene, view_points_xz, goal_ids)
    img = canvas.stamp(path_xz, yaw) if len(path_xz) else canvas.image
    return _atomic_write(Path(path), lambda tmp: imageio.imwrite(tmp, img, format="png"))


def episode_frames(canvas: MapCanvas, poses, rgbs) -> list[np.ndarray]:
    """One frame per step: the map with the path so far | the agent's RGB scaled to map height."""
    poses = np.asarray(poses, dtype=np.float64)
    h = canvas.image.shape[0]
    frames = []
    for t, rgb in enumerate(rgbs):
        scale = max(1, h // rgb.shape[0])
        cam = np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
        panel = np.zeros((h, cam.shape[1], 3), np.uint8)
        panel[: cam.shape[0]] = cam[:h]
        frames.append(np.hstack([canvas.stamp(poses[: t + 1, :2], poses[t, 2]), panel]))
    return frames


def save_video(path, frames: list[np.ndarray], fps: int = 8) -> Path:
    """GIF (always available) or MP4 (needs imageio-ffmpeg or PyAV; this toolkit ships neither)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise EdgeNavError(f"{path}: video must end in .gif or .mp4")
    if suffix == ".mp4" and not _has_video_plugin():
        raise EdgeNavError(f"{path}: MP4 needs imageio-ffmpeg or av installed; write a .gif")
    if not frames:
        raise EdgeNavError(f"{path}: no frames to write")

    def write(tmp):
        if suffix == ".gif":
            imageio.mimwrite(tmp, frames, format="gif", duration=1000 / fps, loop=0)
        else:
            imageio.mimwrite(tmp, frames, fps=fps)

    return _atomic_write(path, write)


def _has_video_plugin() -> bool:
    import importlib.util

    return any(importlib.util.find_spec(m) for m in ("imageio_ffmpeg", "av"))
