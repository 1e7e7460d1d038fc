"""What a solver returns: its raw answer, a batch of them, and the certified precoder.

Every solver of :mod:`nearfield.solvers` returns a :class:`Solution` (or a
:class:`BatchSolution` for many users); :func:`nearfield.solvers.base.finalize`
turns it into a :class:`Precoder` only after the exposure certificate. Powers
are internal: relative to the basis' reference power
(:attr:`nearfield.basis.LerBasis.power_scale`; 1 for the paper's model, so
relative to MRT).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from nearfield.hardware import Codes
from nearfield.units import linear_to_db

if TYPE_CHECKING:
    from nearfield.solvers.tiles import TileBounds

Details = Mapping[str, Any]


@dataclass(frozen=True, eq=False)
class Coordinates:
    """``conj(B^H w)`` of a solution's weights as its solver knows them, without the product.

    Attributes
    ----------
    x_conj : ndarray, shape (r,), complex128
        The coordinates (DoSP: ``conj(c)`` with its first ``k`` entries 0, over
        ``||a_proj||``).
    error : float
        An upper bound of ``||x_conj - conj(B^H w)||_2`` for the weights ``w``
        returned (their rounding included), internal amplitude units.
    bounds : TileBounds or None
        Every column's bounds of ``|x_conj^T S_q|`` from the basis' tiles, when the
        solver computed them for these very coordinates (RZF's last pass): the
        certificate then reads them instead of making the pass again.
    peak : float or None
        ``max_q |x_conj^T S_q|`` over every column of ``S`` (to rounding, the
        quotients' own included in ``error``), when the solver found it (DoSP's
        search ends with it: ``kernels.search_with_peak``): the certificate takes it
        instead of evaluating the amplitudes again.
    w_norm : float or None
        ``||w||`` of the weights returned, when the solver computed it (DoSP): the
        checks and the certificate of those very weights reuse it.
    """

    x_conj: NDArray[np.complex128]
    error: float
    bounds: TileBounds | None = None
    peak: float | None = None
    w_norm: float | None = None

    def scaled(self, factor: float, w_norm: float) -> Coordinates:
        """Return the coordinates of the weights times ``factor`` (their norm then ``w_norm``)."""
        x_conj = self.x_conj * factor
        bounds = None if self.bounds is None else self.bounds.scaled(factor, x_conj)
        peak = None if self.peak is None else self.peak * abs(factor)
        error = self.scaled_error(self.error, factor, w_norm)
        return Coordinates(x_conj, error, bounds, peak, w_norm)

    @staticmethod
    def scaled_error(error: Any, factor: Any, w_norm: Any) -> Any:
        """Return the error bound of scaled coordinates (floats, or arrays of them).

        The product's rounding (``u`` of each weight) moves ``B^H w`` by at most
        ``u ||w||`` (orthonormal columns, to a factor 2 to spare).
        """
        return error * factor + 2.0 * 2.0**-53 * w_norm


@dataclass(frozen=True, eq=False)
class Solution:
    """A solver's raw answer, before the exposure certificate.

    Attributes
    ----------
    weights : ndarray, shape (N,), complex128
        The paper's ``w`` (not its conjugate).
    k : int or None
        DoSP's number of basis vectors kept; None for other methods.
    orthogonal_rows : int
        ``h`` such that ``w`` is orthogonal to ``B[:, :h]`` by construction
        (0 when nothing is known); only makes the certificate cheaper.
    details : mapping
        Solver-specific figures (iterations, mu, ...), JSON-friendly.
    warnings : tuple of str
        Solver-specific warnings.
    coefficients : ndarray, shape (r,), complex128, or None
        ``conj(B^H a_us)`` if the solver computed it: the weak-user bound of
        :func:`nearfield.solvers.base.finalize` reuses it.
    coordinates : Coordinates or None
        ``conj(B^H w)`` if the solver knows it without a product with ``B``
        (DoSP), with its error bound: the certificate then starts from it.
    """

    weights: NDArray[np.complex128]
    k: int | None = None
    orthogonal_rows: int = 0
    details: Details = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    coefficients: NDArray[np.complex128] | None = None
    coordinates: Coordinates | None = None


@dataclass(frozen=True, eq=False)
class BatchSolution:
    """A batch solver's raw answers for ``U`` users, one row per user.

    Attributes
    ----------
    weights : ndarray, shape (U, N), complex128
        Row ``u`` is user ``u``'s ``w``.
    k : ndarray of int, shape (U,), or None
        DoSP's basis vectors kept per user; None for other methods.
    orthogonal_rows : ndarray of int, shape (U,)
        ``h`` of each row (see :class:`Solution`).
    details : mapping
        Solver-specific figures, the same for every user.
    warnings : sequence of tuple of str, optional
        Each user's warnings (None: no warnings).
    coordinates : ndarray, shape (U, r), complex128, optional
        Row ``u`` is :attr:`Coordinates.x_conj` of user ``u`` (see :class:`Solution`).
    coordinate_errors : ndarray, shape (U,), optional
        Their :attr:`Coordinates.error`; NaN for a user whose coordinates are not known.
    coordinate_peaks : ndarray, shape (U,), optional
        Their :attr:`Coordinates.peak`; NaN where not known.
    coefficients : ndarray, shape (U, r), complex128, optional
        Row ``u`` is :attr:`Solution.coefficients` of user ``u`` (``conj(B^H a_u)``),
        when the solver computed them: the weak-user bound then reads them.
    """

    weights: NDArray[np.complex128]
    k: NDArray[np.intp] | None
    orthogonal_rows: NDArray[np.intp]
    details: Details = field(default_factory=dict)
    warnings: Sequence[tuple[str, ...]] | None = None
    coordinates: NDArray[np.complex128] | None = None
    coordinate_errors: NDArray[np.float64] | None = None
    coordinate_peaks: NDArray[np.float64] | None = None
    coefficients: NDArray[np.complex128] | None = None

    def solutions(self) -> list[Solution]:
        """Return one :class:`Solution` per user (its weights a view of the row)."""
        n_users = self.weights.shape[0]
        notes = self.warnings if self.warnings is not None else [()] * n_users
        ks = [None] * n_users if self.k is None else self.k.tolist()
        rows = self.orthogonal_rows.tolist()
        coordinates: list[Coordinates | None] = [None] * n_users
        if self.coordinates is not None and self.coordinate_errors is not None:
            peaks = (
                [math.nan] * n_users
                if self.coordinate_peaks is None
                else self.coordinate_peaks.tolist()
            )
            for u, (error, peak) in enumerate(
                zip(self.coordinate_errors.tolist(), peaks, strict=True)
            ):
                if math.isfinite(error):
                    found = peak if math.isfinite(peak) else None
                    coordinates[u] = Coordinates(self.coordinates[u], error, peak=found)
        coefficient_rows: Sequence[NDArray[np.complex128] | None] = (
            [None] * n_users if self.coefficients is None else list(self.coefficients)
        )
        return [
            Solution(w, k, h, self.details, n, coefficients=c, coordinates=x)
            for w, k, h, n, c, x in zip(
                self.weights, ks, rows, notes, coefficient_rows, coordinates, strict=True
            )
        ]


@dataclass(frozen=True, eq=False)
class Precoder:
    """A certified precoder.

    Powers are internal (relative to the basis' reference power: MRT for the
    paper's model); :attr:`nearfield.basis.LerBasis.power_scale` converts them.

    Attributes
    ----------
    weights : ndarray, shape (N,), complex128
        The paper's ``w``, ``||w|| <= 1``.
    method : str
        Registry name of the solver.
    user_power : float
        ``|w^H a_us|^2`` at the carrier, internal, linear.
    max_ler_power : float
        Certified upper bound of ``|w^H a(r_q, f)|^2`` over the LER samples
        (and, with a band, over every frequency of it), internal, linear.
    threshold : float
        The threshold ``t`` it was computed for, internal, linear.
    k, rank : int or None
        DoSP's basis vectors kept and the basis rank (None for other methods).
    scale : float
        Factor the certificate applied to the solver's ``w`` (1 if none).
    details : mapping
        Solver-specific figures.
    warnings : tuple of str
        Human-readable warnings (user inside the LER, weights scaled, ...).
    codes : Codes or None
        On a radio with hardware: what it is programmed with (phase and gain
        codes, and the common ``scale``); ``weights`` is exactly their value and
        ``scale`` is ``codes.scale``. None for ideal complex weights.
    max_ler_power_hardware : float or None
        With a calibration model: the bound of the realised power on every LER
        sample at once that holds with the hardware's confidence, internal,
        linear; it is this bound that stays below ``threshold``.
    calibration_floor : float or None
        With a calibration model: the lowest such bound any ``w`` with
        ``||w|| = 1`` reaches on this LER, internal, linear.
    """

    weights: NDArray[np.complex128]
    method: str
    user_power: float
    max_ler_power: float
    threshold: float
    k: int | None = None
    rank: int | None = None
    scale: float = 1.0
    details: Details = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    codes: Codes | None = None
    max_ler_power_hardware: float | None = None
    calibration_floor: float | None = None

    @property
    def user_power_db(self) -> float:
        """User power in dB, internal."""
        return linear_to_db(self.user_power)

    @property
    def max_ler_power_db(self) -> float:
        """Certified max LER power in dB, internal."""
        return linear_to_db(self.max_ler_power)

    @property
    def threshold_db(self) -> float:
        """Threshold in dB, internal."""
        return linear_to_db(self.threshold)
