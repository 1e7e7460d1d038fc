import numpy as np
import pytest

from nearfield.basis import basis_fingerprint, truncation_rank
from nearfield.decompose import build_basis
from nearfield.geometry import ArrayGeometry, Rectangle
from nearfield.steering import steering_matrix


def small_case(n=48, side=30.0, distance=60.0, step=1.5):
    elements = ArrayGeometry.ula(n, 0.5, "y").positions_wl
    points = Rectangle(distance, distance + side, -side / 2, side / 2).sample(step)
    return elements, points


@pytest.mark.parametrize("method", ["randomized", "svd"])
def test_basis_reproduces_A_and_is_orthonormal(method):
    elements, points = small_case()
    basis = build_basis(elements, points, method=method)
    A = steering_matrix(elements, points)
    assert basis.rank < basis.n_elements
    np.testing.assert_allclose(basis.B.conj().T @ basis.B, np.eye(basis.rank), atol=1e-12)
    np.testing.assert_allclose(basis.S, basis.B.conj().T @ A, atol=1e-12)
    sigma = np.linalg.svd(A, compute_uv=False)
    # ||A - B S||_2 is the first discarded singular value, below 1e-10 sigma_1.
    err = np.linalg.norm(A - basis.B @ basis.S, 2)
    assert err <= 1e-10 * sigma[0] * 1.01
    assert basis.residual == pytest.approx(
        np.max(np.linalg.norm(A - basis.B @ basis.S, axis=0)), rel=1e-6
    )
    assert basis.rank == truncation_rank(sigma, 1e-10)


def test_randomized_and_full_svd_span_the_same_subspace():
    elements, points = small_case(n=64, side=40.0, step=1.0)
    fast = build_basis(elements, points, method="randomized")
    full = build_basis(elements, points, method="svd")
    assert fast.rank == full.rank
    for k in (fast.rank // 2, fast.rank - 10):
        P_fast = fast.B[:, :k] @ fast.B[:, :k].conj().T
        P_full = full.B[:, :k] @ full.B[:, :k].conj().T
        assert np.max(np.abs(P_fast - P_full)) < 1e-9
    sigma1 = full.singular_values[0]
    np.testing.assert_allclose(
        fast.singular_values[: fast.rank],
        full.singular_values[: full.rank],
        rtol=0,
        atol=1e-13 * sigma1,
    )


def test_fingerprint_changes_with_any_input():
    elements, points = small_case()
    base = basis_fingerprint(elements, points)
    assert base == basis_fingerprint(elements.copy(), points.copy())
    moved = points.copy()
    moved[3, 0] += 1e-9
    assert basis_fingerprint(elements, moved) != base
    assert basis_fingerprint(elements[:-1], points) != base
    assert basis_fingerprint(elements, points, 1e-9) != base


def test_empty_sample_set_is_refused():
    elements, _ = small_case()
    with pytest.raises(ValueError, match="no sample points"):
        build_basis(elements, np.empty((0, 2)))


@pytest.mark.parametrize("band", [False, True])
def test_a_streamed_build_bounds_its_residual_and_keeps_the_rank(band):
    """A build that never holds A (as for XL arrays and bands): its residual is an upper bound
    of every column's error, close to the direct one, and its rank is the full SVD's."""
    from nearfield.band import Band
    from nearfield.radio import Radio

    elements, points = small_case(n=64, side=40.0, step=1.0)
    radio = Radio(elements, band=Band(0.02, 9) if band else None)
    streamed = build_basis(radio, points, memory_limit_bytes=1)
    ratios = streamed.frequency_ratios()
    A = np.concatenate(
        [steering_matrix(elements, points, frequency_ratio=float(f)) for f in ratios], axis=1
    )
    direct = np.max(np.linalg.norm(A - streamed.B @ streamed.S, axis=0))
    # The streamed build makes a band's columns as the carrier's times a turn (mirrored
    # offsets), which agree with steering_matrix's direct ones to about 1e-15 of a unit column:
    # its residual bounds its own columns' error, so the direct one's up to that.
    assert direct <= streamed.residual + 1e-14
    assert streamed.residual <= 10 * direct + 1e-13
    np.testing.assert_allclose(streamed.B.conj().T @ streamed.B, np.eye(streamed.rank), atol=1e-12)
    sigma = np.linalg.svd(A, compute_uv=False)
    assert streamed.rank == truncation_rank(sigma, 1e-10)


@pytest.mark.parametrize("absolute", [False, True])
def test_streamed_band_columns_are_the_steering_vectors_at_each_frequency(absolute):
    """The streamed builder's columns (mirrored frequencies share one exponential) against
    the radio's own steering vectors at each node, every node and a subset."""
    from nearfield.band import Band
    from nearfield.decompose import ColumnSource
    from nearfield.radio import ElementPattern, Propagation, Radio

    elements, points = small_case(n=40, side=20.0, step=2.0)
    radio = Radio(
        elements,
        pattern=ElementPattern("cosine", 2.0) if absolute else ElementPattern(),
        propagation=Propagation("spherical", 1.0, 0.01) if absolute else Propagation(),
        band=Band(0.05, 7),
    )
    ratios = radio.band.node_ratios()
    source = ColumnSource(radio, points, ratios, 1.0)
    q = points.shape[0]
    for nodes in (None, [0, 3, 6, 1]):
        seen = set()
        for start, stop, block in source.blocks(nodes, block=37):
            i, first = divmod(start, q)
            expected = radio.steering_matrix(points[first : first + stop - start],
                                             frequency_ratio=float(ratios[i]))  # fmt: skip
            np.testing.assert_allclose(block, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
            seen.add(i)
        assert seen == set(range(7) if nodes is None else nodes)
