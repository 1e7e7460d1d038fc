"""Real hardware: codes, the quantiser, the emitted weights' certificate, calibration bounds.

Every power is recomputed from first principles: the emitted weights from the
codes by the contract's formula, their power on every sample from a steering
matrix built independently of any basis (nearfield.steering).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from nearfield.basis import LerBasis
from nearfield.decompose import build_basis
from nearfield.solvers import dosp
from nearfield.solvers.base import certified_max_power
from nearfield.solvers.hardware import (
    Codes,
    Hardware,
    back_off,
    calibration_bound,
    calibration_floor,
    certified_emitted_power,
    codes_bound,
    codes_certificate,
    emit,
    emit_with_margin,
    emitted_bound,
    emitted_weights,
    nearest_codes,
    quantise,
    sample_realised,
)
from nearfield.steering import steering_matrix, steering_vector
from tests.conftest import PAPER_T, PAPER_USER_WL

SIX_BITS = Hardware(phase_bits=6, gain_step_db=0.5, gain_range_db=31.0)


def db(value: float) -> float:
    return 10.0 * math.log10(value)


def projected(basis: LerBasis, a_us: np.ndarray, k: int) -> np.ndarray:
    """Return DoSP's weights keeping ``k`` basis vectors (a target independent of any solver)."""
    B = basis.B[:, :k]
    w = a_us - B @ (B.conj().T @ a_us)
    return w / np.linalg.norm(w)


def max_power(w: np.ndarray, A: np.ndarray) -> float:
    """Return ``max_q |w^H a_q|^2`` over the columns of ``A``."""
    return float(np.max(np.abs(np.conj(w) @ A) ** 2))


def ula(n: int) -> np.ndarray:
    """Return a half-wavelength ULA along y, centred, as (N, 2) positions in wavelengths."""
    return np.column_stack([np.zeros(n), (np.arange(n) - (n - 1) / 2) * 0.5])


def grid(x0: float, x1: float, y0: float, y1: float, count: int) -> np.ndarray:
    """Return ``count x count`` points spanning the rectangle, (Q, 2), wavelengths."""
    xs, ys = np.meshgrid(np.linspace(x0, x1, count), np.linspace(y0, y1, count), indexing="ij")
    return np.column_stack([xs.ravel(), ys.ravel()])


# --- the model and its validation ---


def test_emitted_weights_follow_the_contract_formula():
    hw = Hardware(phase_bits=3, gain_step_db=1.5, gain_range_db=6.0)
    codes = Codes(phase=np.array([0, 1, 7, 4]), gain=np.array([0, 4, 2, 1]), scale=0.25)
    expected = [
        0.25 * 10 ** (-1.5 * a / 20) * np.exp(2j * np.pi * p / 8)
        for p, a in zip(codes.phase, codes.gain, strict=True)
    ]
    np.testing.assert_allclose(emitted_weights(hw, codes), expected, rtol=1e-9, atol=0)
    assert hw.max_gain_code == 4
    with pytest.raises(ValueError, match="gain codes"):
        emitted_weights(hw, Codes(np.zeros(2, int), np.array([0, 5]), 1.0))
    with pytest.raises(ValueError, match="phase codes"):
        emitted_weights(hw, Codes(np.array([8, 0]), np.zeros(2, int), 1.0))


@pytest.mark.parametrize("bits", [1, 2, 3, 5, 6, 7, 8, 12, 16])
def test_each_element_takes_the_nearest_phase_code(bits):
    """The quantiser's phase decision against a brute force over every code, boundaries included."""
    from nearfield.solvers.hardware.quantiser import _nearest_phase, octant_boundaries

    hw = Hardware(phase_bits=bits)
    cos, sin = hw.phase_tables()
    codes = 1 << bits
    rng = np.random.default_rng(bits)
    # Random points, points 1e-9 rad either side of (up to 256 of) the boundaries, the codes.
    edges = (rng.permutation(codes)[:256] + 0.5) * (2 * np.pi / codes)
    angles = np.concatenate(
        [rng.uniform(-np.pi, np.pi, 1000), edges - 1e-9, edges + 1e-9, edges - np.pi / codes]
    )
    points = rng.uniform(0.1, 3.0, angles.size) * np.exp(1j * angles)
    boundaries = octant_boundaries(bits)
    chosen = np.array([_nearest_phase(z.real, z.imag, cos, sin, boundaries) for z in points])
    best = np.argmax(points.real[:, None] * cos + points.imag[:, None] * sin, axis=1)
    assert np.array_equal(chosen, best)


