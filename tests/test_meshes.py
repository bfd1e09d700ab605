"""Mesh primitives and the car mesh: sizes, closedness, orientation, front/rear asymmetry."""

from __future__ import annotations

import numpy as np
import pytest

from uavguide.car import PRIUS
from uavguide.datasets.meshes import (
    ICO_FACES,
    ICO_VERTS,
    MeshPart,
    car_mesh,
    cone_z,
    cylinder_z,
    rocks_part,
    signed_volume,
    trees_part,
)
from uavguide.rules import SEM_CAR

CAR_LENGTH, CAR_WIDTH, CAR_HEIGHT = PRIUS.length_m, PRIUS.width_m, PRIUS.height_m


def _edges_closed(tris: np.ndarray) -> bool:
    """Every undirected edge is shared by exactly two triangles, in opposite directions."""
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    directed = {tuple(x) for x in e.tolist()}
    return len(directed) == len(e) and all((b, a) in directed for a, b in directed)


def test_car_description():
    assert (CAR_LENGTH, CAR_WIDTH, CAR_HEIGHT, PRIUS.centre_height_m) == (4.5, 1.8, 1.5, 0.75)
    assert PRIUS.front_point == (2.25, 0.0, 0.75)
    assert PRIUS.rear_point == (-2.25, 0.0, 0.75)
    assert PRIUS.front_axle_m + PRIUS.rear_axle_m == pytest.approx(PRIUS.wheelbase_m)


def test_car_dimensions_and_semantics():
    car = car_mesh()
    assert isinstance(car, MeshPart) and car.name == "car" and car.semantic == SEM_CAR
    v = car.vertices.astype(float)
    lo, hi = v.min(axis=0), v.max(axis=0)
    np.testing.assert_allclose(hi - lo, [CAR_LENGTH, CAR_WIDTH, CAR_HEIGHT], atol=0.02)
    np.testing.assert_allclose((hi[:2] + lo[:2]) / 2.0, [0.0, 0.0], atol=0.02)
    assert lo[2] == pytest.approx(0.0, abs=1e-6)  # wheels touch the ground at z = 0
    # Seen from above the car is mostly a saturated colour (stands out on snow).
    tri = v[car.triangles]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 x area
    up_area = np.maximum(normal[:, 2], 0.0)
    a = car.albedo
    red = (a[:, 0] > 0.6) & (a[:, 1] < 0.2) & (a[:, 2] < 0.2)
    assert np.any(np.all(a == np.float32(PRIUS.paint), axis=1))  # the body wears the paint
    assert up_area[red].sum() > 0.6 * up_area.sum()


def test_car_front_differs_from_rear():
    v = car_mesh().vertices.astype(float)
    front_quarter = v[v[:, 0] > CAR_LENGTH / 4.0]
    rear_half = v[v[:, 0] < 0.0]
    assert front_quarter[:, 2].max() < rear_half[:, 2].max() - 0.4  # low bonnet vs cabin
    # The roof's highest point is set back toward the rear.
    top = v[v[:, 2] > CAR_HEIGHT - 0.02]
    assert top[:, 0].mean() < -0.2
    # The tail is taller than the nose.
    assert v[v[:, 0] < -2.2][:, 2].max() > v[v[:, 0] > 2.2][:, 2].max() + 0.2


def test_car_mesh_closed_and_outward():
    car = car_mesh()
    assert _edges_closed(car.triangles)
    assert signed_volume(car.vertices, car.triangles) > 3.0  # [m^3] body ~ 4.5 x 1.7 x 1.0


@pytest.mark.parametrize(
    "maker", [lambda: cylinder_z(0.5, 0.0, 2.0), lambda: cone_z(1.0, 0.0, 3.0)]
)
def test_primitives_closed_and_outward(maker):
    v, t = maker()
    assert _edges_closed(t)
    assert signed_volume(v, t) > 0.0


def test_icosahedron_outward():
    assert _edges_closed(ICO_FACES)
    assert signed_volume(ICO_VERTS, ICO_FACES) > 0.0


def test_trees_and_rocks_parts():
    rng = np.random.default_rng(0)
    bases = np.array([[0.0, 0.0, 1.0], [10.0, 0.0, 2.0]])
    trees = trees_part(bases, np.array([3.0, 10.0]), rng)
    assert trees.vertices[:, 2].max() == pytest.approx(12.0, abs=1e-5)  # tip of the 10 m tree
    rocks = rocks_part(bases, np.array([0.5, 2.0]), rng)
    r = rocks.vertices[rocks.vertices[:, 0] > 5.0]
    assert np.ptp(r[:, 0]) > 1.2 or np.ptp(r[:, 1]) > 1.2
    assert np.ptp(r[:, 2]) < 1.5  # low
    assert np.abs(r[:, :2] - [10.0, 0.0]).max() <= 0.6 * 2.0 + 1e-6  # footprint bound
    for part in (trees, rocks):
        assert part.triangles.dtype == np.int32 and part.albedo.shape == part.triangles.shape


def test_meshpart_validation():
    with pytest.raises(ValueError, match="albedo"):
        MeshPart("x", np.zeros((3, 3), np.float32), np.array([[0, 1, 2]], np.int32), 0,
                 np.zeros((2, 3), np.float32))  # fmt: skip
    with pytest.raises(ValueError, match="out of range"):
        MeshPart("x", np.zeros((3, 3), np.float32), np.array([[0, 1, 5]], np.int32), 0,
                 np.zeros((1, 3), np.float32))  # fmt: skip
