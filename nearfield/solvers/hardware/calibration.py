"""Calibration errors: a bound on the LER power that holds with a given confidence.

Element ``n`` radiates ``w_n (1 + d_n) exp(j f_n)`` with independent ``d_n ~ N(0,
sd^2)`` and ``f_n ~ N(0, sf^2)``. At column ``m`` of the LER (a sample, at one
node of the band) the amplitude is ``A_m = sum_n c_mn (1 + d_n) exp(-j f_n)``,
``c_mn = conj(w_n) a_mn``, and with ``(1 + d) e^(-jf) - 1 = (d - j f) + R``:

``A_m = w^H a_m + Z_m + sum_n c_mn R_n``.

- ``w^H a_m``: the coherent part, bounded by the emitted weights' certificate
  (:mod:`nearfield.solvers.hardware.certificate`).
- ``Z_m = sum_n c_mn (d_n - j f_n)``: a real two-dimensional Gaussian, circular
  only when ``sd = sf``. Its covariance is ``sum_n |c_mn|^2 R_n diag(sd^2, sf^2)
  R_n^T`` (``R_n`` the rotation by ``c_mn``), whose largest eigenvalue is at most
  ``lambda_m = max(sd^2, sf^2) sum_n |c_mn|^2``; ``|Z_m|^2 <= lambda_m chi^2_2`` in
  distribution, so ``P(|Z_m|^2 > x) <= exp(-x / (2 lambda_m))``, and by the union
  bound over the ``M`` columns every ``|Z_m| <= sqrt(2 lambda_m ln(M / delta_Z))``
  with probability at least ``1 - delta_Z``. ``sum_n |c_mn|^2 = sum_n |w_n|^2
  |a_mn|^2`` is at most ``||w||^2 max_{m,n} |a_mn|^2`` and ``||w||_inf^2 ||a_m||^2``
  (``||w||^2 / N`` for the paper's model), both computed once per basis.
- ``R_n = d_n (e^(-jf_n) - 1) + rho(f_n)``, ``rho(f) = e^(-jf) - 1 + jf``, the
  second-order rest, in two parts. ``X_m = sum_n c_mn d_n (e^(-jf_n) - 1)`` is,
  given the phase errors, a Gaussian in the ``d_n`` whose covariance's largest
  eigenvalue is at most ``sd^2 max|a|^2 F``, ``F = sum_n |w_n|^2 f_n^2`` (as
  ``|e^(-jf) - 1| <= |f|``): bound ``F`` first, then ``X_m`` at every column as
  ``Z_m``. ``|sum_n c_mn rho(f_n)| <= max|a| sum_n |w_n| f_n^2 / 2`` (``|rho(f)| <=
  f^2 / 2``). ``F`` and that sum are weighted sums of independent chi-squares,
  bounded by the Laurent-Massart inequality. All of it is rigorous (no Monte
  Carlo needed); at 1 degree / 0.2 dB rms the rest adds about 0.5 dB to a
  full-power answer's bound (a triangle inequality over ``|d_n f_n|`` instead
  added 1.2 dB: the cross term is the larger, and conditioning keeps its
  cancellations).

With a band, the realised weights' norm is bounded too (``||w o d||`` is a
``sd max|w_n|``-Lipschitz function of a standard Gaussian vector) and the band
bound of the nodes' maximum applies to them as to any weights. The failure
probabilities share ``delta = 1 - confidence``: ``F``, ``X``, the ``rho`` sum
and the band's norm ``delta / 100`` each, ``Z`` the rest. Everything is linear in ``w``:
``scale`` multiplies the bound's amplitude, which is what the back-off uses.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nearfield.basis import LerBasis
from nearfield.hardware import Hardware
from nearfield.units import linear_to_db

#: Share of ``1 - confidence`` each minor event of the bound gets (see the module notes).
_MINOR_SHARE = 0.01
#: Samples whose steering amplitudes are computed at once for :func:`amplitude_limits`.
_CHUNK = 2048


@dataclass(frozen=True)
class AmplitudeLimits:
    """The largest steering amplitudes over an LER's samples, internal units.

    Attributes
    ----------
    element_max2 : float
        ``max_{q, n} |a_qn|^2`` (``1 / N`` for the paper's model).
    column_max2 : float
        ``max_q ||a_q||^2`` (1 for the paper's model and after the power scale).
    """

    element_max2: float
    column_max2: float


_LIMITS: weakref.WeakKeyDictionary[LerBasis, AmplitudeLimits] = weakref.WeakKeyDictionary()


def amplitude_limits(basis: LerBasis) -> AmplitudeLimits:
    """Return :class:`AmplitudeLimits` of ``basis``'s samples (computed once, cached).

    The amplitudes do not depend on the frequency, so the band's nodes share them.
    """
    cached = _LIMITS.get(basis)
    if cached is not None:
        return cached
    n = basis.n_elements
    if basis.radio.gain() is None:  # the paper's model: every |a_qn| is 1/sqrt(N)
        limits = AmplitudeLimits(1.0 / (n * basis.power_scale), 1.0 / basis.power_scale)
    else:
        element, column = 0.0, 0.0
        for start in range(0, basis.n_samples, _CHUNK):
            A = basis.steering_matrix(basis.points_wl[start : start + _CHUNK])
            power = A.real**2 + A.imag**2
            element = max(element, float(power.max()))
            column = max(column, float(power.sum(axis=0).max()))
        limits = AmplitudeLimits(element, column)
    _LIMITS[basis] = limits
    return limits


@dataclass(frozen=True)
class CalibrationBound:
    """A bound on the realised LER power, and its parts (amplitudes, internal units).

    Attributes
    ----------
    power : float
        Upper bound of ``max |w_real^H a|^2`` over the LER (and band) that holds
        with probability at least the hardware's confidence, linear.
    coherent : float
        The bound of ``max |w^H a|`` used (no errors), over the nodes.
    gaussian : float
        ``max_m sqrt(2 lambda_m ln(M / delta_Z))``.
    remainder : float
        The second-order rest's bound (``X`` and ``rho``).
    """

    power: float
    coherent: float
    gaussian: float
    remainder: float


@dataclass(frozen=True)
class _Shares:
    """How ``delta = 1 - confidence`` is shared between the bound's events."""

    gaussian: float
    cross_variance: float
    cross: float
    rho: float
    norm: float


def _failure_shares(basis: LerBasis, hardware: Hardware) -> _Shares:
    """Return the events' shares of ``1 - confidence`` (they sum to it)."""
    delta = 1.0 - hardware.confidence
    minor = _MINOR_SHARE * delta
    norm = minor if basis.band_bound is not None else 0.0
    return _Shares(delta - 3.0 * minor - norm, minor, minor, minor, norm)


def _chi_square_sum_bound(total: float, l2: float, linf: float, delta: float) -> float:
    """Return a bound of ``sum_i a_i X_i`` (``X_i`` independent chi^2_1, ``a_i >= 0``).

    ``total, l2, linf`` are ``sum a_i``, ``||a||_2``, ``||a||_inf``; the bound holds with
    probability ``1 - delta`` (Laurent and Massart 2000, Lemma 1:
    ``P(sum a_i (X_i - 1) >= 2 ||a||_2 sqrt(x) + 2 ||a||_inf x) <= exp(-x)``).
    """
    x = math.log(1.0 / delta)
    return total + 2.0 * l2 * math.sqrt(x) + 2.0 * linf * x


@dataclass(frozen=True)
class WeightNorms:
    """The norms of ``|w|`` the calibration bound needs (internal amplitude units).

    Attributes
    ----------
    l1, l2 : float
        ``sum_n |w_n|`` and ``||w||``.
    l4_squared : float
        ``sqrt(sum_n |w_n|^4)``.
    linf : float
        ``max_n |w_n|`` (0 for no elements).
    """

    l1: float
    l2: float
    l4_squared: float
    linf: float

    @classmethod
    def of(cls, w: ArrayLike) -> WeightNorms:
        """Return the norms of the weights ``w``."""
        magnitude = np.abs(np.asarray(w, dtype=np.complex128))
        power = magnitude * magnitude
        return cls(
            l1=float(magnitude.sum()),
            l2=math.sqrt(float(power.sum())),
            l4_squared=math.sqrt(float(np.dot(power, power))),
            linf=float(magnitude.max()) if magnitude.size else 0.0,
        )


def _parts(
    basis: LerBasis, hardware: Hardware, norms: WeightNorms, shares: _Shares
) -> tuple[float, float]:
    """Return the Gaussian part's and the rest's amplitude bounds at every column at once."""
    limits = amplitude_limits(basis)
    sf, sd = hardware.phase_sigma_rad, hardware.gain_sigma
    variance = max(sf, sd) ** 2 * min(
        norms.l2**2 * limits.element_max2, norms.linf**2 * limits.column_max2
    )
    gaussian = math.sqrt(2.0 * variance * math.log(basis.n_columns / shares.gaussian))
    rest = 0.0
    if sf > 0.0:
        sf2 = sf * sf
        # F = sum |w_n|^2 f_n^2, then X at every column given F.
        phase_power = _chi_square_sum_bound(
            sf2 * norms.l2**2, sf2 * norms.l4_squared, sf2 * norms.linf**2,
            shares.cross_variance,
        )  # fmt: skip
        if sd > 0.0:
            cross_variance = sd * sd * limits.element_max2 * phase_power
            rest += math.sqrt(2.0 * cross_variance * math.log(basis.n_columns / shares.cross))
        half = 0.5 * sf2
        rho_sum = _chi_square_sum_bound(
            half * norms.l1, half * norms.l2, half * norms.linf, shares.rho
        )
        rest += math.sqrt(limits.element_max2) * rho_sum
    return gaussian, rest


def calibration_bound(
    basis: LerBasis,
    hardware: Hardware,
    w: ArrayLike,
    coherent: float,
) -> CalibrationBound:
    """Return the bound on the realised LER power of ``w`` (see the module notes).

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    hardware : Hardware
        Its calibration model and confidence (without calibration: the
        coherent bound itself).
    w : array_like, shape (N,)
        The weights sent to the radio (emitted weights), internal units.
    coherent : float
        An upper bound of ``max_m |w^H a_m|`` over the columns of ``S`` (every
        node of the band): :attr:`nearfield.solvers.hardware.EmittedBound.node_amplitude`.
    """
    return calibration_bound_of_norms(basis, hardware, WeightNorms.of(w), coherent)


def calibration_bound_of_norms(
    basis: LerBasis, hardware: Hardware, norms: WeightNorms, coherent: float
) -> CalibrationBound:
    """Return :func:`calibration_bound` from the weights' norms (all of them it reads)."""
    if not hardware.calibrated:
        amplitude = basis.band_amplitude(coherent, norms.l2)
        return CalibrationBound(amplitude * amplitude, coherent, 0.0, 0.0)
    shares = _failure_shares(basis, hardware)
    gaussian, rest = _parts(basis, hardware, norms, shares)
    node = coherent + gaussian + rest
    if basis.band_bound is None:
        amplitude = node
    else:
        # ||w o (1 + d)|| <= ||w|| + ||w o d||; ||w o d|| has mean <= sd ||w|| and is
        # sd max|w_n|-Lipschitz in the standard Gaussian d / sd (Gaussian concentration).
        sd = hardware.gain_sigma
        spread = sd * (norms.l2 + norms.linf * math.sqrt(2.0 * math.log(1.0 / shares.norm)))
        amplitude = basis.band_amplitude(node, norms.l2 + spread)
    return CalibrationBound(amplitude * amplitude, coherent, gaussian, rest)


_FLOORS: weakref.WeakKeyDictionary[LerBasis, dict[Hardware, float]] = weakref.WeakKeyDictionary()


def calibration_floor(basis: LerBasis, hardware: Hardware) -> float:
    """Return the lowest value the calibration bound takes for any ``w`` at full power, linear.

    At ``||w|| = 1`` with no coherent leak at all, ``||w||_1 >= 1``, ``sum |w_n|^4
    >= 1 / N`` and ``||w||_inf >= 1 / sqrt(N)`` bound each term of
    :func:`calibration_bound` from below, so no weights of this radio get a
    lower bound (internal power; 0 without a calibration model). On the
    paper's LER at 1 degree / 0.2 dB rms and 0.999 it is -47.5 dB: the gain
    error's ``sd = 0.023`` sets ``max(sd, sf)``.
    """
    if not hardware.calibrated:
        return 0.0
    cached = _FLOORS.setdefault(basis, {})
    if hardware not in cached:
        n = basis.n_elements
        norms = WeightNorms(l1=1.0, l2=1.0, l4_squared=1.0 / math.sqrt(n), linf=1.0 / math.sqrt(n))
        gaussian, rest = _parts(basis, hardware, norms, _failure_shares(basis, hardware))
        cached[hardware] = (gaussian + rest) ** 2
    return cached[hardware]


def sample_realised(
    hardware: Hardware, w: ArrayLike, draws: int, rng: np.random.Generator
) -> NDArray[np.complex128]:
    """Return ``draws`` realisations of the radiated weights, one per row ``(draws, N)``.

    The calibration model itself (for Monte Carlo checks of the bound):
    ``w_n (1 + d_n) exp(j f_n)`` with fresh errors in every row.
    """
    w = np.asarray(w, dtype=np.complex128)
    d = rng.standard_normal((draws, w.size)) * hardware.gain_sigma
    f = rng.standard_normal((draws, w.size)) * hardware.phase_sigma_rad
    return w[None, :] * (1.0 + d) * np.exp(1j * f)


def floor_warning(hardware: Hardware, floor_db: float, limit_db: float, unit: str) -> str | None:
    """Return the warning of an LER whose calibration floor is above its limit (else None).

    ``floor_db`` and ``limit_db`` in the LER's power unit ``unit`` (dB or dBW/m^2).
    """
    if floor_db <= limit_db:
        return None
    return (
        f"this radio's calibration (phase {hardware.phase_rms_deg:g} deg rms, gain "
        f"{hardware.gain_rms_db:g} dB rms, at {100.0 * hardware.confidence:g} % confidence) "
        f"holds at best {floor_db:.2f} {unit} here; the limit is {limit_db:.2f} {unit}: every "
        f"answer is backed off by at least {floor_db - limit_db:.2f} dB"
    )


def floor_report(basis: LerBasis, limit_db: float) -> tuple[float | None, str | None]:
    """Return ``(floor_db, warning)`` of ``basis``'s radio: its calibration floor, LER unit.

    ``(None, None)`` without a calibration model; the warning is None when the
    floor is at or below ``limit_db``.
    """
    hardware = basis.radio.hardware
    if hardware is None or not hardware.calibrated:
        return None, None
    floor_db = linear_to_db(calibration_floor(basis, hardware) * basis.power_scale)
    unit = basis.radio.propagation.db_unit
    return floor_db, floor_warning(hardware, floor_db, limit_db, unit)
