"""Triangle meshes of the scene: the ``MeshPart`` record, primitives, trees, rocks and the car.

Every mesh is plain numpy: vertices (V, 3) float32 [m], triangles (T, 3) int32 (CCW seen
from outside, so normals point out), one semantic id per part and one summer albedo per
triangle (T, 3) in [0, 1]. The renderer turns them into Open3D geometry.

The car is in its body frame: origin at the chassis centre on the ground, x forward,
y left, z up. Its front (low sloping bonnet, nose) differs from its back (cabin set back,
high Kamm tail), so the heading is observable in depth from above.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uavguide.car import PRIUS, Car
from uavguide.rules import SEM_CAR, SEM_OBJECT


@dataclass(frozen=True)
class MeshPart:
    """One triangle mesh of the scene with one semantic id."""

    name: str  # "terrain", "road", "trees", "rocks", "car"
    vertices: np.ndarray  # (V, 3) float32, world frame [m] (car: body frame)
    triangles: np.ndarray  # (T, 3) int32
    semantic: int  # SEM_* id of every triangle
    albedo: np.ndarray  # (T, 3) float32 in [0, 1], summer colour per triangle

    def __post_init__(self):
        v, t, a = self.vertices, self.triangles, self.albedo
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"MeshPart {self.name}: vertices must be (V, 3), got {v.shape}")
        if t.ndim != 2 or t.shape[1] != 3:
            raise ValueError(f"MeshPart {self.name}: triangles must be (T, 3), got {t.shape}")
        if a.shape != t.shape:
            raise ValueError(f"MeshPart {self.name}: albedo must be {t.shape}, got {a.shape}")
        if len(t) and (t.min() < 0 or t.max() >= len(v)):
            raise ValueError(f"MeshPart {self.name}: triangle index out of range")

    @property
    def n_triangles(self) -> int:
        return int(len(self.triangles))


def make_part(name: str, vertices, triangles, semantic: int, albedo) -> MeshPart:
    """A MeshPart with the project's dtypes; ``albedo`` is (3,) or (T, 3)."""
    tri = np.ascontiguousarray(triangles, dtype=np.int32).reshape(-1, 3)
    alb = np.asarray(albedo, dtype=np.float32)
    if alb.ndim == 1:
        alb = np.broadcast_to(alb, (len(tri), 3))
    return MeshPart(
        name=name,
        vertices=np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3),
        triangles=tri,
        semantic=int(semantic),
        albedo=np.ascontiguousarray(np.clip(alb, 0.0, 1.0), dtype=np.float32),
    )


def merge(pieces: list[tuple[np.ndarray, np.ndarray, np.ndarray]]):
    """Concatenate (vertices (V, 3), triangles (T, 3), albedo (T, 3)) pieces into one."""
    verts, tris, albs, offset = [], [], [], 0
    for v, t, a in pieces:
        verts.append(v)
        tris.append(t + offset)
        albs.append(np.broadcast_to(np.asarray(a, dtype=np.float32), (len(t), 3)))
        offset += len(v)
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32)
    return np.concatenate(verts), np.concatenate(tris), np.concatenate(albs)


