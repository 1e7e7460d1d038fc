"""Real hardware: quantised phase shifters and attenuators, and calibration errors.

A radio with ``hardware`` (docs/hardware.md) cannot emit any complex
weights: element ``n`` emits ``scale * g_n * exp(j 2 pi p_n / 2**phase_bits)``.
This package turns any method's ideal weights into codes designed for the LER
and certifies what is emitted:

- :mod:`~nearfield.hardware`: :class:`Hardware` (the configuration's
  ``hardware`` block), :class:`Codes`, :func:`emitted_weights`, and the
  rounding baseline :func:`nearest_codes`;
- :mod:`~nearfield.solvers.hardware.quantiser`: the error-feedback quantiser that
  shapes the quantisation error out of the LER (:func:`quantise`, with taps
  computed once per basis by :func:`quantiser_taps`);
- :mod:`~nearfield.solvers.hardware.certificate`: a rigorous certificate of any
  weights' LER power, fast for weights that are not orthogonal to the basis
  (:func:`certified_emitted_power`, :func:`emitted_bound`, and
  :func:`codes_bound` / :func:`codes_certificate` straight from the codes);
- :mod:`~nearfield.solvers.hardware.calibration`: the bound on the realised power
  under calibration errors that holds with the hardware's confidence
  (:func:`calibration_bound`), and the LER's calibration floor;
- :mod:`~nearfield.solvers.hardware.emission`: the back-off of given codes and its
  warning (:func:`back_off`), and all of it for one answer (:func:`emit`,
  :func:`emit_with_margin`).

:func:`prepare` computes what is per basis (taps, tiles, amplitude limits)
ahead of the first request.
"""

from nearfield.basis import LerBasis
from nearfield.hardware import (
    Codes,
    Hardware,
    check_codes,
    emitted_weights,
    nearest_codes,
)
from nearfield.solvers.hardware.calibration import (
    AmplitudeLimits,
    CalibrationBound,
    WeightNorms,
    amplitude_limits,
    calibration_bound,
    calibration_bound_of_norms,
    calibration_floor,
    floor_report,
    floor_warning,
    sample_realised,
)
from nearfield.solvers.hardware.certificate import (
    EmittedBound,
    certified_emitted_power,
    codes_bound,
    codes_certificate,
    emitted_bound,
    float32_rows_error,
)
from nearfield.solvers.hardware.emission import BackOff, Emission, back_off, emit, emit_with_margin
from nearfield.solvers.hardware.quantiser import QuantiserTaps, quantise, quantiser_taps
from nearfield.solvers.tiles import sample_tiles


def prepare(basis: LerBasis) -> None:
    """Compute ``basis``'s quantiser taps, certificate tiles, copies of ``B`` and limits now.

    About 1 s on the paper's basis; without it the first request pays for it.
    """
    quantiser_taps(basis)
    float32_rows_error(basis)  # makes the float32 rows too
    basis.complex64_columns()
    sample_tiles(basis)
    amplitude_limits(basis)


__all__ = [
    "AmplitudeLimits",
    "BackOff",
    "CalibrationBound",
    "Codes",
    "Emission",
    "EmittedBound",
    "Hardware",
    "QuantiserTaps",
    "WeightNorms",
    "amplitude_limits",
    "back_off",
    "calibration_bound",
    "calibration_bound_of_norms",
    "calibration_floor",
    "certified_emitted_power",
    "check_codes",
    "codes_bound",
    "codes_certificate",
    "emit",
    "emit_with_margin",
    "emitted_bound",
    "emitted_weights",
    "float32_rows_error",
    "floor_report",
    "floor_warning",
    "nearest_codes",
    "prepare",
    "quantise",
    "quantiser_taps",
    "sample_realised",
]
