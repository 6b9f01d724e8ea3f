"""The default scene: a procedurally furnished laboratory around the robot cell.

The robot base stands at the world origin on the floor (z = 0), x forward, z up. Around it:

- a clear cylinder (radius :data:`CLEAR_RADIUS_M`, heights :data:`CLEAR_Z_RANGE_M`) where the arm
  and the scanner move; only the floor (and a rubber mat lying on it) is inside it;
- the cell fence, an octagon of posts and wire-mesh panels (thin bars) at about 2.7-2.9 m, with an
  open gate on one side;
- a closed room of about 12 x 9 x 3.5-4 m, rotated against the robot axes and shifted so that the
  robot is off-centre, with one corner chamfered (a diagonal wall), pilasters, a door and a black
  board on the walls, lamps and a ventilation duct under the ceiling;
- furniture outside the fence: shelves with boards, cabinets and tables against the walls, tables,
  pillars and box stacks standing free at random yaw angles, cardboard boxes on tables and shelves.

Everything is a box (12 triangles, watertight) except the room shell (one watertight polygon
prism seen from inside). The seed fixes every size, position and reflectance: the same seed gives
the same mesh bytes. Reflectances come from the SICK remission examples (:data:`REMISSION`), with
a small per-object variation.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh

from scenes.scene import REMISSION, Scene

CLEAR_RADIUS_M = 2.2
"""Nothing but the floor within this distance of the base axis (the arm reaches ~1.9 m)."""
CLEAR_Z_RANGE_M = (0.05, 2.6)
"""Heights (m) over which the clear cylinder is kept free (the floor and a thin mat lie below)."""

LABEL_NAMES = (
    "floor",
    "ceiling",
    "wall",
    "pilaster",
    "pillar",
    "door",
    "board",
    "lamp",
    "duct",
    "fence",
    "table",
    "shelf",
    "cabinet",
    "box",
    "mat",
    "controller",
)
_LABEL = {n: i for i, n in enumerate(LABEL_NAMES)}

# unit box (extents 1, centred at the origin) with outward normals, from trimesh (12 triangles)
_UNIT_BOX = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
_BOX_V = np.asarray(_UNIT_BOX.vertices, dtype=np.float64)
_BOX_F = np.asarray(_UNIT_BOX.faces, dtype=np.int64)


def _rot2(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


class _Builder:
    """Collects triangles with their reflectance and label; ``build`` concatenates in order."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.vertices: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.refl: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []
        self.n_vertices = 0

    def reflectance(self, material: str) -> float:
        # per-object variation: real surfaces of one kind differ by some percent
        return float(np.clip(REMISSION[material] * self.rng.uniform(0.85, 1.0), 0.0, 1.0))

    def add(self, V: np.ndarray, parts: list[tuple[np.ndarray, float, str]]) -> None:
        """Vertices (n, 3) and groups of faces (indices into V) with their reflectance and label."""
        self.vertices.append(np.asarray(V, dtype=np.float64))
        for F, refl, label in parts:
            self.faces.append(np.asarray(F, dtype=np.int64) + self.n_vertices)
            self.refl.append(np.full(len(F), refl))
            self.labels.append(np.full(len(F), _LABEL[label], dtype=np.int16))
        self.n_vertices += len(V)

    def box(
        self,
        cx: float,
        cy: float,
        z0: float,
        sx: float,
        sy: float,
        sz: float,
        yaw: float,
        material: str,
        label: str,
        refl: float | None = None,
    ) -> None:
        """A box of extents (sx, sy, sz) m standing on height z0, centred at (cx, cy), turned by yaw."""
        V = _BOX_V * np.array([sx, sy, sz]) + np.array([0.0, 0.0, 0.5 * sz])
        V[:, :2] = V[:, :2] @ _rot2(yaw).T
        V += np.array([cx, cy, z0])
        self.add(V, [(_BOX_F, self.reflectance(material) if refl is None else refl, label)])

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (
            np.concatenate(self.vertices),
            np.concatenate(self.faces),
            np.concatenate(self.refl),
            np.concatenate(self.labels),
        )


