import cmath
import math
import pickle

import numpy as np
import pytest

from nearfield.geometry import ArrayGeometry
from nearfield.radio import ElementPattern, Propagation, Radio
from nearfield.steering import steering_matrix, steering_vector
from tests.tolerance import assert_close


def _per_element(elements, point):
    """The documented formula, one element at a time, in plain Python (z = 0 when omitted)."""
    n = len(elements)
    point = list(point) + [0.0] * (3 - len(point))
    return [
        cmath.exp(-2j * math.pi * math.dist(point, list(e) + [0.0] * (3 - len(e)))) / math.sqrt(n)
        for e in elements
    ]


@pytest.fixture(scope="module")
def geometry():
    rng = np.random.default_rng(3)
    elements = ArrayGeometry.ula(37, 0.5, "y").positions_wl
    points = np.column_stack([rng.uniform(50, 3000, 20), rng.uniform(-800, 800, 20)])
    return elements, points


def test_steering_matrix_matches_the_per_element_formula(geometry):
    elements, points = geometry
    A = steering_matrix(elements, points)
    expected = np.array([_per_element(elements.tolist(), p) for p in points.tolist()]).T
    np.testing.assert_allclose(A, expected, rtol=0, atol=1e-12)


def test_steering_vector_is_the_matrix_column_and_unit_norm(geometry):
    elements, points = geometry
    A = steering_matrix(elements, points)
    for j in (0, 7, 19):
        a = steering_vector(elements, points[j])
        np.testing.assert_array_equal(a, A[:, j])
    assert_close(np.linalg.norm(A, axis=0), np.ones(A.shape[1]), rel=1e-13)


def test_complex64_steering_is_accurate_to_float32_rounding(geometry):
    elements, points = geometry
    exact = steering_matrix(elements, points)
    single = steering_matrix(elements, points, dtype=np.complex64)
    assert single.dtype == np.complex64
    assert np.max(np.abs(single - exact)) * math.sqrt(len(elements)) < 1e-6


def test_mrt_gives_zero_db_at_the_user(geometry):
    elements, points = geometry
    a = steering_vector(elements, points[0])
    assert abs(np.vdot(a, a)) ** 2 == pytest.approx(1.0, rel=1e-14)


def test_column_major_steering_holds_the_same_values(geometry):
    elements, points = geometry
    rows_first = steering_matrix(elements, points, order="F")
    assert rows_first.flags.f_contiguous
    np.testing.assert_array_equal(rows_first, steering_matrix(elements, points))
    with pytest.raises(ValueError, match="order"):
        steering_matrix(elements, points, order="K")


# --- 3-D arrays, element patterns, spherical spreading, frequencies --------------------


def _radio_formula(elements, point, *, ratio=1.0, pattern=None, tx_power_w=None, lam_m=None):
    """a_n = amp_n g_n exp(-j 2 pi (f/fc) d_n), per element in plain Python (docs/api.md)."""
    n = len(elements)
    out = []
    for e in elements:
        d = math.dist(point, e)
        if tx_power_w is None:
            amp = 1 / math.sqrt(n)
        else:
            amp = math.sqrt(tx_power_w) / (math.sqrt(4 * math.pi) * d * lam_m)
        g = 1.0
        if pattern is not None:
            exponent, normal = pattern
            cos = sum((p - q) * c for p, q, c in zip(point, e, normal, strict=True)) / d
            g = max(0.0, cos) ** exponent
        out.append(amp * g * cmath.exp(-2j * math.pi * ratio * d))
    return out


ARRAYS_3D = {
    "ula-z": ArrayGeometry.ula(9, 0.5, "z", (0.0, 1.0, 2.0)),
    "upa-yz": ArrayGeometry.upa(4, 5, (0.5, 0.6), "yz", (0.0, 0.0, 1.0)),
    "upa-zx": ArrayGeometry.upa(3, 3, 0.5, "zx"),
    "positions": ArrayGeometry(np.array([[0.0, 0, 0], [0.3, 1, -2], [-1, 0.5, 0.7]])),
}


@pytest.mark.parametrize("kind", sorted(ARRAYS_3D))
def test_3d_steering_matches_the_formula_for_every_array_kind(kind):
    elements = ARRAYS_3D[kind].positions_wl
    rng = np.random.default_rng(len(kind))
    points = rng.uniform(-40, 40, (12, 3)) + np.array([60.0, 0.0, 0.0])
    A = steering_matrix(elements, points)
    expected = np.array([_radio_formula(elements.tolist(), p) for p in points.tolist()]).T
    np.testing.assert_allclose(A, expected, rtol=0, atol=1e-12)


