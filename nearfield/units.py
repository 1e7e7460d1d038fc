"""Units: wavelengths and metres, converted once at the edge of the system.

Everything inside :mod:`nearfield` is expressed in wavelengths. Configuration
files and requests may use metres (``unit: m``) together with a carrier
frequency; :func:`wavelengths_per_unit` gives the one factor that converts them.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

SPEED_OF_LIGHT_M_PER_S = 299_792_458.0

Unit = Literal["wavelength", "m"]


def wavelength_m(frequency_hz: float) -> float:
    """Return the free-space wavelength in metres of a carrier at ``frequency_hz`` (Hz).

    Raises
    ------
    ValueError
        If ``frequency_hz`` is not a finite positive number.
    """
    if not (math.isfinite(frequency_hz) and frequency_hz > 0):
        raise ValueError(f"frequency_hz must be a finite positive number, got {frequency_hz!r}")
    return SPEED_OF_LIGHT_M_PER_S / frequency_hz


def wavelengths_per_unit(unit: Unit, frequency_hz: float | None = None) -> float:
    """Return how many wavelengths one ``unit`` is: 1 for ``wavelength``, 1/lambda for ``m``.

    Multiply a coordinate given in ``unit`` by this factor to get it in wavelengths.

    Raises
    ------
    ValueError
        If ``unit`` is unknown, or is ``m`` without a valid ``frequency_hz``.
    """
    if unit == "wavelength":
        return 1.0
    if unit == "m":
        if frequency_hz is None:
            raise ValueError("unit 'm' needs frequency_hz to convert metres to wavelengths")
        return 1.0 / wavelength_m(frequency_hz)
    raise ValueError(f"unknown unit {unit!r}; expected 'wavelength' or 'm'")


def db_to_linear(value_db: float) -> float:
    """Return the linear power ratio ``10**(value_db/10)`` of a value in dB."""
    return 10.0 ** (value_db / 10.0)


POWER_FLOOR_DB = -300.0
"""dB values are clipped here: a perfect null (power 0) reads -300 dB, which JSON can carry."""


def linear_to_db(value: float) -> float:
    """Return ``10*log10(value)`` in dB, clipped below at :data:`POWER_FLOOR_DB` (-300 dB)."""
    if not value > 10.0 ** (POWER_FLOOR_DB / 10.0):
        return POWER_FLOOR_DB
    return 10.0 * math.log10(value)


def linear_to_db_array(values: ArrayLike) -> NDArray[np.float64]:
    """Return ``10*log10(values)`` elementwise in dB, clipped below at :data:`POWER_FLOOR_DB`."""
    power = np.asarray(values, dtype=np.float64)
    floor = 10.0 ** (POWER_FLOOR_DB / 10.0)
    return 10.0 * np.log10(np.maximum(power, floor))