class _Rect:
    """Oriented footprint rectangle (centre (2,), half extents (2,), yaw) for overlap tests."""

    def __init__(self, c, half, yaw: float) -> None:
        self.c = np.asarray(c, dtype=float)
        self.half = np.asarray(half, dtype=float)
        self.R = _rot2(yaw)

    def corners(self) -> np.ndarray:
        s = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float) * self.half
        return s @ self.R.T + self.c

    def overlaps(self, other: _Rect, clearance: float) -> bool:
        # separating axis theorem for two oriented rectangles, inflated by the clearance
        d = other.c - self.c
        for axis in (self.R[:, 0], self.R[:, 1], other.R[:, 0], other.R[:, 1]):
            r1 = np.sum((self.half + clearance / 2) * np.abs(axis @ self.R))
            r2 = np.sum((other.half + clearance / 2) * np.abs(axis @ other.R))
            if abs(d @ axis) > r1 + r2:
                return False
        return True

    def distance_to_origin(self) -> float:
        q = np.abs(self.R.T @ (-self.c)) - self.half
        return float(np.linalg.norm(np.maximum(q, 0.0)))


class _Room:
    """Convex room polygon (K, 2), counter-clockwise, in the world frame, with its inward normals."""

    def __init__(self, poly: np.ndarray) -> None:
        self.poly = poly
        e = np.roll(poly, -1, axis=0) - poly
        self.lengths = np.linalg.norm(e, axis=1)
        self.t = e / self.lengths[:, None]
        self.n = np.stack([-self.t[:, 1], self.t[:, 0]], axis=1)  # interior is left of a CCW edge

    def inside(self, pts: np.ndarray, margin: float) -> bool:
        d = np.einsum("kj,pkj->pk", self.n, pts[:, None, :] - self.poly[None, :, :])
        return bool(np.all(d >= margin))

    def clip_line(self, p0: np.ndarray, t: np.ndarray, margin: float) -> tuple[float, float]:
        """Parameter interval [s0, s1] of p0 + s t that lies inside the polygon by ``margin``."""
        lo, hi = -np.inf, np.inf
        for a, n in zip(self.poly, self.n):
            num = n @ (p0 - a) - margin  # need num + s (n.t) >= 0
            den = n @ t
            if abs(den) < 1e-12:
                if num < 0:
                    return 1.0, 0.0
                continue
            s = -num / den
            if den > 0:
                lo = max(lo, s)
            else:
                hi = min(hi, s)
        return lo, hi


class _Placer:
    """Keeps the footprints placed so far and accepts a new one only where it fits."""

    def __init__(self, room: _Room, keep_out_radius: float) -> None:
        self.room = room
        self.keep_out_radius = keep_out_radius
        self.rects: list[_Rect] = []

    def fits(self, rect: _Rect, wall_margin: float, clearance: float) -> bool:
        if rect.distance_to_origin() < self.keep_out_radius:
            return False
        if not self.room.inside(rect.corners(), wall_margin):
            return False
        return not any(rect.overlaps(r, clearance) for r in self.rects)

    def take(self, rect: _Rect) -> None:
        self.rects.append(rect)


def _to_world(local_xy, c, yaw: float) -> np.ndarray:
    return np.asarray(c, dtype=float) + _rot2(yaw) @ np.asarray(local_xy, dtype=float)


# ---------------------------------------------------------------------------------------------
# furniture: each maker draws its sizes first (footprint), then emits boxes for a placement


