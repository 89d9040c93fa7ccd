"""Procedural multi-room houses in the style of ProcTHOR, rasterised to a 5 cm grid.

Why this shape: ProcTHOR showed that a tree of room specs with area ratios, grown on a coarse
grid, gives believable layouts cheaply. Here:

1. A family (a named set of generator parameters, see ``FAMILIES``) samples a footprint of
   coarse cells (1.6-2.2 m, optionally L-shaped) and a room-spec tree (zones -> rooms).
2. Each tree level splits its region among its children by seeded region growing (the child
   with the largest area deficit takes the free neighbour cell that touches it most), so every
   room is a 4-connected union of coarse cells.
3. Doors come from room adjacency: each room opens to a preferred neighbour (a hub such as the
   living room or hallway when there is one), then a reachability repair adds the cheapest door
   between components until every room is reachable.
4. Walls (0.1 m thick) run along room boundaries with 0.9 m clear door gaps and lintels above.
5. Furniture is placed by room type (beds in bedrooms, toilets in bathrooms, sofas and TVs in
   living rooms, chairs around tables and desks, plants anywhere); a piece is kept only if it
   fits inside its room, keeps door zones clear and leaves every door on one navigable island.

Everything is drawn from one ``numpy.random.Generator`` seeded by the caller: same family and
seed, same scene.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from edgenav.env.scene import (
    AGENT_HEIGHT_M,
    CATEGORY_ID,
    CELL_M,
    Instance,
    Room,
    Scene,
    box_slice,
    navigable_from_occupancy,
)
from edgenav.errors import EdgeNavError

WALL_T = 0.10  # wall thickness (m)
DOOR_GAP = 1.0  # gap cut in the wall line; walls overlap the ends by WALL_T / 2 -> 0.9 m clear
DOOR_TOP = 2.05  # lintel bottom (m)
DOOR_KEEPOUT = 0.8  # no furniture this far into a room in front of a door (m)
CEILING = 2.5
MARGIN = 0.25  # grid margin around the footprint (m)
FURNITURE_GAP = 0.05  # minimum gap between furniture pieces (m)
PLACE_TRIES = 60
MAX_POCKET_CELLS = 100  # 0.25 m2: larger navigable pockets behind furniture are not allowed


# ---- room-spec trees ------------------------------------------------------------------------
@dataclass(frozen=True)
class RoomSpec:
    """A node of the layout tree: a leaf is a room, an inner node a zone split among children."""

    type: str
    ratio: float = 1.0
    children: tuple[RoomSpec, ...] = ()

    def leaves(self) -> int:
        return 1 if not self.children else sum(c.leaves() for c in self.children)


def _rooms(kind: str, n: int, ratio: float) -> list[RoomSpec]:
    return [RoomSpec(kind, ratio) for _ in range(n)]


def _apartment_tree(rng: np.random.Generator) -> RoomSpec:
    bedrooms = _rooms("bedroom", int(rng.integers(1, 3)), 0.7)
    public = RoomSpec("public", 0.55, (RoomSpec("living_room", 0.6), RoomSpec("kitchen", 0.4)))
    private = RoomSpec("private", 0.45, (*bedrooms, RoomSpec("bathroom", 0.3)))
    return RoomSpec("apartment", 1.0, (public, private))


def _house_tree(rng: np.random.Generator) -> RoomSpec:
    public_rooms = [RoomSpec("living_room", 0.45), RoomSpec("kitchen", 0.3)]
    if rng.random() < 0.6:
        public_rooms.append(RoomSpec("dining_room", 0.25))
    private = [
        *_rooms("bedroom", int(rng.integers(2, 4)), 0.6),
        *_rooms("bathroom", int(rng.integers(1, 3)), 0.3),
    ]
    if rng.random() < 0.4:
        private.append(RoomSpec("office", 0.4))
    return RoomSpec(
        "house",
        1.0,
        (
            RoomSpec("public", 0.45, tuple(public_rooms)),
            RoomSpec("hallway", 0.1),
            RoomSpec("private", 0.45, tuple(private)),
        ),
    )


def _office_tree(rng: np.random.Generator) -> RoomSpec:
    work = [*_rooms("open_office", int(rng.integers(1, 3)), 0.7), RoomSpec("meeting_room", 0.3)]
    service = [RoomSpec("kitchen", 0.3), RoomSpec("bathroom", 0.25), RoomSpec("lounge", 0.3)]
    if rng.random() < 0.6:  # an on-call / rest room with a bed, as in clinics and fire stations
        service.append(RoomSpec("rest_room", 0.25))
    return RoomSpec(
        "office",
        1.0,
        (
            RoomSpec("work", 0.55, tuple(work)),
            RoomSpec("hallway", 0.1),
            RoomSpec("service", 0.35, tuple(service)),
        ),
    )


# ---- furniture ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Item:
    """A furniture kind: footprint ranges (w along the wall, d away from it), height band."""

    category: str
    w: tuple[float, float]
    d: tuple[float, float]
    top: tuple[float, float]  # top height; for an item placed on another, its own height
    color: tuple[int, int, int]
    mode: str = "free"  # "wall" (back to a wall) or "free"
    bottom: float = 0.0  # only items placed on others start above the floor
    chairs: tuple[int, int] = (0, 0)  # chairs placed around it
    on_top: str | None = None  # item placed on it (a TV on a stand, a monitor on a desk)
    any_side: bool = False  # may stand with its long side against the wall (beds in small rooms)


ITEMS: dict[str, Item] = {
    "bed": Item("bed", (1.2, 1.6), (1.9, 2.05), (0.55, 0.65), (170, 60, 60), "wall", any_side=True),
    "nightstand": Item("nightstand", (0.4, 0.5), (0.35, 0.45), (0.5, 0.6), (120, 80, 50), "wall"),
    "wardrobe": Item("wardrobe", (1.0, 1.6), (0.55, 0.65), (1.9, 2.1), (140, 100, 70), "wall"),
    "toilet": Item("toilet", (0.38, 0.45), (0.6, 0.7), (0.75, 0.8), (235, 235, 245), "wall"),
    "sink": Item("sink", (0.5, 0.7), (0.4, 0.5), (0.85, 0.9), (200, 210, 220), "wall"),
    "bathtub": Item("bathtub", (1.5, 1.7), (0.7, 0.8), (0.5, 0.6), (215, 225, 235), "wall"),
    "counter": Item("counter", (1.6, 2.6), (0.6, 0.65), (0.9, 0.92), (90, 110, 130), "wall"),
    "fridge": Item("fridge", (0.6, 0.75), (0.65, 0.75), (1.7, 1.9), (220, 220, 225), "wall"),
    "table": Item("table", (1.0, 1.5), (0.8, 0.95), (0.73, 0.77), (150, 110, 60), chairs=(2, 4)),
    "chair": Item("chair", (0.42, 0.5), (0.42, 0.5), (0.85, 0.95), (60, 120, 170)),
    "sofa": Item("sofa", (1.7, 2.2), (0.8, 0.95), (0.8, 0.9), (90, 150, 90), "wall"),
    "tv_stand": Item(
        "tv_stand", (1.2, 1.6), (0.4, 0.45), (0.45, 0.5), (60, 60, 70), "wall", on_top="tv"
    ),
    "tv": Item("tv_monitor", (0.9, 1.15), (0.06, 0.1), (0.5, 0.6), (25, 25, 30), bottom=0.5),
    "coffee_table": Item("coffee_table", (0.8, 1.1), (0.45, 0.6), (0.4, 0.45), (160, 120, 80)),
    "plant": Item("plant", (0.35, 0.5), (0.35, 0.5), (0.6, 1.3), (40, 160, 60)),
    "desk": Item(
        "desk",
        (1.2, 1.6),
        (0.65, 0.75),
        (0.73, 0.76),
        (170, 150, 120),
        "wall",
        chairs=(1, 1),
        on_top="monitor",
    ),
    "monitor": Item(
        "tv_monitor", (0.5, 0.65), (0.05, 0.08), (0.4, 0.45), (30, 30, 35), bottom=0.75
    ),
    "shelf": Item("shelf", (0.8, 1.2), (0.3, 0.4), (1.8, 2.0), (130, 90, 60), "wall"),
    "box": Item("box", (0.3, 0.6), (0.3, 0.6), (0.25, 0.6), (180, 150, 100)),
}

# Room type -> [(item, min count, max count)], placed in this order (big pieces first).
ROOM_FURNITURE: dict[str, list[tuple[str, int, int]]] = {
    "living_room": [
        ("sofa", 1, 2),
        ("tv_stand", 1, 1),
        ("coffee_table", 0, 1),
        ("shelf", 0, 1),
        ("plant", 0, 2),
        ("chair", 0, 1),
    ],
    "kitchen": [("counter", 1, 2), ("fridge", 0, 1), ("table", 1, 1), ("plant", 0, 1)],
    "dining_room": [("table", 1, 1), ("shelf", 0, 1), ("plant", 0, 1)],
    "bedroom": [
        ("bed", 1, 1),
        ("nightstand", 0, 2),
        ("wardrobe", 0, 1),
        ("desk", 0, 1),
        ("plant", 0, 1),
    ],
    "bathroom": [("toilet", 1, 1), ("sink", 1, 1), ("bathtub", 0, 1), ("plant", 0, 1)],
    "hallway": [("plant", 0, 1), ("shelf", 0, 1)],
    "office": [("desk", 1, 2), ("shelf", 0, 2), ("plant", 0, 1), ("sofa", 0, 1)],
    "open_office": [("desk", 2, 4), ("shelf", 0, 1), ("plant", 1, 2)],
    "meeting_room": [("table", 1, 1), ("tv_stand", 0, 1), ("plant", 0, 1)],
    "lounge": [("sofa", 1, 2), ("tv_stand", 0, 1), ("coffee_table", 0, 1), ("plant", 1, 2)],
    "rest_room": [("bed", 1, 1), ("nightstand", 0, 1), ("chair", 0, 1)],
}
HUB_TYPES = ("hallway", "living_room", "open_office", "lounge")


# ---- families -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Family:
    """Generator parameters of one scene family (cross-scene generalisation is per family)."""

    name: str
    cols: tuple[int, int]  # footprint width in coarse cells (inclusive)
    rows: tuple[int, int]
    cell_m: tuple[float, float]  # coarse cell size range (m)
    tree: Callable[[np.random.Generator], RoomSpec]
    notch_p: float = 0.0  # probability of an L-shaped footprint
    clutter: tuple[int, int] = (0, 0)  # floor boxes per scene
    extra_plants: tuple[int, int] = (0, 0)
    extra_door_p: float = 0.3  # chance of an extra door per hub on an adjacent pair


FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family("apartment", (4, 5), (3, 4), (1.8, 2.2), _apartment_tree, notch_p=0.2),
        Family("house", (5, 6), (4, 5), (1.8, 2.2), _house_tree, notch_p=0.5, extra_plants=(0, 2)),
        Family("office", (5, 6), (4, 5), (1.9, 2.2), _office_tree, notch_p=0.2),
        Family(
            "cluttered",
            (4, 5),
            (3, 4),
            (1.6, 1.8),
            _apartment_tree,
            notch_p=0.2,
            clutter=(6, 12),
            extra_plants=(1, 3),
        ),
    )
}


def get_family(name: str) -> Family:
    try:
        return FAMILIES[name]
    except KeyError:
        raise EdgeNavError(
            f"unknown scene family {name!r} (known: {', '.join(FAMILIES)})"
        ) from None


# ---- coarse layout --------------------------------------------------------------------------
_N4 = ((-1, 0), (1, 0), (0, -1), (0, 1))


def _shift_any(mask: np.ndarray) -> np.ndarray:
    """Cells 4-adjacent to ``mask``."""
    out = np.zeros_like(mask)
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    return out


def _grow(mask: np.ndarray, ratios: list[float], rng: np.random.Generator) -> np.ndarray:
    """Split the cells of ``mask`` into len(ratios) 4-connected regions sized by ratio."""
    cells = np.argwhere(mask)
    labels = np.full(mask.shape, -1, dtype=np.int32)
    seeds = [cells[rng.integers(len(cells))]]
    for _ in ratios[1:]:  # farthest-point seeding, ties broken at random
        d = np.min([np.abs(cells - s).sum(1) for s in seeds], axis=0)
        far = np.flatnonzero(d >= d.max() - (1 if d.max() > 2 else 0))
        seeds.append(cells[rng.choice(far)])
    for i, (r, c) in enumerate(seeds):
        labels[r, c] = i
    target = np.asarray(ratios) / sum(ratios) * len(cells)
    area = np.ones(len(ratios))
    free = mask & (labels < 0)
    while free.any():
        for i in np.argsort(-(target - area) / target, kind="stable"):
            own = labels == i
            frontier = free & _shift_any(own)
            if not frontier.any():
                continue
            touch = sum(np.roll(own, s, axis=a) for a in (0, 1) for s in (-1, 1)) * frontier
            best = np.argwhere(touch == touch.max())
            r, c = best[rng.integers(len(best))]
            labels[r, c], area[i], free[r, c] = i, area[i] + 1, False
            break
    return labels


def _assign(mask: np.ndarray, spec: RoomSpec, rng, out: list[tuple[str, np.ndarray]]) -> None:
    """Recursively split ``mask`` along the spec tree; leaves append (type, mask) to ``out``."""
    if not spec.children:
        out.append((spec.type, mask))
        return
    children = sorted(spec.children, key=lambda c: -c.ratio)
    while sum(c.leaves() for c in children) > mask.sum():  # too small: drop the smallest child
        children.pop()
    labels = _grow(mask, [c.ratio for c in children], rng)
    for i, child in enumerate(children):
        _assign(labels == i, child, rng, out)


def _footprint(fam: Family, rng: np.random.Generator) -> np.ndarray:
    rows = int(rng.integers(fam.rows[0], fam.rows[1] + 1))
    cols = int(rng.integers(fam.cols[0], fam.cols[1] + 1))
    mask = np.ones((rows, cols), dtype=bool)
    if rng.random() < fam.notch_p and rows > 2 and cols > 2:
        nr, nc = int(rng.integers(1, rows // 2 + 1)), int(rng.integers(1, cols // 2 + 1))
        r0 = 0 if rng.random() < 0.5 else rows - nr
        c0 = 0 if rng.random() < 0.5 else cols - nc
        mask[r0 : r0 + nr, c0 : c0 + nc] = False
    return mask


def _choose_doors(labels: np.ndarray, types: list[str], fam: Family, rng) -> dict:
    """{(room_a, room_b): (orientation, r, c)}: each non-hub room opens to its cheapest
    neighbour (hubs first), hubs get extra doors, then a repair adds the cheapest door between
    components until every room is reachable."""
    padded = np.pad(labels, 1, constant_values=-1)
    shared: dict[tuple[int, int], list[tuple[str, int, int]]] = {}
    rows, cols = labels.shape
    for r in range(rows):
        for c in range(cols + 1):  # vertical edge at x = c (between col c-1 and c)
            a, b = padded[r + 1, c], padded[r + 1, c + 1]
            if a >= 0 and b >= 0 and a != b:
                shared.setdefault((min(a, b), max(a, b)), []).append(("v", r, c))
    for r in range(rows + 1):
        for c in range(cols):  # horizontal edge at z = r (between row r-1 and r)
            a, b = padded[r, c + 1], padded[r + 1, c + 1]
            if a >= 0 and b >= 0 and a != b:
                shared.setdefault((min(a, b), max(a, b)), []).append(("h", r, c))
    hub = [t in HUB_TYPES for t in types]
    doors: dict = {}

    def cost(pair):
        return (0.0 if hub[pair[0]] or hub[pair[1]] else 1.0) + rng.random()

    for room in range(len(types)):
        options = [p for p in shared if room in p]
        if options and not hub[room]:
            pair = min(options, key=cost)
            doors.setdefault(pair, shared[pair][rng.integers(len(shared[pair]))])
    for pair, edges in shared.items():  # extra doors: hubs open to more of their neighbours
        if pair not in doors and rng.random() < fam.extra_door_p * (hub[pair[0]] + hub[pair[1]]):
            doors[pair] = edges[rng.integers(len(edges))]
    while True:  # reachability repair
        comp = _components(len(types), doors)
        if len(set(comp)) == 1:
            return doors
        bridges = [p for p in shared if comp[p[0]] != comp[p[1]]]
        pair = min(bridges, key=cost)
        doors[pair] = shared[pair][rng.integers(len(shared[pair]))]


def _components(n: int, doors) -> list[int]:
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in doors:
        parent[find(a)] = find(b)
    return [find(i) for i in range(n)]


# ---- geometry -------------------------------------------------------------------------------
@dataclass
class _Box:
    bbox: tuple[float, float, float, float]
    y: tuple[float, float]
    category: str
    room: str
    color: tuple[int, int, int]


@dataclass
class _Builder:
    """Fine-grid state while furnishing: occupancy, room ids, door keep-outs, door probes."""

    origin: tuple[float, float]
    shape: tuple[int, int]
    room_grid: np.ndarray
    occupancy: np.ndarray
    keepout: np.ndarray
    probes: list[tuple[int, int]]
    boxes: list[_Box] = field(default_factory=list)

    def slc(self, bbox):
        return box_slice(bbox, self.origin, CELL_M, self.shape)

    def fits(self, bbox, room: int) -> bool:
        x0, z0, x1, z1 = bbox
        g = FURNITURE_GAP
        rs, cs = self.slc((x0 - g, z0 - g, x1 + g, z1 + g))
        inner = self.slc(bbox)
        return (
            inner[0].stop > inner[0].start
            and inner[1].stop > inner[1].start
            and bool((self.room_grid[inner] == room).all())
            and not self.occupancy[rs, cs].any()
            and not self.keepout[inner].any()
        )

    def connected(self, occupancy: np.ndarray) -> bool:
        """Every door probe navigable and on one island, and no pocket bigger than
        MAX_POCKET_CELLS cut off from it (so no part of a room becomes unreachable)."""
        _, nav = navigable_from_occupancy(occupancy)
        labels, _ = ndimage.label(nav, structure=np.ones((3, 3), bool))
        ids = {int(labels[p]) for p in self.probes}
        if len(ids) != 1 or 0 in ids:
            return False
        sizes = np.bincount(labels.ravel())
        sizes[[0, ids.pop()]] = 0
        return int(sizes.max()) <= MAX_POCKET_CELLS

    def add(self, box: _Box, check: bool = True) -> bool:
        occ = self.occupancy
        if box.y[0] < AGENT_HEIGHT_M:
            occ = occ.copy()
            occ[self.slc(box.bbox)] = True
            if check and not self.connected(occ):
                return False
        self.occupancy = occ
        self.boxes.append(box)
        return True


def _jitter(color, rng, amount: int = 18) -> tuple[int, int, int]:
    c = np.clip(np.asarray(color) + rng.integers(-amount, amount + 1, 3), 0, 255)
    return tuple(int(v) for v in c)


def _uniform(rng, lo_hi) -> float:
    return float(rng.uniform(*lo_hi))


def _wall_boxes(labels, doors, g: float, wall_color, rng) -> tuple[list[_Box], list]:
    """Merged wall runs (with door gaps) and lintels; also returns door (centre, orient)."""
    padded = np.pad(labels, 1, constant_values=-1)
    rows, cols = labels.shape
    gaps: dict[tuple[str, int, int], tuple[float, float]] = {}
    door_list = []
    for e in doors.values():
        orient, r, c = e
        lo = (r if orient == "v" else c) * g
        mid = lo + g / 2 + float(rng.uniform(-1, 1)) * max(0.0, (g - DOOR_GAP) / 2 - 0.15)
        gaps[e] = (mid - DOOR_GAP / 2, mid + DOOR_GAP / 2)
        door_list.append((orient, (c if orient == "v" else r) * g, mid))
    runs: list[tuple[str, float, float, float]] = []  # (orient, line, a, b)
    for orient, n_lines, n_edges in (("v", cols + 1, rows), ("h", rows + 1, cols)):
        for k in range(n_lines):
            spans = []
            for j in range(n_edges):
                if orient == "v":
                    a, b, key = padded[j + 1, k], padded[j + 1, k + 1], ("v", j, k)
                else:
                    a, b, key = padded[k, j + 1], padded[k + 1, j + 1], ("h", k, j)
                if a == b:
                    continue
                lo, hi = j * g, (j + 1) * g
                if key in gaps:
                    spans += [(lo, gaps[key][0]), (gaps[key][1], hi)]
                else:
                    spans.append((lo, hi))
            for a, b in _merge(spans):
                runs.append((orient, k * g, a, b))
    t = WALL_T / 2
    boxes = []
    for orient, line, a, b in runs:
        bbox = (
            (line - t, a - t, line + t, b + t)
            if orient == "v"
            else (a - t, line - t, b + t, line + t)
        )
        boxes.append(_Box(bbox, (0.0, CEILING), "wall", "", _jitter(wall_color, rng, 6)))
    for orient, line, mid in door_list:
        lo, hi = mid - DOOR_GAP / 2 + t, mid + DOOR_GAP / 2 - t
        bbox = (line - t, lo, line + t, hi) if orient == "v" else (lo, line - t, hi, line + t)
        boxes.append(_Box(bbox, (DOOR_TOP, CEILING), "door_frame", "", wall_color))
    return boxes, door_list


def _merge(spans: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out: list[list[float]] = []
    for a, b in sorted(spans):
        if out and abs(out[-1][1] - a) < 1e-9:
            out[-1][1] = b
        else:
            out.append([a, b])
    return [(a, b) for a, b in out if b - a > 1e-6]


def _place(
    b: _Builder, key: str, room_idx: int, room_name: str, cells, g, rng, labels
) -> _Box | None:
    """Try to place one item in a room; returns the placed box or None."""
    item = ITEMS[key]
    for _ in range(PLACE_TRIES):
        w, d = _uniform(rng, item.w), _uniform(rng, item.d)
        r, c = cells[rng.integers(len(cells))]
        if item.any_side and rng.random() < 0.5:
            w, d = d, w
        if item.mode == "wall":
            walls = [(dr, dc) for dr, dc in _N4 if _label(labels, r + dr, c + dc) != room_idx]
            if not walls:
                continue
            dr, dc = walls[rng.integers(len(walls))]
            u = (
                c * g + float(rng.uniform(-w / 2, g - w / 2))
                if dr
                else r * g + float(rng.uniform(-w / 2, g - w / 2))
            )
            face = WALL_T / 2 + FURNITURE_GAP + 0.01  # clear of the wall cells
            if dr:  # wall on the z side of the cell
                z_wall = r * g if dr < 0 else (r + 1) * g
                z0 = z_wall + face if dr < 0 else z_wall - face - d
                bbox = (u, z0, u + w, z0 + d)
            else:
                x_wall = c * g if dc < 0 else (c + 1) * g
                x0 = x_wall + face if dc < 0 else x_wall - face - d
                bbox = (x0, u, x0 + d, u + w)
        else:
            if rng.random() < 0.5:
                w, d = d, w
            x, z = (c + rng.random()) * g, (r + rng.random()) * g
            bbox = (x - w / 2, z - d / 2, x + w / 2, z + d / 2)
        y = (item.bottom, _uniform(rng, item.top))
        box = _Box(bbox, y, item.category, room_name, _jitter(item.color, rng))
        if b.fits(bbox, room_idx) and b.add(box):
            return box
    return None


def _label(labels, r, c) -> int:
    rows, cols = labels.shape
    return int(labels[r, c]) if 0 <= r < rows and 0 <= c < cols else -1


def _place_on(b: _Builder, base: _Box, key: str, rng) -> None:
    """An item centred on another (a TV on its stand, a monitor on a desk), along its long axis."""
    item = ITEMS[key]
    x0, z0, x1, z1 = base.bbox
    cx, cz = (x0 + x1) / 2, (z0 + z1) / 2
    w = min(_uniform(rng, item.w), max(x1 - x0, z1 - z0) * 0.9)
    d = _uniform(rng, item.d)
    long_x = (x1 - x0) >= (z1 - z0)
    hw, hd = (w / 2, d / 2) if long_x else (d / 2, w / 2)
    y0 = base.y[1]
    b.add(
        _Box(
            (cx - hw, cz - hd, cx + hw, cz + hd),
            (y0, y0 + _uniform(rng, item.top)),
            item.category,
            base.room,
            _jitter(item.color, rng),
        ),
        check=False,
    )


def _place_chairs(b: _Builder, table: _Box, n: int, room_idx: int, rng) -> None:
    item = ITEMS["chair"]
    x0, z0, x1, z1 = table.bbox
    cx, cz = (x0 + x1) / 2, (z0 + z1) / 2
    gap = 0.08
    for side in rng.permutation(4)[:n] if n < 4 else range(4):
        s = _uniform(rng, item.w)
        centre = {
            0: (cx, z0 - gap - s / 2),
            1: (cx, z1 + gap + s / 2),
            2: (x0 - gap - s / 2, cz),
            3: (x1 + gap + s / 2, cz),
        }[int(side)]
        bbox = (centre[0] - s / 2, centre[1] - s / 2, centre[0] + s / 2, centre[1] + s / 2)
        box = _Box(
            bbox, (0.0, _uniform(rng, item.top)), "chair", table.room, _jitter(item.color, rng)
        )
        if b.fits(bbox, room_idx):
            b.add(box)


def generate_scene(family: str, seed: int, scene_id: str | None = None) -> Scene:
    """One procedural scene of ``family``; reproducible from (family, seed)."""
    fam = get_family(family)
    rng = np.random.default_rng([seed, sum(map(ord, fam.name))])
    g = round(_uniform(rng, fam.cell_m) / CELL_M) * CELL_M
    mask = _footprint(fam, rng)
    leaves: list[tuple[str, np.ndarray]] = []
    _assign(mask, fam.tree(rng), rng, leaves)
    labels = np.full(mask.shape, -1, dtype=np.int32)
    for i, (_, m) in enumerate(leaves):
        labels[m] = i
    types = [t for t, _ in leaves]
    names = [f"{t}_{sum(1 for u in types[:i] if u == t)}" for i, t in enumerate(types)]
    doors = _choose_doors(labels, types, fam, rng)

    rows_c, cols_c = labels.shape
    origin = (-MARGIN, -MARGIN)
    shape = (
        math.ceil((rows_c * g + 2 * MARGIN) / CELL_M),
        math.ceil((cols_c * g + 2 * MARGIN) / CELL_M),
    )
    # Room id per fine cell (by cell centre); outside the footprint is solid.
    zc = origin[1] + (np.arange(shape[0]) + 0.5) * CELL_M
    xc = origin[0] + (np.arange(shape[1]) + 0.5) * CELL_M
    rr = np.clip(np.floor(zc / g).astype(int), -1, rows_c)
    cc = np.clip(np.floor(xc / g).astype(int), -1, cols_c)
    room_grid = np.pad(labels, 1, constant_values=-1)[rr[:, None] + 1, cc[None, :] + 1]
    wall_color = tuple(int(v) for v in rng.integers(170, 236, 3))
    walls, door_list = _wall_boxes(labels, doors, g, wall_color, rng)
    keepout = np.zeros(shape, dtype=bool)
    probes = []
    for orient, line, mid in door_list:
        k = DOOR_KEEPOUT
        h = DOOR_GAP / 2
        bbox = (
            (line - k, mid - h, line + k, mid + h)
            if orient == "v"
            else (mid - h, line - k, mid + h, line + k)
        )
        keepout[box_slice(bbox, origin, CELL_M, shape)] = True
        for side in (-0.3, 0.3):
            x, z = (line + side, mid) if orient == "v" else (mid, line + side)
            probes.append((int((z - origin[1]) // CELL_M), int((x - origin[0]) // CELL_M)))
    b = _Builder(origin, shape, room_grid, room_grid < 0, keepout, probes)
    for box in walls:
        b.add(box, check=False)
    if not b.connected(b.occupancy):
        raise EdgeNavError(f"scene {family}/{seed}: doors do not connect the rooms (generator bug)")

    room_cells = [np.argwhere(labels == i) for i in range(len(types))]
    for i, t in enumerate(types):
        for key, lo, hi in ROOM_FURNITURE[t]:
            for _ in range(int(rng.integers(lo, hi + 1))):
                placed = _place(b, key, i, names[i], room_cells[i], g, rng, labels)
                if placed is None:
                    continue
                item = ITEMS[key]
                if item.on_top:
                    _place_on(b, placed, item.on_top, rng)
                if item.chairs[1]:
                    _place_chairs(
                        b, placed, int(rng.integers(item.chairs[0], item.chairs[1] + 1)), i, rng
                    )
    for key, count in (("plant", fam.extra_plants), ("box", fam.clutter)):
        for _ in range(int(rng.integers(count[0], count[1] + 1))):
            i = int(rng.integers(len(types)))
            _place(b, key, i, names[i], room_cells[i], g, rng, labels)
    return _to_scene(b, family, seed, scene_id or f"{family}_{seed:05d}", names, types, labels, g)


def _to_scene(b: _Builder, family, seed, scene_id, names, types, labels, g) -> Scene:
    instances, segs, seg_inst, seg_y = [], [], [], []
    for box in b.boxes:
        iid = len(instances) + 1
        instances.append(
            Instance(
                iid,
                box.category,
                CATEGORY_ID.get(box.category),
                tuple(map(float, box.bbox)),
                tuple(map(float, box.y)),
                box.room,
                box.color,
            )
        )
        x0, z0, x1, z1 = box.bbox
        for s in ((x0, z0, x1, z0), (x1, z0, x1, z1), (x1, z1, x0, z1), (x0, z1, x0, z0)):
            segs.append(s)
            seg_inst.append(iid)
            seg_y.append(box.y)
    rooms = []
    for i, (name, t) in enumerate(zip(names, types, strict=True)):
        rects = [(c * g, r * g, (c + 1) * g, (r + 1) * g) for r, c in np.argwhere(labels == i)]
        arr = np.asarray(rects)
        bbox = (arr[:, 0].min(), arr[:, 1].min(), arr[:, 2].max(), arr[:, 3].max())
        rooms.append(Room(name, t, tuple(map(float, bbox)), [tuple(map(float, q)) for q in rects]))
    return Scene(
        scene_id=scene_id,
        family=family,
        origin_xz=b.origin,
        occupancy=b.occupancy,
        segments=np.asarray(segs, np.float32),
        seg_instance=np.asarray(seg_inst, np.int32),
        seg_y=np.asarray(seg_y, np.float32),
        instances=instances,
        rooms=rooms,
        ceiling_y=CEILING,
        seed=seed,
    )
