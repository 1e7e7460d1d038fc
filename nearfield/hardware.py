"""The radio's hardware: quantised phase shifters and attenuators, and their calibration.

Element ``n`` emits ``w_n = scale * g_n * exp(j 2 pi p_n / 2**phase_bits)`` with an
integer phase code ``p_n`` in ``0 .. 2**phase_bits - 1``, an attenuation
``g_n = 10**(-step_db * a_n / 20)`` with an integer code ``a_n`` in
``0 .. floor(range_db / step_db)`` (all 0 for phase-only hardware) and one common
real ``scale > 0`` (docs/hardware.md). After calibration each element
still has a random gain and phase error: it radiates ``w_n (1 + d_n) exp(j f_n)``
with ``d_n ~ N(0, sd^2)``, ``sd = gain_rms_db ln(10) / 20`` and ``f_n ~ N(0, sf^2)``,
``sf = radians(phase_rms_deg)``, all independent.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: Largest phase resolution accepted, bits.
MAX_PHASE_BITS = 16
#: Largest residual phase error accepted after calibration, degrees rms.
MAX_PHASE_RMS_DEG = 30.0
#: Largest residual gain error accepted after calibration, dB rms.
MAX_GAIN_RMS_DB = 3.0
#: Confidence levels accepted: at least an even chance, never certainty.
MIN_CONFIDENCE = 0.5
DEFAULT_CONFIDENCE = 0.999


def _finite_number(value: Any, key: str) -> float:
    """Return ``value`` as a float, or raise a ValueError naming the configuration ``key``."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{key} must be a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{key} must be finite, got {value!r}")
    return number


#: :class:`Hardware`'s cached tables (``functools.cached_property``), left out of its pickles.
_CACHED_TABLES = frozenset({"_level_midpoints", "_phase_tables", "_gain_levels", "_phasors"})