def test_a_2d_point_is_the_same_point_at_z_zero_bit_for_bit():
    elements = ArrayGeometry.ula(40, 0.5, "y").positions_wl
    flat = np.array([[100.0, 3.0], [250.5, -40.25]])
    explicit = np.column_stack([flat, np.zeros(2)])
    np.testing.assert_array_equal(
        steering_matrix(elements, flat), steering_matrix(elements, explicit)
    )
    np.testing.assert_array_equal(
        steering_matrix(elements[:, :2], flat), steering_matrix(elements, explicit)
    )


def test_friis_at_a_single_isotropic_element():
    # One element, 1 W: the power density at d metres is 1 / (4 pi d^2) W/m^2 (free space).
    lam = 299792458 / 28e9
    radio = Radio(
        np.zeros((1, 3)), propagation=Propagation("spherical", 1.0, metres_per_wavelength=lam)
    )
    for d_m in (0.5, 2.0, 7.0):
        a = radio.steering_vector([d_m / lam, 0.0, 0.0])
        assert abs(a[0]) ** 2 == pytest.approx(1.0 / (4 * math.pi * d_m**2), rel=1e-12)


def test_coherent_sum_of_n_elements_at_the_focus():
    # MRT w = a / ||a|| gives |w^H a|^2 = ||a||^2 = sum_n P_tx / (4 pi d_n^2): N times one
    # element's density when the distances are equal (a point on the axis of a ring).
    lam = 299792458 / 28e9
    n = 16
    angles = 2 * np.pi * np.arange(n) / n
    ring = np.column_stack([np.zeros(n), 10 * np.cos(angles), 10 * np.sin(angles)])
    radio = Radio(ring, propagation=Propagation("spherical", 2.0, metres_per_wavelength=lam))
    focus = np.array([300.0, 0.0, 0.0])
    a = radio.steering_vector(focus)
    w = a / np.linalg.norm(a)
    d_m = math.hypot(300.0, 10.0) * lam
    assert abs(np.vdot(w, a)) ** 2 == pytest.approx(n * 2.0 / (4 * math.pi * d_m**2), rel=1e-12)
    expected = _radio_formula(ring.tolist(), focus.tolist(), tx_power_w=2.0, lam_m=lam)
    assert_close(a, expected, rel=1e-12)


def test_cosine_pattern_is_zero_behind_the_array_and_matches_the_formula():
    elements = ArrayGeometry.upa(3, 3, 0.5, "yz").positions_wl
    pattern = ElementPattern("cosine", 1.5, (1.0, 0.0, 0.0))
    radio = Radio(elements, pattern=pattern)
    front = np.array([[30.0, 5.0, -3.0], [4.0, 20.0, 1.0]])
    behind = np.array([[-30.0, 5.0, -3.0], [-0.5, 40.0, 0.0]])
    A = radio.steering_matrix(np.concatenate([front, behind]))
    assert not A[:, 2:].any()
    expected = np.array(
        [_radio_formula(elements.tolist(), p, pattern=(1.5, (1, 0, 0))) for p in front.tolist()]
    ).T
    np.testing.assert_allclose(A[:, :2], expected, rtol=0, atol=1e-13)


def test_other_frequencies_scale_the_phase_only():
    elements = ARRAYS_3D["upa-yz"].positions_wl
    point = [80.0, 3.0, -2.0]
    for ratio in (0.99, 1.0033):
        a = steering_vector(elements, point, frequency_ratio=ratio)
        np.testing.assert_allclose(
            a, _radio_formula(elements.tolist(), point, ratio=ratio), rtol=0, atol=1e-12
        )


SPHERICAL = Propagation(kind="spherical", tx_power_w=2.0, metres_per_wavelength=0.01)
#: Radio models beyond the paper's: a pattern's power 1 goes through the compiled one-point
#: amplitudes, 1.5 through numpy's; each with and without spherical spreading.
RADIO_MODELS = {
    "spherical-cosine": (ElementPattern(kind="cosine", exponent=1.5, normal=(1.0, 0.2, 0.0)),
                         SPHERICAL),
    "spherical-cosine-1": (ElementPattern(kind="cosine", exponent=1.0, normal=(1.0, 0.2, 0.0)),
                           SPHERICAL),
    "spherical-isotropic": (ElementPattern(), SPHERICAL),
    "cosine-1": (ElementPattern(kind="cosine", exponent=1.0, normal=(0.6, 0.0, 0.8)),
                 Propagation()),
}  # fmt: skip


