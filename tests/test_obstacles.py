"""Nearest surface points of fixed obstacles: the seed's (13)–(15) and Remark 2."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agents.control.obstacles import (
    ObstacleSet,
    Sphere,
    box,
    column,
    prism,
    simple_polygon_problem,
)

L_SHAPE = ((0, 0), (4, 0), (4, 1), (1, 1), (1, 3), (0, 3))  # concave
SHAPES = [
    column((0.0, 0.0), 1.0, 0.0, 3.0),
    column((3.0, 1.0), 0.5),
    Sphere((0.0, 4.0, 2.0), 1.0),
    box((-3.0, -3.0, 0.0), (-1.0, -1.0, 2.0)),
    prism(L_SHAPE, 0.0, 4.0),
    prism(tuple(reversed(L_SHAPE)), 0.0, 4.0),  # the other orientation
]
points = arrays(np.float64, (16, 3), elements=st.floats(-6, 8))


def test_column_outside_inside_on_and_above() -> None:
    c = column((0.0, 0.0), 1.0, 0.0, 3.0)
    q = np.array([[3.0, 0, 1], [0.5, 0, 1], [1.0, 0, 1], [0, 0, 5], [0, 0, 1.5], [2, 0, 4]])
    m = c.nearest(q)
    np.testing.assert_allclose(m.signed, [2.0, -0.5, 0.0, 2.0, -1.0, np.sqrt(2.0)])
    np.testing.assert_allclose(m.normal[0], [1, 0, 0])
    np.testing.assert_allclose(m.normal[1], [1, 0, 0])  # inside: out through the side
    np.testing.assert_allclose(m.normal[2], [1, 0, 0])  # on the surface: the surface normal
    np.testing.assert_allclose(m.normal[3], [0, 0, 1])
    assert m.normal[4] @ m.normal[4] == pytest.approx(1.0)  # on the axis: some unit normal
    np.testing.assert_allclose(m.normal[5], [np.sqrt(0.5), 0, np.sqrt(0.5)])  # the rim
    np.testing.assert_allclose(m.point[5], [1, 0, 3])


def test_outside_normal_is_the_seeds_jacobian() -> None:
    """Outside, J = (q − q_o)ᵀ/‖q − q_o‖ exactly (15)."""
    rng = np.random.default_rng(0)
    q = rng.uniform(-6, 8, (500, 3))
    for s in SHAPES:
        m = s.nearest(q)
        out = m.signed > 1e-6
        d = q[out] - m.point[out]
        np.testing.assert_allclose(m.normal[out], d / np.linalg.norm(d, axis=1)[:, None],
                                   atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), m.signed[out], atol=1e-9)


def test_box_faces_and_corner() -> None:
    b = box((0, 0, 0), (2, 2, 2))
    q = np.array([[3.0, 1, 1], [3, 3, 3], [1.0, 1, 1.9], [1, 1, 1]])
    m = b.nearest(q)
    np.testing.assert_allclose(m.signed[:3], [1.0, np.sqrt(3), -0.1])
    np.testing.assert_allclose(m.normal[2], [0, 0, 1])
    assert m.signed[3] == pytest.approx(-1.0)


def test_concave_polygon_nearest_point_is_on_the_right_arm() -> None:
    p = prism(L_SHAPE, 0.0, 4.0)
    m = p.nearest(np.array([[2.0, 2.0, 1.0], [0.5, 2.0, 1.0], [2.0, 0.5, 1.0],
                            [0.8, 0.8, 1.0]]))
    np.testing.assert_allclose(m.point[0], [2.0, 1.0, 1.0])  # in the notch: the lower arm
    assert m.signed[0] == pytest.approx(1.0)
    assert m.signed[1] == pytest.approx(-0.5)  # inside the vertical arm
    assert m.signed[2] == pytest.approx(-0.5)  # inside the horizontal arm
    np.testing.assert_allclose(m.point[3], [1.0, 1.0, 1.0])  # inside, by the reflex corner
    assert m.signed[3] == pytest.approx(-np.sqrt(0.08))


@given(points)
def test_every_shape_is_finite_unit_normal_and_consistent(q) -> None:
    for s in SHAPES:
        m = s.nearest(q)
        assert np.all(np.isfinite(m.point)) and np.all(np.isfinite(m.signed))
        np.testing.assert_allclose(np.linalg.norm(m.normal, axis=1), 1.0, atol=1e-9)
        # the nearest point lies on the surface: its own distance is zero
        np.testing.assert_allclose(s.nearest(m.point).signed, 0.0, atol=1e-7)
        # |signed| is the distance to that point
        np.testing.assert_allclose(np.abs(m.signed), np.linalg.norm(q - m.point, axis=1),
                                   atol=1e-9)


@given(points)
def test_both_polygon_orientations_agree(q) -> None:
    a, b = SHAPES[4].nearest(q), SHAPES[5].nearest(q)
    np.testing.assert_allclose(a.signed, b.signed, atol=1e-9)
    # where the nearest point is unique the normals agree (on a vertex or the medial axis any
    # normal of the cone is right, and edge order picks one). A normal taken from a difference
    # of length d carries a rounding error of about eps·(coordinates)/d: 1e-8 at d = 1e-7 m, so
    # they are compared from d = 1e-4 m, where that error is below 1e-10
    same = np.all(np.abs(a.point - b.point) < 1e-9, axis=1) & (np.abs(a.signed) > 1e-4)
    np.testing.assert_allclose(a.normal[same], b.normal[same], atol=1e-9)


@given(points)
def test_obstacle_set_matches_each_shape(q) -> None:
    sset = ObstacleSet(SHAPES)
    signed, normal = sset.query(q)
    for k, s in enumerate(SHAPES):
        m = s.nearest(q)
        np.testing.assert_allclose(signed[:, k], m.signed, atol=1e-9)
        np.testing.assert_allclose(normal[:, k], m.normal, atol=1e-9)
    k, sd, _nm = sset.nearest_each(q)
    np.testing.assert_allclose(sd, signed.min(axis=1), atol=1e-12)


def test_obstacle_set_column_fast_path_matches_general_path() -> None:
    cols = [column((4, 6), 0.2), column((6, 2), 0.2), column((2, 0), 0.2, 0.0, 5.0)]
    sset = ObstacleSet(cols)
    q = np.random.default_rng(1).uniform(0, 8, (200, 3)) * [1, 1, 0.5] + [0, 0, 0.5]
    k, _sd, nm = sset.nearest_each(q)
    signed, normal = sset.query(q)
    np.testing.assert_array_equal(k, signed.argmin(axis=1))
    np.testing.assert_allclose(nm, normal[np.arange(200), k], atol=1e-12)


def test_the_column_side_query_is_the_general_one_bit_for_bit() -> None:
    """`ObstacleSet.query` on columns takes a short path where every point is level with every
    column and outside it (the barriers' every period); it gives the same bits as the general
    path, and declines every point that is above, below or inside a column."""
    cols = [column((4, 6), 0.2), column((6, 2), 0.2), column((2, 0), 0.2, 0.0, 5.0)]
    sset = ObstacleSet(cols)
    rng = np.random.default_rng(4)
    taken = 0
    for _ in range(300):
        q = rng.uniform([-1, -2, -1], [9, 9, 6.5], (int(rng.integers(1, 8)), 3))
        side = sset._columns_side(q)
        general = sset._columns(q)
        level = (q[:, 2] > 0.0).all() and (q[:, 2] < 5.0).all()
        outside = (general[0] > 1e-9).all()
        if side is None:
            assert not (level and outside)
            continue
        taken += 1
        assert level and outside
        np.testing.assert_array_equal(side[0], general[0])
        np.testing.assert_array_equal(side[1], general[1])
        got = sset.query(q)
        np.testing.assert_array_equal(got[0], general[0])
    assert taken > 50
    none = sset.query(np.zeros((0, 3)))  # no points (an agent that senses nobody yet)
    assert none[0].shape == (0, 3) and none[1].shape == (0, 3, 3)


@pytest.mark.parametrize(("verts", "bad"), [
    ([(0, 0), (1, 0), (0, 1)], None),
    (list(L_SHAPE), None),
    ([(0, 0), (2, 2), (2, 0), (0, 2)], "not simple"),  # a bow tie
    ([(0, 0), (1, 1), (2, 2)], "zero area"),
    ([(0, 0), (1, 1)], "at least 3"),
])
def test_simple_polygon_check(verts, bad) -> None:
    why = simple_polygon_problem(verts)
    assert (why is None) if bad is None else (bad in why)
