"""From ideal weights to what the radio is told: codes, certificate, calibration, back-off.

:func:`emit` is the step a solver's answer goes through on a radio with
``hardware``: quantise (:func:`nearfield.solvers.hardware.quantise`), certify the
emitted weights (:func:`nearfield.solvers.hardware.emitted_bound`), bound the
calibration errors (:func:`nearfield.solvers.hardware.calibration_bound`) and, where
the governing bound exceeds the threshold, lower ``scale`` until it holds
(every term is linear in ``scale``: the bound's power scales with
``scale^2``). :func:`emit_with_margin` adds the one thing the quantiser needs
from the solver: an ideal answer held a few dB below the threshold, so that
the quantisation error fits in between.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nearfield.basis import LerBasis
from nearfield.hardware import Codes, Hardware, unchecked_weights
from nearfield.solvers.hardware.calibration import calibration_bound_of_norms, calibration_floor
from nearfield.solvers.hardware.certificate import codes_certificate
from nearfield.solvers.hardware.quantiser import QuantiserTaps, quantise
from nearfield.units import linear_to_db

#: Scaled this little further below the threshold, against rounding (as the solvers do).
_SCALE_MARGIN = 1.0 - 1e-9
#: How far below the threshold the ideal answer is first asked for, then again, dB.
DEFAULT_MARGINS_DB = (3.0, 6.0, 10.0)


@dataclass(frozen=True, eq=False)
class Emission:
    """What a radio with hardware emits for one answer, certified.

    Attributes
    ----------
    codes : Codes
        Phase and attenuation codes and the final ``scale`` (after any back-off).
    weights : ndarray, shape (N,), complex128
        The emitted weights (:func:`nearfield.hardware.emitted_weights` of ``codes``).
    max_ler_power : float
        Certified ``max |w^H a|^2`` over the LER (and band) of ``weights``, internal linear.
    max_ler_power_hardware : float or None
        The calibration bound of ``weights`` (holds with the hardware's
        confidence), internal linear; None without a calibration model.
    backoff : float
        Power factor applied to reach the threshold (1: none).
    floor : float
        :func:`nearfield.solvers.hardware.calibration_floor` (0 without calibration),
        internal linear.
    threshold : float
        The threshold ``t`` checked, internal linear.
    margin_db : float
        How far below ``t`` the ideal weights were asked for (0 when given directly).
    user_power : float or None
        ``|w^H a_us|^2`` of ``weights``, when the user's steering vector was given.
    warnings : tuple of str
        What the caller should pass on (back-offs, with the figures).
    """

    codes: Codes
    weights: NDArray[np.complex128]
    max_ler_power: float
    max_ler_power_hardware: float | None
    backoff: float
    floor: float
    threshold: float
    margin_db: float
    user_power: float | None
    warnings: tuple[str, ...]

    @property
    def governing_power(self) -> float:
        """The bound held below the threshold: the calibration bound if there is one."""
        if self.max_ler_power_hardware is not None:
            return self.max_ler_power_hardware
        return self.max_ler_power


def _db(value: float, basis: LerBasis) -> str:
    """Return an internal power in the LER's unit, two decimals (as the solvers' warnings)."""
    unit = basis.radio.propagation.db_unit
    return f"{round(linear_to_db(value * basis.power_scale), 2) + 0.0:.2f} {unit}"


def _calibration_text(hardware: Hardware) -> str:
    return (
        f"phase {hardware.phase_rms_deg:g} deg rms, gain {hardware.gain_rms_db:g} dB rms, "
        f"at {100.0 * hardware.confidence:g} % confidence"
    )


@dataclass(frozen=True, eq=False)
class BackOff:
    """The scale that holds the governing bound below the threshold, and the figures of it.

    Attributes
    ----------
    codes : Codes
        The codes given, with ``scale`` multiplied by ``factor``.
    factor : float
        Amplitude factor applied to ``scale`` (1: no back-off).
    max_ler_power : float
        Certified LER power of the backed-off weights, internal linear.
    max_ler_power_hardware : float or None
        Their calibration bound (None without a calibration model), internal linear.
    governing_before : float
        The governing bound before the back-off, internal linear.
    floor : float
        :func:`nearfield.solvers.hardware.calibration_floor`, internal linear.
    threshold : float
        ``t``, internal linear.
    warning : str or None
        The text for the answer's warnings (None without a back-off).
    """

    codes: Codes
    factor: float
    max_ler_power: float
    max_ler_power_hardware: float | None
    governing_before: float
    floor: float
    threshold: float
    warning: str | None

    @property
    def backoff_db(self) -> float:
        """The back-off in dB (0 without one)."""
        return -linear_to_db(self.factor * self.factor)


def back_off(basis: LerBasis, hardware: Hardware, codes: Codes, t_linear: float) -> BackOff:
    """Return the scale at which the codes' governing bound meets ``t_linear``, with its figures.

    The governing bound is the calibration bound with a calibration model, the
    certified LER power of the emitted weights otherwise. Every term of both is
    linear in ``scale``, so the power factor is ``t / bound`` (times ``1 - 1e-9``
    against rounding) when the bound exceeds ``t``, and the codes are kept.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    hardware : Hardware
        The radio.
    codes : Codes
        The codes to emit (e.g. :func:`nearfield.solvers.hardware.quantise`'s).
    t_linear : float
        The threshold, internal linear.
    """
    if not (math.isfinite(t_linear) and t_linear > 0):
        raise ValueError(f"t_linear must be finite and > 0, got {t_linear!r}")
    certified, norms = codes_certificate(basis, hardware, codes)
    power = certified.power
    hardware_bound = None
    if hardware.calibrated:
        coherent = certified.node_amplitude
        hardware_bound = calibration_bound_of_norms(basis, hardware, norms, coherent).power
    governing = power if hardware_bound is None else hardware_bound
    floor = calibration_floor(basis, hardware)
    if governing <= t_linear:
        return BackOff(codes, 1.0, power, hardware_bound, governing, floor, t_linear, None)
    factor = math.sqrt(t_linear / governing) * _SCALE_MARGIN
    backoff = factor * factor
    by = f"{-linear_to_db(backoff):.2f} dB"
    if floor > t_linear:
        warning = (
            f"this radio's calibration ({_calibration_text(hardware)}) holds at best "
            f"{_db(floor, basis)} here (its calibration floor); the limit is "
            f"{_db(t_linear, basis)}: weights backed off by {by}"
        )
    elif hardware_bound is not None:
        warning = (
            f"the calibration bound of the emitted weights ({_calibration_text(hardware)}) "
            f"was {_db(governing, basis)}, above the limit {_db(t_linear, basis)}: "
            f"weights backed off by {by}"
        )
    else:
        warning = (
            f"the quantised weights' certified LER power {_db(governing, basis)} exceeded "
            f"the limit {_db(t_linear, basis)}: weights backed off by {by}"
        )
    return BackOff(
        codes=codes.scaled(factor),
        factor=factor,
        max_ler_power=power * backoff,
        max_ler_power_hardware=None if hardware_bound is None else hardware_bound * backoff,
        governing_before=governing,
        floor=floor,
        threshold=t_linear,
        warning=warning,
    )


def emit(
    basis: LerBasis,
    hardware: Hardware,
    w: ArrayLike,
    t_linear: float,
    *,
    a_us: ArrayLike | None = None,
    taps: QuantiserTaps | None = None,
    margin_db: float = 0.0,
) -> Emission:
    """Return the certified emission of the ideal weights ``w`` on ``hardware``.

    :func:`nearfield.solvers.hardware.quantise`, then :func:`back_off`.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    hardware : Hardware
        The radio.
    w : array_like, shape (N,)
        Any method's ideal weights.
    t_linear : float
        The threshold the governing bound must meet, internal linear.
    a_us : array_like, shape (N,), optional
        The user's steering vector (to report the user power).
    taps : QuantiserTaps, optional
        The basis' quantiser taps, if the caller holds them.
    margin_db : float
        Recorded in the result: how far below ``t`` ``w`` was designed.
    """
    if not (math.isfinite(t_linear) and t_linear > 0):
        raise ValueError(f"t_linear must be finite and > 0, got {t_linear!r}")
    held = back_off(basis, hardware, quantise(basis, hardware, w, taps), t_linear)
    weights = unchecked_weights(hardware, held.codes)
    user_power = None
    if a_us is not None:
        user_power = float(abs(np.vdot(weights, np.asarray(a_us, dtype=np.complex128))) ** 2)
    return Emission(
        codes=held.codes,
        weights=weights,
        max_ler_power=held.max_ler_power,
        max_ler_power_hardware=held.max_ler_power_hardware,
        backoff=held.factor * held.factor,
        floor=held.floor,
        threshold=t_linear,
        margin_db=margin_db,
        user_power=user_power,
        warnings=() if held.warning is None else (held.warning,),
    )


def design_threshold(basis: LerBasis, hardware: Hardware, t_linear: float) -> float:
    """Return the threshold the ideal answer's coherent part is designed below (before margins).

    With a calibration model the bound is about ``(|w^H a| + sqrt(floor))^2`` at
    full power: where the floor leaves room below ``t``, the coherent part is held
    below ``(sqrt(t) - sqrt(floor))^2`` so that the sum fits without a back-off.
    Where it does not (floor >= t), ``t`` itself: the back-off then scales both
    parts, and a coherent part held below ``t`` is far below the floor already.
    """
    floor = calibration_floor(basis, hardware)
    if 0.0 < floor < t_linear:
        return (math.sqrt(t_linear) - math.sqrt(floor)) ** 2
    return t_linear


def emit_with_margin(
    basis: LerBasis,
    hardware: Hardware,
    solve: Callable[[float], ArrayLike],
    t_linear: float,
    *,
    a_us: ArrayLike | None = None,
    margins_db: Sequence[float] = DEFAULT_MARGINS_DB,
    taps: QuantiserTaps | None = None,
) -> Emission:
    """Return :func:`emit` of ``solve(t * 10**(-margin / 10))``, the margin grown until it fits.

    Parameters
    ----------
    solve : callable
        ``solve(t') -> w``: the method's ideal weights for the threshold ``t'``
        (e.g. ``lambda t: dosp.solve(basis, a_us, t).weights``).
    margins_db : sequence of float
        Margins tried in turn (dB below ``t``); the first whose emitted
        weights' certificate meets ``t`` without a back-off is returned (the
        calibration floor's back-off does not count: no margin removes it).
        If none does, the emission that needed the smallest back-off; the
        margins stop early for a user (``a_us`` given) whose emitted power does
        not exceed ``t`` even before the back-off (in the LER's shadow: a
        deeper margin serves it less still). A margin whose ideal weights are
        those of the margin before is not emitted again (the same codes).

    Other parameters as :func:`emit`. On the paper's scenario the first margin
    (3 dB) suffices for 40 of 40 users served above -3 dB with 5 to 7-bit phases
    and 0.5 dB steps (docs/hardware.md); the ideal answer costs as much as usual.
    """
    if not margins_db:
        raise ValueError("margins_db needs at least one margin")
    best: Emission | None = None
    base = design_threshold(basis, hardware, t_linear)
    previous: NDArray[np.complex128] | None = None
    for margin in margins_db:
        target = np.asarray(solve(base * 10.0 ** (-margin / 10.0)), dtype=np.complex128)
        if previous is not None and np.array_equal(target, previous):
            # The same ideal weights (the method cannot go deeper: DoSP at k = r, say) make the
            # same emission (how often: docs/performance.md).
            continue
        previous = target
        emission = emit(
            basis, hardware, target, t_linear, a_us=a_us, taps=taps, margin_db=float(margin)
        )
        undone = emission.max_ler_power / emission.backoff
        if undone <= t_linear:
            return emission
        if best is None or emission.backoff > best.backoff:
            best = emission
        user = emission.user_power
        if user is not None and user <= t_linear * emission.backoff:
            # Not served above t even before the back-off: a deeper margin keeps more of
            # the LER's subspace out and serves the user less still.
            break
    assert best is not None
    return best