def _cardboard_boxes_on(
    b: _Builder, c, yaw: float, w: float, d: float, z0: float, max_h: float, n_max: int, max_turn: float = 0.25
) -> None:
    """0..n_max cardboard boxes side by side on a surface of w x d at height z0 (item frame).

    A box may overhang its surface by a few centimetres when it is turned; that is harmless.
    """
    rng = b.rng
    n = int(rng.integers(0, n_max + 1))
    if n == 0 or max_h < 0.1:
        return
    slot = w / n
    for k in range(n):
        if rng.random() < 0.3:  # leave gaps between boxes now and then
            continue
        bx = rng.uniform(0.5, 0.9) * min(slot, 0.6)
        by = rng.uniform(0.5, 0.9) * min(d, 0.6)
        bz = rng.uniform(0.1, min(0.45, max_h))
        u = -w / 2 + slot * (k + 0.5) + rng.uniform(-0.1, 0.1) * (slot - bx)
        v = rng.uniform(-0.5, 0.5) * (d - by) * 0.8
        dyaw = rng.uniform(-max_turn, max_turn)  # a box is never put down exactly square
        p = _to_world((u, v), c, yaw)
        b.box(p[0], p[1], z0, bx * 0.9, by * 0.9, bz, yaw + dyaw, "grey_cardboard", "box")


def _table(rng):
    w, d, h = rng.uniform(1.2, 2.0), rng.uniform(0.7, 0.9), rng.uniform(0.72, 0.78)

    def emit(b: _Builder, c, yaw):
        top, leg = 0.03, 0.05
        refl_top = b.reflectance("wood")
        refl_leg = b.reflectance("black_board")
        b.box(c[0], c[1], h - top, w, d, top, yaw, "wood", "table", refl_top)
        for su in (-1, 1):
            for sv in (-1, 1):
                p = _to_world((su * (w / 2 - 0.06), sv * (d / 2 - 0.06)), c, yaw)
                b.box(p[0], p[1], 0.0, leg, leg, h - top, yaw, "black_board", "table", refl_leg)
        _cardboard_boxes_on(b, c, yaw, w, d, h, 0.45, 3)

    return (w, d), emit


def _shelf(rng):
    w, d, h = rng.uniform(0.9, 1.8), rng.uniform(0.35, 0.5), rng.uniform(1.8, 2.2)
    n_boards = int(rng.integers(4, 7))

    def emit(b: _Builder, c, yaw):
        t = 0.02
        refl = b.reflectance("wood")
        for su in (-1, 1):
            p = _to_world((su * (w / 2 - t / 2), 0.0), c, yaw)
            b.box(p[0], p[1], 0.0, t, d, h, yaw, "wood", "shelf", refl)
        p = _to_world((0.0, -d / 2 + 0.005), c, yaw)  # back panel towards the wall
        b.box(p[0], p[1], 0.0, w - 2 * t, 0.01, h, yaw, "wood", "shelf", refl)
        zs = np.linspace(0.08, h - t, n_boards)
        for z in zs:
            b.box(c[0], c[1], z, w - 2 * t, d - 0.01, t, yaw, "wood", "shelf", refl)
        gap = zs[1] - zs[0] - t
        for z in zs[:-1]:
            _cardboard_boxes_on(b, c, yaw, w - 2 * t - 0.02, d - 0.05, z + t, gap - 0.03, 3, 0.08)

    return (w, d), emit


def _cabinet(rng):
    tall = rng.random() < 0.5
    w, d = rng.uniform(0.6, 1.2), rng.uniform(0.4, 0.6)
    h = rng.uniform(1.8, 2.0) if tall else rng.uniform(0.9, 1.1)
    material = "grey_cardboard" if rng.random() < 0.5 else "wood"

    def emit(b: _Builder, c, yaw):
        b.box(c[0], c[1], 0.0, w, d, h, yaw, material, "cabinet")
        if not tall:
            _cardboard_boxes_on(b, c, yaw, w, d, h, 0.4, 1)

    return (w, d), emit