@pytest.mark.parametrize("model", ["phase", *RADIO_MODELS])
@pytest.mark.parametrize("kind", [*sorted(ARRAYS_3D), "ula-y-planar"])
def test_the_real_time_steering_vector_is_the_matrix_column_bit_for_bit(kind, model):
    """The radio's one-position path (cached element columns) against the matrix's column,
    for planar and non-planar arrays, points in and out of z = 0, another frequency, and
    the absolute model (spherical spreading and a cosine pattern: amplitudes per element),
    a point on an element and one behind the pattern's normal included; and the matrix
    made rows first (a batch's layout) against it."""
    geometry = ARRAYS_3D.get(kind) or ArrayGeometry.ula(33, 0.5, "y")
    if model == "phase":
        radio = Radio(geometry.positions_wl)
    else:
        radio = Radio(geometry.positions_wl, *RADIO_MODELS[model])
    rng = np.random.default_rng(7)
    points = rng.uniform(-40, 40, (10, 3)) + np.array([60.0, 0.0, 0.0])
    points[::2, 2] = 0.0
    points[3] = geometry.positions_wl[1]  # d = 0 for one element: its amplitude is 0
    points[5] = -points[5]  # behind the normal: every amplitude 0 for a pattern
    for ratio in (1.0, 1.05):
        A = radio.steering_matrix(points, frequency_ratio=ratio)
        # The rows-first layout (the batches') is made by its own compiled pass: the same bits.
        for threads in (1, 2):
            np.testing.assert_array_equal(
                radio.steering_matrix(points, frequency_ratio=ratio, order="F", threads=threads), A
            )
        for j, point in enumerate(points):
            a = radio.steering_vector(point, ratio)
            np.testing.assert_array_equal(a, A[:, j])
            np.testing.assert_array_equal(
                a,
                steering_vector(
                    geometry.positions_wl, point, frequency_ratio=ratio, gain=radio.gain()
                ),
            )
        if model != "phase":
            # A radio goes to the heavy solvers' processes pickled, its gain made again there.
            copy = pickle.loads(pickle.dumps(radio))
            np.testing.assert_array_equal(copy.steering_vector(points[1], ratio), A[:, 1])
            continue
        expected = np.array([_per_element(geometry.positions_wl.tolist(), p) for p in points[:1]])
        if ratio == 1.0:
            np.testing.assert_allclose(radio.steering_vector(points[0]), expected[0], atol=1e-12)


@pytest.mark.parametrize("bad", [[1.0], [1.0, 2.0, 3.0, 4.0], [np.nan, 1.0], [1.0, np.inf, 0.0]])
def test_a_steering_vector_of_a_malformed_position_is_refused(bad):
    with pytest.raises(ValueError, match="position"):
        Radio(ArrayGeometry.ula(4, 0.5, "y").positions_wl).steering_vector(bad)


def test_unit_phasors_are_exp_of_the_phase_to_an_ulp():
    """The compiled cosine and sine against extended-precision ones, every path and layout."""
    from nearfield.steering import unit_phasors

    rng = np.random.default_rng(12)
    quarter = np.pi / 4
    edges = np.concatenate([k * quarter + np.array([-1e-12, 0.0, 1e-12]) for k in range(-4, 5)])
    phase = np.concatenate([rng.uniform(-np.pi, np.pi, 20_000), edges, rng.uniform(-1e5, 1e5, 500)])
    truth = np.cos(phase.astype(np.longdouble)), np.sin(phase.astype(np.longdouble))
    out = np.empty(phase.size, dtype=np.complex128)
    unit_phasors(phase, out)
    # Within 1.2e-16 of the exact value for a unit phasor (libm: 5.6e-17); at most 2.5e-16 here.
    assert float(np.max(np.abs(out.real - truth[0]))) <= 2.5e-16
    assert float(np.max(np.abs(out.imag - truth[1]))) <= 2.5e-16
    # A 2-D block written through a strided view of a larger matrix: the same values.
    matrix = np.zeros((40, 60), dtype=np.complex128)
    block = phase[: 40 * 30].reshape(40, 30)
    unit_phasors(block, matrix[:, 10:40])
    assert np.array_equal(matrix[:, 10:40], out[: 40 * 30].reshape(40, 30))
    assert not matrix[:, :10].any()
    assert not matrix[:, 40:].any()
    # Beyond the compiled range, and for float32, numpy's own cosine and sine.
    far = np.array([1e7, -3e9, 0.5])
    unit_phasors(far, wide := np.empty(3, dtype=np.complex128))
    assert np.array_equal(wide, np.cos(far) + 1j * np.sin(far))
    single = phase[:100].astype(np.float32)
    unit_phasors(single, narrow := np.empty(100, dtype=np.complex64))
    assert np.array_equal(narrow.real, np.cos(single))
    assert np.array_equal(narrow.imag, np.sin(single))
    # Not finite: not a number, as numpy's.
    with np.errstate(invalid="ignore"):
        unit_phasors(np.array([np.nan, np.inf]), odd := np.empty(2, dtype=np.complex128))
    assert np.isnan(odd.real).all()
    assert np.isnan(odd.imag).all()
