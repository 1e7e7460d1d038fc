"""What a radio with hardware emits: any method's answer turned into codes, certified.

On a radio whose :attr:`nearfield.radio.Radio.hardware` is set, every
single-stream method's answer goes through :func:`solve_emitted` instead of
:func:`nearfield.solvers.base.finalize`: the method is asked for its ideal
weights a few dB below the threshold (the quantisation error needs room), the
error-feedback quantiser turns them into codes
(:mod:`nearfield.solvers.hardware`), and the certificate runs on the emitted
weights themselves, exactly; with a calibration model the bound of the realised
power at the hardware's confidence is what is held below the threshold, the
common ``scale`` backed off where it must be, with a warning saying why and by
how much (docs/hardware.md).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from nearfield.basis import LerBasis
from nearfield.hardware import Hardware
from nearfield.solvers.base import _checked_weights, weak_user_warning
from nearfield.solvers.bound import power_upper_bound
from nearfield.solvers.hardware.emission import design_threshold, emit_with_margin
from nearfield.solvers.method import DEFAULT_WEAK_USER
from nearfield.solvers.results import Precoder, Solution

#: ``solve(basis, a_us, t_nodes) -> Solution``: a method's ideal answer at a threshold.
IdealSolver = Callable[[LerBasis, NDArray[np.complex128], float], Solution]


def solve_emitted(
    solver: IdealSolver,
    basis: LerBasis,
    a_us: NDArray[np.complex128],
    t_linear: float,
    method: str,
    weak_user: str = DEFAULT_WEAK_USER,
) -> Precoder:
    """Return the certified precoder a radio with hardware emits for ``method``'s answer.

    Parameters
    ----------
    solver : callable
        The method's ideal solver (``Method.design``, else ``Method.solve``).
    basis : LerBasis
        The LER's basis; ``basis.radio.hardware`` must be set.
    a_us : ndarray, shape (N,), complex128
        The user's steering vector (internal).
    t_linear : float
        The threshold, internal, linear (with a band, on the whole band).
    method, weak_user : str
        The method's name and weak-user template (as :func:`finalize` takes them).

    Returns
    -------
    Precoder
        ``weights`` the codes' value, ``scale`` theirs, ``codes`` set;
        ``max_ler_power`` the exact certificate of the emitted weights;
        ``max_ler_power_hardware`` and ``calibration_floor`` with a
        calibration model.
    """
    hardware = basis.radio.hardware
    if not isinstance(hardware, Hardware):
        raise ValueError("solve_emitted needs a radio with hardware")
    ideals: list[tuple[float, Solution, list[str]]] = []

    def ideal(t_design: float) -> NDArray[np.complex128]:
        solution = solver(basis, a_us, basis.node_threshold(t_design))
        w, notes, _ = _checked_weights(basis, solution.weights, solution.warnings, method)
        if not w.any() and a_us.any():
            # No power at all is no code word: MRT's codes, backed off to the limit, serve the
            # user as much as the limit allows.
            notes.append(
                f"{method} answered zero weights; the radio emits the user's own direction "
                f"(MRT) backed off to the limit instead"
            )
            w = np.asarray(a_us, dtype=np.complex128)
        elif not w.any():  # nothing reaches the user (behind every element): any code word
            notes.append(
                f"{method} answered zero weights and no weights reach this user; the radio "
                f"emits uniform codes backed off to the limit instead"
            )
            w = np.ones(basis.n_elements, dtype=np.complex128)
        ideals.append((t_design, solution, notes))
        return w

    emission = emit_with_margin(basis, hardware, ideal, t_linear, a_us=a_us)
    designed = design_threshold(basis, hardware, t_linear) * 10.0 ** (-emission.margin_db / 10.0)
    _, solution, notes = min(ideals, key=lambda entry: abs(entry[0] - designed))
    warnings = [*notes, *emission.warnings]
    user_power = float(emission.user_power if emission.user_power is not None else 0.0)
    if user_power <= t_linear:
        best = power_upper_bound(basis, a_us, t_linear, solution.coefficients)
        unit = basis.radio.propagation.db_unit
        warnings.append(
            weak_user_warning(
                method, user_power, t_linear, best, basis.power_scale, unit, weak_user
            )
        )
    details = {**solution.details, "design_margin_db": emission.margin_db}
    if emission.backoff != 1.0:
        details["backoff_db"] = float(-10.0 * np.log10(emission.backoff))
    calibrated = hardware.calibrated
    return Precoder(
        weights=emission.weights,
        method=method,
        user_power=user_power,
        max_ler_power=emission.max_ler_power,
        threshold=t_linear,
        k=solution.k,
        rank=basis.rank if solution.k is not None else None,
        scale=emission.codes.scale,
        details=details,
        warnings=tuple(warnings),
        codes=emission.codes,
        max_ler_power_hardware=emission.max_ler_power_hardware,
        calibration_floor=emission.floor if calibrated else None,
    )
