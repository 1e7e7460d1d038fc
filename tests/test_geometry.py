import numpy as np
import pytest

from nearfield.geometry import ArrayGeometry, Polygon, Rectangle, RegionUnion


def test_ula_is_ordered_along_its_axis_and_centred():
    arr = ArrayGeometry.ula(4, 0.5, "y", (1.0, 2.0))
    np.testing.assert_allclose(
        arr.positions_wl, [[1.0, 1.25], [1.0, 1.75], [1.0, 2.25], [1.0, 2.75]]
    )
    along_x = ArrayGeometry.ula(3, 2.0, "x")
    np.testing.assert_allclose(along_x.positions_wl[:, 0], [-2.0, 0.0, 2.0])


def test_paper_ula_spans_500_wavelengths():
    arr = ArrayGeometry.ula(1000, 0.5, "y")
    assert arr.n_elements == 1000
    assert arr.positions_wl[-1, 1] - arr.positions_wl[0, 1] == pytest.approx(499.5)


def test_paper_rectangle_has_10201_points_including_all_edges():
    pts = Rectangle(2000, 2500, 0, 500).sample(5)
    assert pts.shape == (10201, 2)
    assert set(np.unique(pts[:, 0])) == {2000 + 5 * i for i in range(101)}
    assert {2000.0, 2500.0} <= set(pts[:, 0])
    assert {0.0, 500.0} <= set(pts[:, 1])


def test_rectangle_grid_follows_the_floor_rule():
    # side 10, step 3: x0 + {0, 3, 6, 9}; the far edge is not a multiple, so absent.
    pts = Rectangle(0, 10, 0, 3).sample(3)
    assert sorted(set(pts[:, 0])) == [0, 3, 6, 9]
    assert sorted(set(pts[:, 1])) == [0, 3]


@pytest.mark.parametrize(
    ("args", "message"),
    [((1, 0, 0, 1), "x0 < x1"), ((0, 1, 1, 1), "y0 < y1"), ((0, np.inf, 0, 1), "finite")],
)
def test_bad_rectangles_are_refused(args, message):
    with pytest.raises(ValueError, match=message):
        Rectangle(*args)


def test_polygon_keeps_lattice_points_inside_and_on_edges():
    tri = Polygon(np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]]))
    pts = tri.sample(1.0)
    expected = {(i, j) for i in range(5) for j in range(5) if i + j <= 4}
    assert {tuple(p) for p in pts} == expected


def test_polygon_contains_against_a_square():
    square = Polygon(np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]))
    probe = np.array([[1.0, 1.0], [2.0, 1.0], [2.1, 1.0], [-0.1, -0.1], [0.0, 0.0]])
    np.testing.assert_array_equal(square.contains(probe), [True, True, False, False, True])


@pytest.mark.parametrize(
    ("vertices", "message"),
    [([[0, 0], [1, 1]], "at least 3"), ([[0, 0], [1, 1], [2, 2]], "zero area")],
)
def test_degenerate_polygons_are_refused(vertices, message):
    with pytest.raises(ValueError, match=message):
        Polygon(np.array(vertices, dtype=float))


def test_union_counts_shared_points_once():
    a = Rectangle(0, 10, 0, 10)
    b = Rectangle(5, 15, 5, 15)
    union = RegionUnion((a, b))
    pts = union.sample(1.0)
    expected = {(float(x), float(y)) for x in range(11) for y in range(11)}
    expected |= {(float(x), float(y)) for x in range(5, 16) for y in range(5, 16)}
    assert len(pts) == len(expected) == 121 + 121 - 36
    assert {tuple(p) for p in pts} == expected
    assert union.contains(np.array([[12.0, 12.0], [12.0, 2.0]])).tolist() == [True, False]


def test_scaling_converts_every_coordinate():
    r = Rectangle(1, 2, 3, 4).scaled(10)
    assert r.bounds == (10, 20, 30, 40)