def _box_stack(rng):
    w, d = rng.uniform(0.4, 0.8), rng.uniform(0.3, 0.6)
    n = int(rng.integers(1, 4))
    heights = rng.uniform(0.25, 0.5, size=n)
    shrink = rng.uniform(0.75, 0.95, size=n)
    turns = rng.uniform(-0.3, 0.3, size=n)

    def emit(b: _Builder, c, yaw):
        z, sx, sy = 0.0, w, d
        for k in range(n):
            b.box(c[0], c[1], z, sx, sy, heights[k], yaw + (turns[k] if k else 0.0), "grey_cardboard", "box")
            z += heights[k]
            sx, sy = sx * shrink[k], sy * shrink[k]

    return (w, d), emit


def _pillar(rng, H: float):
    s = rng.uniform(0.35, 0.5)

    def emit(b: _Builder, c, yaw):
        b.box(c[0], c[1], 0.0, s, s, H, yaw, "white_plaster", "pillar")

    return (s, s), emit


# ---------------------------------------------------------------------------------------------


def _room_polygon(rng) -> tuple[np.ndarray, float, float]:
    """Room footprint (K, 2) CCW in the world frame, its yaw and its height."""
    W, D, H = rng.uniform(11.5, 12.5), rng.uniform(8.8, 9.6), rng.uniform(3.5, 4.0)
    yaw = rng.choice([-1.0, 1.0]) * math.radians(rng.uniform(4.0, 14.0))
    robot_uv = np.array([rng.uniform(-1.6, 1.6), rng.uniform(-0.3, 0.3)])
    corners = np.array([[-W / 2, -D / 2], [W / 2, -D / 2], [W / 2, D / 2], [-W / 2, D / 2]])
    k = int(rng.integers(0, 4))  # the chamfered corner: breaks the rectangle's symmetry
    cut = rng.uniform(1.5, 2.5)
    prev, here, nxt = corners[k - 1], corners[k], corners[(k + 1) % 4]
    a = here + cut * (prev - here) / np.linalg.norm(prev - here)
    c = here + cut * (nxt - here) / np.linalg.norm(nxt - here)
    poly = np.concatenate([corners[:k], [a, c], corners[k + 1 :]])
    world = (poly - robot_uv) @ _rot2(yaw).T
    return world, yaw, H


def _shell(b: _Builder, room: _Room, H: float) -> None:
    """Floor, ceiling and walls as one watertight prism seen from inside (normals inward)."""
    P = room.poly
    K = len(P)
    V = np.concatenate([np.c_[P, np.zeros(K)], np.c_[P, np.full(K, H)]])
    i = np.arange(1, K - 1)
    floor = np.stack([np.zeros_like(i), i, i + 1], axis=1)  # normal +z
    ceiling = np.stack([np.zeros_like(i), i + 1, i], axis=1) + K  # normal -z
    a0, b0 = np.arange(K), (np.arange(K) + 1) % K
    a1, b1 = a0 + K, b0 + K
    walls = np.concatenate([np.stack([a0, b1, b0], 1), np.stack([a0, a1, b1], 1)])  # normal inward
    b.add(
        V,
        [
            (floor, b.reflectance("grey_cardboard"), "floor"),
            (ceiling, b.reflectance("white_plaster"), "ceiling"),
            (walls, b.reflectance("white_plaster"), "wall"),
        ],
    )


