import numpy as np
import pytest

from nearfield.geometry import ArrayGeometry, Box, Polygon, Prism, Rectangle, RegionUnion
from nearfield.points import all_finite


def test_ula_is_ordered_along_its_axis_and_centred():
    arr = ArrayGeometry.ula(4, 0.5, "y", (1.0, 2.0))
    np.testing.assert_allclose(
        arr.positions_wl, [[1.0, 1.25, 0], [1.0, 1.75, 0], [1.0, 2.25, 0], [1.0, 2.75, 0]]
    )
    along_x = ArrayGeometry.ula(3, 2.0, "x")
    np.testing.assert_allclose(along_x.positions_wl[:, 0], [-2.0, 0.0, 2.0])


def test_paper_ula_spans_500_wavelengths():
    arr = ArrayGeometry.ula(1000, 0.5, "y")
    assert arr.n_elements == 1000
    assert arr.positions_wl[-1, 1] - arr.positions_wl[0, 1] == pytest.approx(499.5)


def test_paper_rectangle_has_10201_points_including_all_edges():
    pts = Rectangle(2000, 2500, 0, 500).sample(5)
    assert pts.shape == (10201, 3)
    assert not pts[:, 2].any()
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
    expected = {(i, j, 0) for i in range(5) for j in range(5) if i + j <= 4}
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
    expected = {(float(x), float(y), 0.0) for x in range(11) for y in range(11)}
    expected |= {(float(x), float(y), 0.0) for x in range(5, 16) for y in range(5, 16)}
    assert len(pts) == len(expected) == 121 + 121 - 36
    assert {tuple(p) for p in pts} == expected
    assert union.contains(np.array([[12.0, 12.0], [12.0, 2.0]])).tolist() == [True, False]


def test_scaling_converts_every_coordinate():
    r = Rectangle(1, 2, 3, 4, 0.5).scaled(10)
    np.testing.assert_array_equal(r.bounds, [[10, 20], [30, 40], [5, 5]])


# --- 3-D -------------------------------------------------------------------------------


def test_upa_element_order_follows_the_documented_formula():
    # n = row * C + col, row 0 at the most negative B, col 0 at the most negative A:
    # position = center + (col - (C-1)/2) s_A e_A + (row - (R-1)/2) s_B e_B.
    rows, cols, s_a, s_b = 3, 4, 0.5, 0.7
    center = np.array([1.0, -2.0, 3.0])
    for plane in ("xy", "yx", "xz", "zx", "yz", "zy"):
        arr = ArrayGeometry.upa(rows, cols, (s_a, s_b), plane, center)
        e_a = np.eye(3)["xyz".index(plane[0])]
        e_b = np.eye(3)["xyz".index(plane[1])]
        for n in range(rows * cols):
            row, col = divmod(n, cols)
            expected = (
                center + (col - (cols - 1) / 2) * s_a * e_a + (row - (rows - 1) / 2) * s_b * e_b
            )
            np.testing.assert_allclose(arr.positions_wl[n], expected, atol=1e-15)


def test_ula_along_z_with_a_3d_centre():
    arr = ArrayGeometry.ula(3, 1.0, "z", (0.0, 1.0, 10.0))
    np.testing.assert_allclose(arr.positions_wl, [[0, 1, 9], [0, 1, 10], [0, 1, 11]])


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: ArrayGeometry.upa(0, 4), "rows"),
        (lambda: ArrayGeometry.upa(4, 4, 0.5, "xx"), "plane"),
        (lambda: ArrayGeometry.upa(4, 4, (0.5, -1)), "spacing"),
        (lambda: Box(0, 1, 0, 1, 2, 1), "z0 < z1"),
        (lambda: Prism(np.array([[0.0, 0], [1, 0], [0, 1]]), 3, 1), "z0 < z1"),
        (lambda: Prism(np.array([[0.0, 0], [1, 0]]), 0, 1), "at least 3"),
        (lambda: Polygon(np.array([[0.0, 0], [2, 2], [2, 0], [0, 2]])), "self-intersecting"),
    ],
)
def test_bad_3d_shapes_and_arrays_are_refused(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_box_is_sampled_like_three_rectangles_side_by_side():
    pts = Box(0, 10, 0, 4, 1, 3).sample(2)
    assert pts.shape == (6 * 3 * 2, 3)
    assert {tuple(p) for p in pts} == {
        (x, y, z) for x in range(0, 11, 2) for y in range(0, 5, 2) for z in (1, 3)
    }
    # x-major, then y, then z
    np.testing.assert_array_equal(pts[:3], [[0, 0, 1], [0, 0, 3], [0, 2, 1]])


def test_prism_takes_the_polygon_samples_at_every_height():
    tri = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
    pts = Prism(tri, 0, 2).sample(1.0)
    flat = {(i, j) for i in range(5) for j in range(5) if i + j <= 4}
    assert {tuple(p) for p in pts} == {(i, j, z) for i, j in flat for z in (0, 1, 2)}
    assert Prism(tri, 0, 2).contains([[1, 1, 1.5], [1, 1, 2.5], [3, 3, 1]]).tolist() == [
        True,
        False,
        False,
    ]


def test_horizontal_slices_contain_only_points_at_their_height():
    rect = Rectangle(0, 2, 0, 2, z=1.5)
    assert rect.contains([[1, 1, 1.5], [1, 1, 0]]).tolist() == [True, False]
    assert rect.contains([[1, 1]]).tolist() == [False]
    assert Rectangle(0, 2, 0, 2).contains([[1, 1]]).tolist() == [True]
    union = RegionUnion((Box(0, 1, 0, 1, 0, 1), Rectangle(0, 1, 0, 1, z=1)))
    assert len(union.sample(0.5)) == 27  # the slice at z = 1 is the box's top face


@pytest.mark.parametrize("size", [0, 1, 3, 8, 9, 400])
def test_all_finite_finds_a_nan_or_an_infinity_anywhere(size):
    """A few values are checked one by one, many by numpy: both find any non-finite entry."""
    rng = np.random.default_rng(size)
    values = (rng.standard_normal(size) * 1e307).reshape(-1, 1) if size else np.zeros((0, 3))
    assert all_finite(values)
    for bad in (np.nan, np.inf, -np.inf):
        for where in {0, size // 2, size - 1} if size else ():
            spoilt = values.copy()
            spoilt.flat[where] = bad
            assert not all_finite(spoilt)