def test_phase_only_codes_emit_equal_amplitudes_at_full_power(paper_basis):
    hw = Hardware(phase_bits=6)
    a = paper_basis.steering_vector(PAPER_USER_WL)
    codes = quantise(paper_basis, hw, projected(paper_basis, a, 136))
    w = emitted_weights(hw, codes)
    assert np.all(codes.gain == 0)
    np.testing.assert_allclose(np.abs(w), 1 / math.sqrt(w.size), rtol=1e-9)
    assert np.linalg.norm(w) == pytest.approx(1.0, rel=1e-9)


@pytest.mark.parametrize(
    ("values", "key"),
    [
        ({"phase_bits": 0}, "phase_bits"),
        ({"phase_bits": 17}, "phase_bits"),
        ({"phase_bits": 6.5}, "phase_bits"),
        ({"phase_bits": True}, "phase_bits"),
        ({}, "phase_bits"),
        ({"phase_bits": 6, "gain": {"step_db": 0, "range_db": 31}}, "gain.step_db"),
        ({"phase_bits": 6, "gain": {"step_db": float("nan"), "range_db": 31}}, "gain.step_db"),
        ({"phase_bits": 6, "gain": {"step_db": 0.5, "range_db": 0.25}}, "gain.range_db"),
        ({"phase_bits": 6, "gain": {"step_db": 0.5}}, "gain.range_db"),
        ({"phase_bits": 6, "gain": "variable"}, "gain"),
        ({"phase_bits": 6, "calibration": {"phase_rms_deg": -1}}, "calibration.phase_rms_deg"),
        ({"phase_bits": 6, "calibration": {"phase_rms_deg": 45}}, "calibration.phase_rms_deg"),
        ({"phase_bits": 6, "calibration": {"gain_rms_db": 3.5}}, "calibration.gain_rms_db"),
        ({"phase_bits": 6, "calibration": {"gain_rms_db": "0.2"}}, "calibration.gain_rms_db"),
        ({"phase_bits": 6, "confidence": 1.0}, "confidence"),
        ({"phase_bits": 6, "confidence": 0.3}, "confidence"),
        ({"phase_bits": 6, "bits": 6}, "unknown keys"),
    ],
)
def test_invalid_hardware_is_refused_naming_the_key(values, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        Hardware.from_dict(values)


def test_hardware_round_trips_and_fingerprints():
    block = {
        "phase_bits": 6,
        "gain": {"step_db": 0.5, "range_db": 31},
        "calibration": {"phase_rms_deg": 1.0, "gain_rms_db": 0.2},
        "confidence": 0.999,
    }
    hw = Hardware.from_dict(block)
    assert Hardware.from_dict(hw.as_dict()) == hw
    assert hw.max_gain_code == 62
    assert Hardware.from_dict({"phase_bits": 6, "gain": "fixed"}).phase_only
    tokens = {
        Hardware.from_dict({**block, **change}).fingerprint_token()
        for change in (
            {},
            {"phase_bits": 7},
            {"gain": "fixed"},
            {"gain": {"step_db": 1.0, "range_db": 31}},
            {"calibration": {"phase_rms_deg": 2.0, "gain_rms_db": 0.2}},
            {"confidence": 0.99},
        )
    }
    assert len(tokens) == 6


# --- the paper's scenario: design, certificate, calibration ---


@pytest.fixture(scope="module")
def paper_target(paper_basis):
    """The paper user's DoSP weights held 3 dB below t (k = 136 instead of 134)."""
    a = paper_basis.steering_vector(PAPER_USER_WL)
    return a, projected(paper_basis, a, 136)


def test_design_meets_the_paper_threshold_where_rounding_cannot(paper_basis, paper_A, paper_target):
    a, w = paper_target
    assert db(max_power(w, paper_A)) < db(PAPER_T) - 3.0
    designed = emitted_weights(SIX_BITS, quantise(paper_basis, SIX_BITS, w))
    rounded = emitted_weights(SIX_BITS, nearest_codes(SIX_BITS, w))
    rounded /= np.linalg.norm(rounded)
    assert np.linalg.norm(designed) == pytest.approx(1.0, rel=1e-9)
    true_design = max_power(designed, paper_A)
    true_round = max_power(rounded, paper_A)
    assert true_design <= PAPER_T
    assert db(true_round) > -55.0  # what the radio would do with the ideal weights
    assert db(abs(np.vdot(designed, a)) ** 2) > -0.5


def test_emitted_certificate_is_an_upper_bound_close_to_the_true_maximum(
    paper_basis, paper_A, paper_target
):
    _, w = paper_target
    rng = np.random.default_rng(1)
    noise = rng.standard_normal(w.size) + 1j * rng.standard_normal(w.size)
    candidates = {
        "designed": emitted_weights(SIX_BITS, quantise(paper_basis, SIX_BITS, w)),
        "rounded": emitted_weights(SIX_BITS, nearest_codes(SIX_BITS, w)),
        "ideal": w,
        "perturbed": w + 1e-3 * noise / np.linalg.norm(noise),
        "random": noise / np.linalg.norm(noise),
    }
    for name, v in candidates.items():
        true = max_power(v, paper_A)
        bound = certified_emitted_power(paper_basis, v)
        assert bound >= true, name
        assert db(bound) - db(true) < 0.05, name
        # ... and agrees with the solvers' own (slower, for such weights) certificate.
        assert abs(db(bound) - db(certified_max_power(paper_basis, v, 0))) < 0.05, name


def test_emission_on_the_paper_with_margin_meets_t_exactly(paper_basis, paper_A, paper_target):
    a, _ = paper_target
    solutions = []

    def solve(t_prime: float) -> np.ndarray:
        # The DoSP search with the brute force of the definition: the largest-power k meeting t'.
        for k in range(120, paper_basis.rank + 1):
            w = projected(paper_basis, a, k)
            if max_power(w, paper_A) <= t_prime:
                solutions.append(k)
                return w
        raise AssertionError("no k meets t'")

    emission = emit_with_margin(paper_basis, SIX_BITS, solve, PAPER_T, a_us=a)
    assert emission.warnings == ()
    assert emission.backoff == 1.0
    assert max_power(emission.weights, paper_A) <= emission.max_ler_power <= PAPER_T
    assert db(emission.user_power) > -0.5
    np.testing.assert_allclose(
        emission.weights, emitted_weights(SIX_BITS, emission.codes), rtol=1e-9, atol=0
    )


def test_calibration_floor_of_the_paper(paper_basis):
    hw = Hardware(6, 0.5, 31.0, phase_rms_deg=1.0, gain_rms_db=0.2, confidence=0.999)
    floor_db = db(calibration_floor(paper_basis, hw))
    # A circular-error approximation gives -49 dB; the rigorous bound uses max(sd, sf)
    # (the gain error, 0.023) instead of their rms, and adds the second-order rest.
    assert -49.5 < floor_db < -46.5
    assert calibration_floor(paper_basis, SIX_BITS) == 0.0


def test_back_off_brings_the_calibration_bound_to_the_threshold(paper_basis, paper_target):
    a, w = paper_target
    hw = Hardware(6, 0.5, 31.0, phase_rms_deg=1.0, gain_rms_db=0.2)
    emission = emit(paper_basis, hw, w, PAPER_T, a_us=a)
    floor = calibration_floor(paper_basis, hw)
    assert emission.max_ler_power_hardware <= PAPER_T
    assert emission.max_ler_power_hardware == pytest.approx(PAPER_T, rel=1e-6)
    assert len(emission.warnings) == 1
    assert f"{db(floor):.2f} dB" in emission.warnings[0]
    assert "-80.00 dB" in emission.warnings[0]
    # Every term is linear in the weights: the bound of the backed-off weights is the
    # bound of the full-power ones times the power factor.
    full = emitted_weights(hw, emission.codes.scaled(1.0 / math.sqrt(emission.backoff)))
    bound_full = calibration_bound(
        paper_basis, hw, full, emitted_bound(paper_basis, full).node_amplitude
    ).power
    assert emission.max_ler_power_hardware == pytest.approx(bound_full * emission.backoff, rel=1e-9)
    assert floor <= bound_full


# --- a brute force on a tiny array ---


@pytest.fixture(scope="module")
def tiny():
    """A 10-element ULA, a 3 x 3 LER 30 wavelengths out, a user beside it, DoSP with k = 4."""
    elements = ula(10)
    points = grid(30.0, 31.0, 10.0, 11.0, 3)
    basis = build_basis(elements, points)
    A = steering_matrix(elements, points)
    a = steering_vector(elements, (30.0, -8.0))
    return basis, A, a, projected(basis, a, 4)


def _neighbourhood_brute_force(hw, A, a, w, user_floor):
    """Return the least max LER power (unit norm) over the codes next to ``w``'s, user >= floor.

    Each element may take the two phase codes around its ideal phase and the two
    attenuation codes around its ideal amplitude (4^10 combinations).
    """
    n = w.size
    levels, phasors = hw.gain_levels(), hw.phasors()
    phase = np.angle(w) * hw.n_phase_codes / (2 * np.pi)
    gain = -20 * np.log10(np.abs(w) / np.abs(w).max()) / hw.gain_step_db
    options = []
    for i in range(n):
        p0, a0 = int(np.floor(phase[i])), int(np.floor(gain[i]))
        options.append(
            [
                levels[min(max(g, 0), hw.max_gain_code)] * phasors[p % hw.n_phase_codes]
                for p in (p0, p0 + 1)
                for g in (a0, a0 + 1)
            ]
        )
    index = np.indices((4,) * n).reshape(n, -1)
    W = np.stack([np.asarray(options[i])[index[i]] for i in range(n)], axis=1)
    norm2 = np.sum(W.real**2 + W.imag**2, axis=1)
    ler = np.max(np.abs(np.conj(W) @ A) ** 2, axis=1) / norm2
    user = np.abs(np.conj(W) @ a) ** 2 / norm2
    return float(ler[user >= user_floor].min())


@pytest.mark.parametrize("hw", [Hardware(3, 1.0, 12.0), Hardware(4, 0.5, 12.0)])
def test_design_against_a_brute_force_on_a_tiny_array(tiny, hw):
    basis, A, a, w = tiny
    user_floor = abs(np.vdot(w, a)) ** 2 * 10 ** (-0.5 / 10)
    best = _neighbourhood_brute_force(hw, A, a, w, user_floor)
    designed = emitted_weights(hw, quantise(basis, hw, w))
    rounded = emitted_weights(hw, nearest_codes(hw, w))
    rounded /= np.linalg.norm(rounded)
    design_db = db(max_power(designed, A))
    assert abs(np.vdot(designed, a)) ** 2 >= user_floor
    # Ten elements leave the error feedback little room (the last elements' errors are
    # fed nowhere): within 12 dB of the best neighbourhood codes, 8 dB better than rounding.
    assert design_db < db(best) + 12.0
    assert design_db < db(max_power(rounded, A)) - 8.0


# --- the calibration bound against a Monte Carlo of the model ---


@pytest.mark.parametrize(
    ("phase_rms_deg", "gain_rms_db", "looseness_db"),
    [
        (2.0, 20 * math.log10(math.e) * math.radians(2.0), 3.0),
        # The bound takes the error's covariance at its worst, max(sd, sf)^2 in every
        # direction; here sd = 3.3 sf and the realised error is nearly circular, with
        # (sd^2 + sf^2) / 2 per direction: 2.6 dB of the looseness.
        (1.0, 0.5, 5.0),
    ],
    ids=["circular", "gain-dominated"],
)
def test_calibration_bound_holds_with_its_confidence(phase_rms_deg, gain_rms_db, looseness_db):
    n = 32
    elements = ula(n)
    points = grid(60.0, 64.0, 8.0, 12.0, 5)
    basis = build_basis(elements, points)
    A = steering_matrix(elements, points)
    a = steering_vector(elements, (60.0, -10.0))
    w = projected(basis, a, 8)
    hw = Hardware(16, phase_rms_deg=phase_rms_deg, gain_rms_db=gain_rms_db, confidence=0.99)
    bound = calibration_bound(basis, hw, w, emitted_bound(basis, w).node_amplitude).power
    draws = 40_000
    realised = sample_realised(hw, w, draws, np.random.default_rng(7))
    worst = np.max(np.abs(np.conj(realised) @ A) ** 2, axis=1)
    exceed = float(np.mean(worst > bound))
    delta = 1 - hw.confidence
    # Binomial slack: three standard deviations of the rate at delta itself.
    assert exceed <= delta + 3 * math.sqrt(delta * (1 - delta) / draws)
    quantile = float(np.quantile(worst, hw.confidence))
    assert 0.0 < db(bound) - db(quantile) < looseness_db


# --- other radio models: a band, spherical propagation with element patterns ---


def _site(access_point: dict, region: dict, step: float):
    """Return the one LER of a small configuration (built by the config loader)."""
    from precoder.config import parse_config, resolve_lers

    config = {
        "access_points": {"ap": access_point},
        "lers": {
            "room": {"access_point": "ap", "regions": [region], "sampling_step": step,
                     "threshold_db": -60},
        },
    }  # fmt: skip
    return resolve_lers(parse_config(config))["room"]


def _band_max(w: np.ndarray, basis: LerBasis, ratios: np.ndarray) -> float:
    """Return ``max |w^H a(r, f)|^2`` over the LER's samples and the frequencies ``ratios``."""
    return max(
        max_power(w, basis.steering_matrix(basis.points_wl, frequency_ratio=float(f)))
        for f in ratios
    )


def test_certificates_cover_a_whole_band():
    site = _site(
        {"unit": "wavelength", "frequency_hz": 30e9, "band": {"bandwidth_hz": 1.5e9},
         "array": {"kind": "ula", "elements": 64, "spacing": 0.5, "axis": "y"}},
        {"kind": "rectangle", "x": [100, 130], "y": [0, 30]}, 2.0,
    )  # fmt: skip
    basis = build_basis(site.radio, site.points_wl)
    assert basis.n_frequencies > 1
    a = basis.steering_vector((115.0, -40.0))
    w = projected(basis, a, basis.rank - 4)
    dense = np.linspace(1 - 0.025, 1 + 0.025, 41)
    hw = Hardware(5, 0.5, 20.0, phase_rms_deg=1.0, gain_rms_db=0.1, confidence=0.99)
    emitted = emitted_weights(hw, quantise(basis, hw, w))
    for v in (w, emitted):
        bound = emitted_bound(basis, v)
        assert _band_max(v, basis, dense) <= bound.power
        assert _band_max(v, basis, basis.frequency_ratios()) <= bound.node_amplitude**2
    calibrated = calibration_bound(basis, hw, emitted, emitted_bound(basis, emitted).node_amplitude)
    realised = sample_realised(hw, emitted, 200, np.random.default_rng(3))
    worst = max(
        float(np.max(np.abs(np.conj(realised) @ basis.steering_matrix(
            basis.points_wl, frequency_ratio=float(f))) ** 2))
        for f in dense[::4]
    )  # fmt: skip
    assert worst <= calibrated.power


def test_calibration_bound_with_spherical_propagation_and_patterns():
    site = _site(
        {"unit": "m", "frequency_hz": 28e9, "propagation": "spherical", "tx_power_w": 1.0,
         "element": {"pattern": "cosine", "exponent": 1.5},
         "array": {"kind": "ula", "elements": 32, "spacing": 0.5, "axis": "y"}},
        {"kind": "rectangle", "x": [0.5, 0.7], "y": [-0.1, 0.1]}, 0.04,
    )  # fmt: skip
    basis = build_basis(site.radio, site.points_wl)
    assert basis.power_scale != 1.0
    A = basis.steering_matrix(basis.points_wl)  # internal units, like the basis
    amplitudes = np.abs(A) ** 2
    a = basis.steering_vector((0.6 * site.wavelengths_per_unit, -0.4 * site.wavelengths_per_unit))
    w = projected(basis, a, basis.rank // 2)
    hw = Hardware(6, phase_rms_deg=2.0, gain_rms_db=0.3, confidence=0.99)
    from nearfield.solvers.hardware import amplitude_limits

    limits = amplitude_limits(basis)
    assert limits.element_max2 == pytest.approx(float(amplitudes.max()), rel=1e-9)
    assert limits.column_max2 == pytest.approx(float(amplitudes.sum(axis=0).max()), rel=1e-9)
    bound = calibration_bound(basis, hw, w, emitted_bound(basis, w).node_amplitude).power
    realised = sample_realised(hw, w, 20_000, np.random.default_rng(11))
    worst = np.max(np.abs(np.conj(realised) @ A) ** 2, axis=1)
    delta = 1 - hw.confidence
    assert float(np.mean(worst > bound)) <= delta + 3 * math.sqrt(delta * (1 - delta) / 20_000)
    assert db(bound) - db(float(np.quantile(worst, hw.confidence))) < 6.0


def test_the_bound_from_the_codes_is_the_bound_of_their_weights(paper_basis, paper_A, paper_target):
    _, w = paper_target
    for hw in (SIX_BITS, Hardware(4, 1.0, 20.0), Hardware(6)):
        codes = quantise(paper_basis, hw, w)
        weights = emitted_weights(hw, codes)
        from_codes = codes_bound(paper_basis, hw, codes)
        from_weights = emitted_bound(paper_basis, weights)
        assert from_codes.power >= max_power(weights, paper_A)
        # The complex64 copy of B adds ||B - B32||_2 ||w|| (4e-8) to the amplitude bound.
        assert 0.0 <= db(from_codes.power) - db(from_weights.power) < 0.02
        assert from_codes.w_norm == pytest.approx(1.0, rel=1e-9)


def test_the_norms_from_the_codes_are_those_of_their_weights(paper_basis, paper_target):
    _, w = paper_target
    for hw in (SIX_BITS, Hardware(4, 1.0, 20.0), Hardware(6)):
        codes = quantise(paper_basis, hw, w).scaled(0.3)
        weights = emitted_weights(hw, codes)
        magnitude = np.abs(weights)
        _, norms = codes_certificate(paper_basis, hw, codes)
        # |w_n| = scale g_n exactly in theory: the direct sums agree to rounding.
        assert norms.l1 == pytest.approx(float(magnitude.sum()), rel=1e-12)
        assert norms.l2 == pytest.approx(float(np.linalg.norm(weights)), rel=1e-12)
        assert norms.l4_squared == pytest.approx(math.sqrt(float(np.sum(magnitude**4))), rel=1e-12)
        assert norms.linf == pytest.approx(float(magnitude.max()), rel=1e-12)


def test_dosp_design_precision_is_dosp_to_float32(paper_site, paper_basis):
    """The quantiser's target from complex64 products: DoSP's k, its weights to 1e-6 (1e-7 seen)."""
    rng = np.random.default_rng(5)
    served = 0
    for x, y in zip(rng.uniform(500, 4000, 40), rng.uniform(-3000, 3000, 40), strict=True):
        a_us = paper_basis.steering_vector((x, y))
        exact = dosp.solve(paper_basis, a_us, PAPER_T)
        designed = dosp.design(paper_basis, a_us, PAPER_T)
        assert designed.k == exact.k or abs(designed.k - exact.k) <= 1
        if designed.k == exact.k:
            served += 1
            error = np.linalg.norm(designed.weights - exact.weights)
            assert error <= 1e-6 * np.linalg.norm(exact.weights)
    assert served >= 38  # 40 of 40 seen: a k at a feasibility boundary may move by one


def test_back_off_of_given_codes(paper_basis, paper_target):
    _, w = paper_target
    codes = quantise(paper_basis, SIX_BITS, w)
    held = back_off(paper_basis, SIX_BITS, codes, PAPER_T)
    assert held.factor == 1.0
    assert held.warning is None
    assert held.codes is codes
    strict = 1e-10  # -100 dB: the 6-bit answer (-89 dB) must back off by about 11 dB
    held = back_off(paper_basis, SIX_BITS, codes, strict)
    assert held.max_ler_power <= strict
    assert held.max_ler_power == pytest.approx(strict, rel=1e-6)
    assert held.codes.scale == pytest.approx(codes.scale * held.factor, rel=1e-9)
    assert np.array_equal(held.codes.phase, codes.phase)
    assert held.backoff_db == pytest.approx(db(held.governing_before) - db(strict), abs=1e-6)
    assert "certified LER power" in held.warning
    assert "-100.00 dB" in held.warning


def test_a_pickled_radio_and_basis_need_no_new_compile(small_box):
    """What a heavy-solver process receives is read-only again: the kernels' types match.

    Unpickled arrays come back writable, a new numba type: the quantiser's and the
    certificate's kernels compiled again inside the first heavy request (7-8 s with a
    cold cache, against its 10 s deadline). Now the copies need no new signature.
    """
    import pickle

    from nearfield.basis import with_hardware
    from nearfield.solvers import solve
    from nearfield.solvers.hardware.certificate import _codes_peak
    from nearfield.solvers.hardware.quantiser import _quantise_codes

    plain, _ = small_box
    basis = with_hardware(plain, SIX_BITS)
    a_us = basis.steering_vector((float(plain.points_wl[:, 0].max()) + 20.0, 0.0))
    solve("dosp", basis, a_us, 1e-4)  # compiles (or loads) every kernel for the originals
    before = (len(_quantise_codes.signatures), len(_codes_peak.signatures))
    copy = pickle.loads(pickle.dumps(basis))
    hardware = pickle.loads(pickle.dumps(SIX_BITS))
    assert copy._derived == {}  # the derived copies are made again, not pickled
    for name in ("B", "S_blocks", "fine_row_max", "B_conj"):
        assert not getattr(copy, name).flags.writeable, name
    assert not any(table.flags.writeable for table in hardware.phase_tables())
    assert not hardware.gain_levels().flags.writeable
    solve("dosp", with_hardware(copy, hardware), a_us, 1e-4)
    assert (len(_quantise_codes.signatures), len(_codes_peak.signatures)) == before