def _fence(b: _Builder, rng) -> float:
    """Octagonal cell fence; returns its circumradius."""
    R = rng.uniform(2.65, 2.9)
    yaw0 = rng.uniform(0, 2 * math.pi)
    gate = int(rng.integers(0, 8))
    ang = yaw0 + np.arange(9) * (2 * math.pi / 8)
    pts = R * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    refl_post, refl_mesh = b.reflectance("wood"), b.reflectance("black_board")
    post = 0.06
    for k in range(8):
        b.box(pts[k, 0], pts[k, 1], 0.0, post, post, 2.0, ang[k], "wood", "fence", refl_post)
    for k in range(8):
        if k == gate:
            continue
        p, q = pts[k], pts[k + 1]
        side = float(np.linalg.norm(q - p))
        t = (q - p) / side
        yaw = math.atan2(t[1], t[0])
        inner = side - post
        mid = (p + q) / 2
        for z in (0.17, 1.07, 1.93):  # horizontal rails
            b.box(mid[0], mid[1], z, inner, 0.02, 0.03, yaw, "black_board", "fence", refl_mesh)
        n_bars = int(inner // 0.12)
        us = (np.arange(n_bars) - (n_bars - 1) / 2) * (inner / n_bars)
        for u in us:  # vertical bars of the wire-mesh panel
            c = mid + u * t
            b.box(c[0], c[1], 0.15, 0.015, 0.015, 1.83, yaw, "black_board", "fence", refl_mesh)
    return R


def laboratory(seed: int = 0) -> Scene:
    """The default laboratory around the robot cell, generated from ``seed``.

    Parameters
    ----------
    seed : int
        Seed of the ``numpy.random.default_rng`` stream that fixes every size, position and
        reflectance. The same seed gives the same mesh (vertices, faces, reflectance) bytes.

    Returns
    -------
    Scene
        A few thousand triangles in the robot base frame (z = 0 is the floor), labels per face
        (:data:`LABEL_NAMES`).
    """
    rng = np.random.default_rng(seed)
    b = _Builder(rng)
    poly, room_yaw, H = _room_polygon(rng)
    room = _Room(poly)
    _shell(b, room, H)
    R_fence = _fence(b, rng)
    placer = _Placer(room, keep_out_radius=R_fence + 0.3)

    # the black rubber mat lies on the floor inside the cell (below the clear cylinder)
    ang, r = rng.uniform(0, 2 * math.pi), rng.uniform(1.2, 1.6)
    b.box(r * math.cos(ang), r * math.sin(ang), 0.0, 1.0, 0.6, 0.01, rng.uniform(0, math.pi), "black_rubber", "mat")

    # wall features: door and black board on different walls, pilasters; they reserve floor space
    walls = np.argsort(-room.lengths, kind="stable")  # long walls, short walls, the chamfer
    door_wall, board_wall = int(walls[int(rng.integers(0, 2))]), int(walls[int(rng.integers(2, 4))])
    for wall, kind in ((door_wall, "door"), (board_wall, "board")):
        L = room.lengths[wall]
        w = 1.0 if kind == "door" else rng.uniform(1.5, 2.2)
        s = rng.uniform(0.3 + w / 2, L - 0.3 - w / 2)
        t, n = room.t[wall], room.n[wall]
        yaw = math.atan2(t[1], t[0])
        if kind == "door":
            p = room.poly[wall] + s * t + n * 0.02
            b.box(p[0], p[1], 0.0, w, 0.04, 2.05, yaw, "wood", "door")
            placer.take(_Rect(room.poly[wall] + s * t + n * 0.6, (0.7, 0.6), yaw))  # keep the door free
        else:
            p = room.poly[wall] + s * t + n * 0.01
            b.box(p[0], p[1], 0.9, w, 0.02, 1.2, yaw, "black_board", "board")
    for wall in walls[:2]:
        t, n = room.t[wall], room.n[wall]
        yaw = math.atan2(t[1], t[0])
        for _ in range(int(rng.integers(1, 3))):
            s = rng.uniform(1.0, room.lengths[wall] - 1.0)
            depth, width = rng.uniform(0.15, 0.3), rng.uniform(0.3, 0.5)
            rect = _Rect(room.poly[wall] + s * t + n * (depth / 2), (width / 2, depth / 2), yaw)
            if placer.fits(rect, -0.01, 0.3):
                placer.take(rect)
                b.box(rect.c[0], rect.c[1], 0.0, width, depth, H, yaw, "white_plaster", "pilaster")

    # furniture against the walls: walk along each wall, a random item or a gap at each slot
    makers = (_shelf, _cabinet, _table)
    for wall in range(len(room.poly)):
        t, n, L = room.t[wall], room.n[wall], room.lengths[wall]
        s = rng.uniform(0.1, 0.8)
        while s < L - 0.5:
            if rng.random() < 0.25:
                s += rng.uniform(0.4, 1.2)
                continue
            (w, d), emit = makers[int(rng.integers(0, len(makers)))](rng)
            yaw = math.atan2(t[1], t[0]) + math.radians(rng.uniform(-1.5, 1.5))
            c = room.poly[wall] + (s + w / 2) * t + n * (d / 2 + 0.06)
            rect = _Rect(c, (w / 2, d / 2), yaw)
            if placer.fits(rect, 0.02, 0.05):
                placer.take(rect)
                emit(b, c, yaw)
                s += w + rng.uniform(0.05, 0.5)
            else:
                s += 0.3

    # free-standing items at any yaw in the ring between the fence and the walls
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    wanted = [("pillar", 2), ("table", 3), ("stack", 4)]
    for kind, count in wanted:
        placed = attempts = 0
        while placed < count and attempts < 200:
            attempts += 1
            if kind == "pillar":
                (w, d), emit = _pillar(rng, H)
                yaw = room_yaw  # pillars follow the building grid
            else:
                (w, d), emit = (_table if kind == "table" else _box_stack)(rng)
                yaw = rng.uniform(0, math.pi)
            c = rng.uniform(lo, hi)
            rect = _Rect(c, (w / 2, d / 2), yaw)
            if placer.fits(rect, 0.3 if kind != "pillar" else 0.8, 0.5):
                placer.take(rect)
                emit(b, c, yaw)
                placed += 1

    # the robot controller cabinet next to the gate outside the fence, where it fits
    for _ in range(50):
        ang, r = rng.uniform(0, 2 * math.pi), rng.uniform(R_fence + 0.7, R_fence + 1.5)
        c = np.array([r * math.cos(ang), r * math.sin(ang)])
        rect = _Rect(c, (0.4, 0.3), ang)
        if placer.fits(rect, 0.1, 0.2):
            placer.take(rect)
            b.box(c[0], c[1], 0.0, 0.8, 0.6, 1.2, ang + math.pi / 2, "wood", "controller")
            break

    # under the ceiling: a ventilation duct across the room and two rows of lamps
    u_axis = _rot2(room_yaw)[:, 0]
    v_axis = _rot2(room_yaw)[:, 1]
    centre = poly.mean(axis=0)
    v_duct = rng.uniform(-2.5, 2.5)
    p0 = centre + v_duct * v_axis
    s0, s1 = room.clip_line(p0 + 0.2 * v_axis, u_axis, 0.05)
    s0b, s1b = room.clip_line(p0 - 0.2 * v_axis, u_axis, 0.05)
    s0, s1 = max(s0, s0b), min(s1, s1b)
    if s1 > s0:
        c = p0 + 0.5 * (s0 + s1) * u_axis
        b.box(c[0], c[1], H - 0.37, s1 - s0, 0.4, 0.35, room_yaw, "grey_cardboard", "duct")
    refl_lamp = b.reflectance("white_plaster")
    for v in (-1.6, 1.6):
        if abs(v - v_duct) < 0.6:
            v = v + (1.2 if v > v_duct else -1.2)
        for u in (-3.5, 0.0, 3.5):
            c = centre + (u + rng.uniform(-0.3, 0.3)) * u_axis + v * v_axis
            rect = _Rect(c, (0.65, 0.15), room_yaw)
            if room.inside(rect.corners(), 0.1):
                b.box(c[0], c[1], H - 0.5, 1.2, 0.2, 0.06, room_yaw, "white_plaster", "lamp", refl_lamp)

    V, F, refl, labels = b.build()
    mesh = trimesh.Trimesh(vertices=V, faces=F, process=False, validate=False)
    return Scene(mesh=mesh, reflectance=refl, name=f"laboratory(seed={seed})", labels=labels, label_names=LABEL_NAMES)