@dataclass(frozen=True)
class Hardware:
    """One access point's radio hardware, as its configuration's ``hardware`` block gives it.

    Attributes
    ----------
    phase_bits : int
        Phase resolution: each element's phase is one of ``2**phase_bits``
        states over 360 degrees (1 to 16).
    gain_step_db : float or None
        Attenuator step, dB (> 0); None for phase-only hardware (``gain: fixed``).
    gain_range_db : float or None
        Attenuator range below the strongest setting, dB (>= ``gain_step_db``);
        None for phase-only hardware.
    phase_rms_deg : float or None
        Residual phase error per element after calibration, degrees rms
        (0 to 30); None without a calibration model.
    gain_rms_db : float or None
        Residual gain error per element after calibration, dB rms (0 to 3);
        None without a calibration model.
    confidence : float
        Probability that the calibrated bound holds at every LER sample at
        once (0.5 <= confidence < 1).
    """

    phase_bits: int
    gain_step_db: float | None = None
    gain_range_db: float | None = None
    phase_rms_deg: float | None = None
    gain_rms_db: float | None = None
    confidence: float = DEFAULT_CONFIDENCE

    def __post_init__(self) -> None:
        bits = self.phase_bits
        if isinstance(bits, bool) or not isinstance(bits, int | np.integer):
            raise ValueError(f"phase_bits must be an integer, got {bits!r}")
        if not 1 <= int(bits) <= MAX_PHASE_BITS:
            raise ValueError(f"phase_bits must be 1 to {MAX_PHASE_BITS}, got {bits!r}")
        object.__setattr__(self, "phase_bits", int(bits))
        if (self.gain_step_db is None) != (self.gain_range_db is None):
            raise ValueError("gain needs both step_db and range_db, or `gain: fixed` for neither")
        if self.gain_step_db is not None:
            step = _finite_number(self.gain_step_db, "gain.step_db")
            span = _finite_number(self.gain_range_db, "gain.range_db")
            if step <= 0:
                raise ValueError(f"gain.step_db must be > 0 dB, got {self.gain_step_db!r}")
            if span < step:
                raise ValueError(
                    f"gain.range_db must be at least gain.step_db ({step:g} dB), got {span!r}"
                )
            if span / step > 1e6:
                raise ValueError(
                    f"gain.range_db / gain.step_db must be at most 1e6 codes, got {span / step:g}"
                )
            object.__setattr__(self, "gain_step_db", step)
            object.__setattr__(self, "gain_range_db", span)
        if (self.phase_rms_deg is None) != (self.gain_rms_db is None):
            raise ValueError(
                "calibration needs both phase_rms_deg and gain_rms_db (0 where there is no error)"
            )
        if self.phase_rms_deg is not None:
            phase = _finite_number(self.phase_rms_deg, "calibration.phase_rms_deg")
            gain = _finite_number(self.gain_rms_db, "calibration.gain_rms_db")
            if not 0.0 <= phase <= MAX_PHASE_RMS_DEG:
                raise ValueError(
                    f"calibration.phase_rms_deg must be 0 to {MAX_PHASE_RMS_DEG:g} degrees, "
                    f"got {self.phase_rms_deg!r}"
                )
            if not 0.0 <= gain <= MAX_GAIN_RMS_DB:
                raise ValueError(
                    f"calibration.gain_rms_db must be 0 to {MAX_GAIN_RMS_DB:g} dB, "
                    f"got {self.gain_rms_db!r}"
                )
            object.__setattr__(self, "phase_rms_deg", phase)
            object.__setattr__(self, "gain_rms_db", gain)
        confidence = _finite_number(self.confidence, "confidence")
        if not MIN_CONFIDENCE <= confidence < 1.0:
            raise ValueError(
                f"confidence must be in [{MIN_CONFIDENCE:g}, 1), got {self.confidence!r}"
            )
        object.__setattr__(self, "confidence", confidence)

    @property
    def phase_only(self) -> bool:
        """True for ``gain: fixed``: every element at the same amplitude."""
        return self.gain_step_db is None

    @property
    def n_phase_codes(self) -> int:
        """Number of phase states, ``2**phase_bits``."""
        return 1 << self.phase_bits

    @property
    def max_gain_code(self) -> int:
        """Largest attenuation code, ``floor(range_db / step_db)`` (0 for phase-only)."""
        if self.gain_step_db is None or self.gain_range_db is None:
            return 0
        # The ratio of two decimal settings (31 / 0.5) may round just below an integer.
        return math.floor(self.gain_range_db / self.gain_step_db * (1.0 + 1e-12))

    @property
    def calibrated(self) -> bool:
        """True when a calibration error model is given."""
        return self.phase_rms_deg is not None

    @property
    def phase_sigma_rad(self) -> float:
        """``sf``: standard deviation of the phase error, radians (0 without calibration)."""
        return math.radians(self.phase_rms_deg or 0.0)

    @property
    def gain_sigma(self) -> float:
        """``sd``: standard deviation of the relative amplitude error (0 without calibration)."""
        return (self.gain_rms_db or 0.0) * math.log(10.0) / 20.0

    def gain_levels(self) -> NDArray[np.float64]:
        """Return ``g_a = 10**(-step_db a / 20)`` for ``a = 0 .. max_gain_code``, decreasing.

        Computed once (read-only array): the quantiser reads it on every call.
        """
        return self._gain_levels

    def phasors(self) -> NDArray[np.complex128]:
        """Return ``exp(j 2 pi p / 2**phase_bits)`` for every phase code ``p`` (read-only)."""
        return self._phasors

    def level_midpoints(self) -> NDArray[np.float64]:
        """Return the midpoints of consecutive :meth:`gain_levels` (read-only), decreasing."""
        return self._level_midpoints

    def phase_tables(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return the real and imaginary parts of :meth:`phasors` (read-only)."""
        return self._phase_tables

    @cached_property
    def _level_midpoints(self) -> NDArray[np.float64]:
        levels = self._gain_levels
        midpoints = 0.5 * (levels[:-1] + levels[1:])
        midpoints.flags.writeable = False
        return midpoints

    @cached_property
    def _phase_tables(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        cos = np.ascontiguousarray(self._phasors.real)
        sin = np.ascontiguousarray(self._phasors.imag)
        cos.flags.writeable = False
        sin.flags.writeable = False
        return cos, sin

    @cached_property
    def _gain_levels(self) -> NDArray[np.float64]:
        codes = np.arange(self.max_gain_code + 1, dtype=np.float64)
        levels = 10.0 ** (-(self.gain_step_db or 0.0) * codes / 20.0)
        levels.flags.writeable = False
        return levels

    @cached_property
    def _phasors(self) -> NDArray[np.complex128]:
        angles = 2.0 * np.pi * np.arange(self.n_phase_codes) / self.n_phase_codes
        phasors = np.exp(1j * angles)
        phasors.flags.writeable = False
        return phasors

    def __getstate__(self) -> dict[str, Any]:
        """Return the pickled state: the settings, not the cached tables (made again on use).

        Unpickled, the tables would come back writable: a new type to numba, whose
        kernels would compile again in the process that received them (a heavy-solver
        process: seconds within a request's deadline). Made again, they are read-only.
        """
        return {k: v for k, v in self.__dict__.items() if k not in _CACHED_TABLES}

    def as_dict(self) -> dict[str, Any]:
        """Return the configuration's ``hardware`` block (JSON-friendly) this was made of."""
        out: dict[str, Any] = {"phase_bits": self.phase_bits}
        out["gain"] = (
            "fixed"
            if self.phase_only
            else {"step_db": self.gain_step_db, "range_db": self.gain_range_db}
        )
        if self.calibrated:
            out["calibration"] = {
                "phase_rms_deg": self.phase_rms_deg,
                "gain_rms_db": self.gain_rms_db,
            }
        out["confidence"] = self.confidence
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> Hardware:
        """Return the hardware of a configuration's ``hardware`` block (see :meth:`as_dict`).

        Raises
        ------
        ValueError
            Naming the key (``phase_bits``, ``gain.step_db``, ``gain.range_db``,
            ``calibration.phase_rms_deg``, ``calibration.gain_rms_db``,
            ``confidence``) and the reason.
        """
        if not isinstance(values, Mapping):
            raise ValueError(f"hardware must be a mapping, got {values!r}")
        known = {"phase_bits", "gain", "calibration", "confidence"}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"hardware has unknown keys {unknown}; expected {sorted(known)}")
        if "phase_bits" not in values:
            raise ValueError("phase_bits is required in hardware")
        gain = values.get("gain", "fixed")
        step = span = None
        if gain != "fixed":
            if not isinstance(gain, Mapping):
                raise ValueError(f"gain must be `fixed` or {{step_db, range_db}}, got {gain!r}")
            extra = sorted(set(gain) - {"step_db", "range_db"})
            if extra:
                raise ValueError(f"gain has unknown keys {extra}; expected step_db, range_db")
            for key in ("step_db", "range_db"):
                if key not in gain:
                    raise ValueError(f"gain.{key} is required (or `gain: fixed`)")
            step, span = gain["step_db"], gain["range_db"]
        calibration = values.get("calibration")
        phase_rms = gain_rms = None
        if calibration is not None:
            if not isinstance(calibration, Mapping):
                raise ValueError(
                    f"calibration must be {{phase_rms_deg, gain_rms_db}}, got {calibration!r}"
                )
            extra = sorted(set(calibration) - {"phase_rms_deg", "gain_rms_db"})
            if extra:
                raise ValueError(
                    f"calibration has unknown keys {extra}; expected phase_rms_deg, gain_rms_db"
                )
            phase_rms = calibration.get("phase_rms_deg", 0.0)
            gain_rms = calibration.get("gain_rms_db", 0.0)
        return cls(
            phase_bits=values["phase_bits"],
            gain_step_db=step,
            gain_range_db=span,
            phase_rms_deg=phase_rms,
            gain_rms_db=gain_rms,
            confidence=values.get("confidence", DEFAULT_CONFIDENCE),
        )

    def fingerprint_token(self) -> str:
        """Return a short string that changes whenever anything the answers depend on does."""
        parts = [f"bits={self.phase_bits}"]
        parts.append(
            "gain=fixed"
            if self.phase_only
            else f"gain={self.gain_step_db!r}/{self.gain_range_db!r}"
        )
        if self.calibrated:
            parts.append(f"cal={self.phase_rms_deg!r}deg/{self.gain_rms_db!r}dB")
        parts.append(f"conf={self.confidence!r}")
        return "/hardware=" + ",".join(parts)


@dataclass(frozen=True, eq=False)
class Codes:
    """What a controller programs: per-element phase and attenuation codes, and the scale.

    Attributes
    ----------
    phase : ndarray of int, shape (N,)
        Phase codes ``p_n`` in ``0 .. 2**phase_bits - 1``.
    gain : ndarray of int, shape (N,)
        Attenuation codes ``a_n`` in ``0 .. max_gain_code`` (all 0 for phase-only).
    scale : float
        The common real amplitude ``scale > 0`` (internal units: ``||w|| <= 1``).
    """

    phase: NDArray[np.int64]
    gain: NDArray[np.int64]
    scale: float

    def __post_init__(self) -> None:
        phase = np.asarray(self.phase, dtype=np.int64)
        gain = np.asarray(self.gain, dtype=np.int64)
        if phase.ndim != 1 or phase.shape != gain.shape:
            raise ValueError(
                f"phase and gain codes must be two (N,) arrays, got {phase.shape}, {gain.shape}"
            )
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale must be finite and > 0, got {self.scale!r}")
        phase.flags.writeable = False
        gain.flags.writeable = False
        object.__setattr__(self, "phase", phase)
        object.__setattr__(self, "gain", gain)
        object.__setattr__(self, "scale", float(self.scale))

    def scaled(self, factor: float) -> Codes:
        """Return the same codes with ``scale * factor`` (a back-off)."""
        return Codes(self.phase, self.gain, self.scale * factor)

    def as_dict(self) -> dict[str, Any]:
        """Return ``{"phase": [...], "gain": [...], "scale": ...}`` (JSON-friendly)."""
        return {"phase": self.phase.tolist(), "gain": self.gain.tolist(), "scale": self.scale}


def check_codes(hardware: Hardware, codes: Codes) -> None:
    """Raise a ValueError if a code is out of ``hardware``'s range."""
    if codes.phase.size and (codes.phase.min() < 0 or codes.phase.max() >= hardware.n_phase_codes):
        raise ValueError(f"phase codes must be in 0 .. {hardware.n_phase_codes - 1}")
    if codes.gain.size and (codes.gain.min() < 0 or codes.gain.max() > hardware.max_gain_code):
        raise ValueError(f"gain codes must be in 0 .. {hardware.max_gain_code}")


def emitted_weights(hardware: Hardware, codes: Codes) -> NDArray[np.complex128]:
    """Return ``w_n = scale * g_n * exp(j 2 pi p_n / 2**phase_bits)``, the weights emitted.

    Parameters
    ----------
    hardware : Hardware
        The radio (phase resolution and attenuator steps).
    codes : Codes
        Phase and attenuation codes and the common scale.

    Returns
    -------
    ndarray, shape (N,), complex128
        The paper's ``w`` (not its conjugate), in internal units.
    """
    check_codes(hardware, codes)
    return unchecked_weights(hardware, codes)


def unchecked_weights(hardware: Hardware, codes: Codes) -> NDArray[np.complex128]:
    """Return :func:`emitted_weights` of codes known to be in range (what the quantiser made)."""
    amplitude = codes.scale * hardware.gain_levels()[codes.gain]
    return amplitude * hardware.phasors()[codes.phase]


def nearest_codes(hardware: Hardware, w: ArrayLike) -> Codes:
    """Return the codes nearest to ``w`` element by element (the rounding baseline).

    The scale puts the largest ``|w_n|`` on attenuation code 0 (every
    amplitude at ``|w_n| / max |w|``, rounded to the nearest step in dB and
    clipped to the range); phases are rounded. For phase-only hardware every
    amplitude is the same and the scale keeps ``||w||`` as it was. Nothing is
    designed for the LER: this is what a radio does with weights it is sent.
    """
    w = np.asarray(w, dtype=np.complex128)
    peak = float(np.max(np.abs(w))) if w.size else 0.0
    if not peak > 0:
        raise ValueError("cannot quantise all-zero weights")
    n = hardware.n_phase_codes
    phase = np.rint(np.angle(w) * (n / (2.0 * np.pi))).astype(np.int64) % n
    if hardware.phase_only:
        gain = np.zeros(w.shape, dtype=np.int64)
        scale = math.sqrt(float(np.vdot(w, w).real) / w.size)
    else:
        with np.errstate(divide="ignore"):
            attenuation_db = -20.0 * np.log10(np.abs(w) / peak)
        steps = np.rint(attenuation_db / float(hardware.gain_step_db))
        gain = np.clip(
            np.nan_to_num(steps, posinf=hardware.max_gain_code), 0, hardware.max_gain_code
        )
        gain = gain.astype(np.int64)
        scale = peak
    return Codes(phase, gain, scale)