def loft(sections: np.ndarray, cap: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Closed mesh through a sequence of rings.

    sections: (S, P, 3), S rings of P points each, every ring CCW seen from the ring's
    successor side looking back (i.e. CCW about the direction from ring 0 to ring S-1).
    Returns vertices (S*P + 2, 3) and triangles; the two end caps are fans around the
    ring centroids, so the mesh is closed and outward-facing.
    """
    s, p, _ = sections.shape
    verts = sections.reshape(-1, 3)
    i = np.arange(s - 1)[:, None]
    j = np.arange(p)[None, :]
    a = i * p + j
    b = i * p + (j + 1) % p
    c = (i + 1) * p + (j + 1) % p
    d = (i + 1) * p + j
    # Quad (a, b, c, d): a->b along the ring (CCW about the axis), a->d along the axis:
    # outward normal = (b - a) x (d - a) points out for a CCW ring.
    tris = np.concatenate([np.stack([a, d, b], -1), np.stack([b, d, c], -1)], axis=1)
    tris = tris.reshape(-1, 3)
    if cap:
        c0 = sections[0].mean(axis=0)
        c1 = sections[-1].mean(axis=0)
        i0, i1 = len(verts), len(verts) + 1
        verts = np.concatenate([verts, c0[None], c1[None]])
        jj = np.arange(p)
        cap0 = np.stack([np.full(p, i0), jj, (jj + 1) % p], -1)  # winding matches the sides
        last = (s - 1) * p
        cap1 = np.stack([np.full(p, i1), last + (jj + 1) % p, last + jj], -1)
        tris = np.concatenate([tris, cap0, cap1])
        # Orientation depends on the rings' winding: make it outward (positive volume).
        if signed_volume(verts, tris) < 0.0:
            tris = tris[:, ::-1]
    return verts, tris.astype(np.int64)


def signed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Signed volume [m^3] of a closed mesh: positive when its triangles face outwards."""
    t = np.asarray(vertices, dtype=float)[np.asarray(triangles)]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def cylinder_z(radius: float, z0: float, z1: float, n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Closed vertical prism (n sides) of ``radius`` from z0 to z1, axis through the origin."""
    ang = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros(n)], -1)
    sections = np.stack([ring + [0, 0, z0], ring + [0, 0, z1]])
    return loft(sections)


def cone_z(radius: float, z0: float, z1: float, n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Closed vertical cone: base ring of ``radius`` at z0, apex at z1."""
    ang = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(n, z0)], -1)
    verts = np.concatenate([ring, [[0.0, 0.0, z1]], [[0.0, 0.0, z0]]])
    j = np.arange(n)
    side = np.stack([j, (j + 1) % n, np.full(n, n)], -1)
    base = np.stack([np.full(n, n + 1), (j + 1) % n, j], -1)
    return verts, np.concatenate([side, base])


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    t = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [
            [-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0],
            [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
            [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1],
        ],
        dtype=float,
    )  # fmt: skip
    f = np.array(
        [
            [0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
            [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
            [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
            [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1],
        ]
    )  # fmt: skip
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


ICO_VERTS, ICO_FACES = _icosahedron()


def trees_part(bases: np.ndarray, heights: np.ndarray, rng: np.random.Generator) -> MeshPart:
    """Conifers (trunk prism + cone crown) standing at ``bases`` (K, 3) [m], ``heights`` (K,).

    The trunk starts 0.5 m below the base so no gap shows on sloping ground. Crown radius
    is 0.22-0.3 x height (so a 10 m tree is at most 3 m wide at the base of its crown).
    """
    pieces = []
    for base, h in zip(bases, heights, strict=True):
        trunk_r = 0.08 + 0.02 * h  # [m]
        crown_r = h * rng.uniform(0.22, 0.30)  # [m]
        crown_z0 = h * rng.uniform(0.18, 0.3)  # [m] crown starts above the trunk base
        tv, tt = cylinder_z(trunk_r, -0.5, crown_z0 + 0.2, n=6)
        cv, ct = cone_z(crown_r, crown_z0, h, n=8)
        green = np.array([0.10, 0.24, 0.09]) * rng.uniform(0.8, 1.2)
        pieces.append((tv + base, tt, np.array([0.28, 0.19, 0.11])))
        pieces.append((cv + base, ct, green))
    v, t, a = merge(pieces)
    return make_part("trees", v, t, SEM_OBJECT, a)


def tree_footprint_radius(height):
    """Largest horizontal radius [m] a tree of ``height`` [m] can have (see trees_part)."""
    return 0.30 * np.asarray(height)


def rocks_part(centers: np.ndarray, sizes: np.ndarray, rng: np.random.Generator) -> MeshPart:
    """Irregular low rocks: perturbed icosahedra of diameter ``sizes`` (K,) [m] at ``centers``.

    Each rock is flattened to 40-70 % height and sunk by a third of its height, so it sits
    in the ground. Footprint radius <= 0.6 x size.
    """
    pieces = []
    for c, size in zip(centers, sizes, strict=True):
        r = 0.5 * size * rng.uniform(0.75, 1.2, size=(len(ICO_VERTS), 1))  # (12, 1) [m]
        scale = np.array([1.0, rng.uniform(0.6, 1.0), rng.uniform(0.4, 0.7)])
        v = ICO_VERTS * r * scale
        yaw = rng.uniform(0.0, 2.0 * np.pi)
        cy, sy = np.cos(yaw), np.sin(yaw)
        v = v @ np.array([[cy, sy, 0.0], [-sy, cy, 0.0], [0.0, 0.0, 1.0]])
        v[:, 2] -= 0.33 * v[:, 2].max()
        grey = np.full(3, rng.uniform(0.38, 0.55)) + rng.uniform(-0.03, 0.03, 3)
        alb = grey + rng.uniform(-0.04, 0.04, size=(len(ICO_FACES), 1))
        pieces.append((v + c, ICO_FACES, alb))
    v, t, a = merge(pieces)
    return make_part("rocks", v, t, SEM_OBJECT, a)


def rock_footprint_radius(size):
    """Largest horizontal radius [m] of a rock of diameter ``size`` [m] (see rocks_part)."""
    return 0.6 * np.asarray(size)


_CAR_BOTTOM_Z = 0.18  # [m] underbody (ground clearance)
_CAR_BELT_Z = 0.90  # [m] belt line: the greenhouse above it is narrower


_CAR_GLASS = (0.08, 0.09, 0.12)  # albedo of the windows
_CAR_TYRE = (0.04, 0.04, 0.04)  # albedo of the tyres


def car_mesh(car: Car = PRIUS, paint=None) -> MeshPart:
    """Closed mesh of ``car`` (its axles, wheels and paint) in the body frame (x forward,
    y left, z up, origin on the ground below the chassis centre), semantic SEM_CAR:
    painted body, dark glass and tyres. ``paint`` (r, g, b) in [0, 1] overrides
    ``car.paint``. The side profile (``car.profile``) spans the car's length, width and
    height; ``car_body_rows`` says which triangles wear the paint."""
    rings = []
    for x, top, w, wt in car.profile:
        belt = min(_CAR_BELT_Z, top - 0.06)
        # Ring around the x axis: loft() orients the faces outwards whatever the winding.
        ring = [
            (x, w / 2, _CAR_BOTTOM_Z),
            (x, w / 2, belt),
            (x, wt / 2, top),
            (x, -wt / 2, top),
            (x, -w / 2, belt),
            (x, -w / 2, _CAR_BOTTOM_Z),
        ]
        rings.append(ring)
    body_v, body_t = loft(np.array(rings, dtype=float))
    # Glass: the steep side faces of the greenhouse (above the belt line, over the cabin).
    tri = body_v[body_t]  # (T, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
    centre = tri.mean(axis=1)
    glass = (centre[:, 2] > _CAR_BELT_Z + 0.02) & (np.abs(normal[:, 2]) < 0.8)
    paint = car.paint if paint is None else paint
    body_a = np.tile(np.asarray(paint, dtype=np.float32), (len(body_t), 1))
    body_a[glass] = _CAR_GLASS
    pieces = [(body_v, body_t, body_a)]
    ang = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    r, ww = car.wheel_radius_m, car.wheel_width_m  # [m]
    for ax in (car.front_axle_m, -car.rear_axle_m):  # [m] axle x, body frame
        for side in (1.0, -1.0):
            yc = side * car.track_m / 2.0
            # Ring in the x-z plane, CCW about +y, extruded from y- to y+.
            ring = np.stack(
                [
                    ax + r * np.cos(ang),
                    np.zeros_like(ang),
                    r + r * np.sin(-ang),
                ],
                -1,
            )
            sec = np.stack([ring + [0, yc - ww / 2, 0], ring + [0, yc + ww / 2, 0]])
            wv, wt = loft(sec)
            pieces.append((wv, wt, np.array(_CAR_TYRE)))
    v, t, a = merge(pieces)
    return make_part("car", v, t, SEM_CAR, a)


def car_body_rows(part: MeshPart, paint) -> np.ndarray:
    """(T,) bool: the triangles of a car mesh that wear ``paint`` (its body, not the glass
    or the tyres), found by their albedo; a repaint (``Renderer.set_car_paint``) changes
    these rows only."""
    return np.all(part.albedo == np.asarray(paint, dtype=np.float32), axis=1)
