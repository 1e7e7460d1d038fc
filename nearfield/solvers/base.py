"""The exposure certificate every result passes, and the solver signatures.

A solver is a function ``solve(basis, a_us, t_linear) -> Solution`` (the
result types live in :mod:`nearfield.solvers.results`). The
registry (:mod:`nearfield.solvers`) never hands a raw :class:`Solution` out:
:func:`finalize` turns it into a :class:`Precoder` only after checking, from
``w``'s coordinates ``B^H w``, that the power on every LER sample stays below ``t``.

The certificate (:func:`certified_max_power`) is an upper bound of
``max_q |w^H a_q|^2`` over the LER samples, from the basis:

``|w^H a_q| <= |x[h:]^H S[h:, q]| + ||x[:h]|| + ||w|| * rho``

with ``x = B^H w``, ``rho = max_q ||a_q - B S[:, q]||`` (the stored tail
residual) and ``||S[:h, q]|| <= ||a_q|| = 1``. A solver whose ``w`` is
orthogonal to the first ``h`` basis vectors by construction (DoSP, with
``h = k``) declares ``h`` so that only rows ``h..r`` are evaluated; ``x[:h]``
is then rounding noise and the bound is tight to ~1e-15. ``x`` is the product
``B^H w``, or, for a solver that knows it without one (DoSP: ``c`` with its
first ``k`` entries 0, over ``||a_proj||``), its
:class:`~nearfield.solvers.results.Coordinates`, whose error bound times ``max_q
||S_q||`` is added (about 1e-11 on the paper's basis).

The maximum over ``q`` of the evaluated part is exact, found by branch and
bound over the basis' fine blocks of 128 samples
(:func:`nearfield.solvers.kernels.tail_max`): they are evaluated in decreasing
order of their triangle-inequality bound until no remaining bound exceeds the
maximum found (on the paper's LER, a few of 80 for a typical DoSP ``w``). DoSP's
search runs that branch and bound itself as it ends, from the blocks it evaluated
(:func:`nearfield.solvers.kernels.search_with_peak`), and hands the maximum over with
its coordinates (``Coordinates.peak``).

With a frequency band the columns of ``S`` are every sample at every node of
the band, and the maximum over them becomes a bound over the whole band
through :meth:`nearfield.basis.LerBasis.band_amplitude` (docs/wideband.md).
Solvers are handed the threshold the nodes must meet for the band to meet
``t`` (:meth:`nearfield.basis.LerBasis.node_threshold`); the certificate
checks ``t`` itself.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nearfield.basis import LerBasis
from nearfield.points import row_norms_squared, vector_norm
from nearfield.solvers import kernels
from nearfield.solvers.bound import power_upper_bound, power_upper_bounds
from nearfield.solvers.method import DEFAULT_WEAK_USER
from nearfield.solvers.results import BatchSolution, Coordinates, Precoder, Solution
from nearfield.solvers.tiles import built_tiles, max_amplitude
from nearfield.units import linear_to_db

#: Weights are scaled this little further below the threshold, against rounding.
_SCALE_MARGIN = 1.0 - 1e-9


def max_abs(values: NDArray[np.complex128]) -> float:
    """Return ``max |values|`` (0 for an empty array)."""
    if values.size == 0:
        return 0.0
    return float(np.abs(values).max())


FloatOrArray = float | NDArray[np.float64]
SolverFunction = Callable[[LerBasis, NDArray[np.complex128], float], Solution]
#: ``solve_rows(basis, a_rows (U, N), t_linear) -> BatchSolution``.
BatchSolverFunction = Callable[[LerBasis, NDArray[np.complex128], float], BatchSolution]


_COLUMN_NORMS: weakref.WeakKeyDictionary[LerBasis, NDArray[np.float64]] = (
    weakref.WeakKeyDictionary()
)


def head_column_norms(basis: LerBasis) -> NDArray[np.float64]:
    """Return ``max_q ||S[:h, q]||`` for every ``h = 0..r`` (cached per basis).

    The certificate bounds the rows a solver declares nil by construction with
    it; for unit-norm LER steering vectors it is at most 1.
    """
    cached = _COLUMN_NORMS.get(basis)
    if cached is None:
        peak = np.zeros(basis.rank)
        for block in basis.S_blocks:  # block by block: no (r, M) copy of S
            np.maximum(peak, np.cumsum(block.real**2 + block.imag**2, axis=0).max(axis=1), out=peak)
        cached = np.concatenate([[0.0], np.sqrt(peak)])
        cached.setflags(write=False)
        _COLUMN_NORMS[basis] = cached
    return cached


def coordinate_slack(basis: LerBasis, error: FloatOrArray) -> FloatOrArray:
    """Return what coordinates off ``B^H w`` by at most ``error`` add to every amplitude.

    ``error`` times ``max_q ||S_q||`` (floats, or arrays of them).
    """
    return error * float(head_column_norms(basis)[-1])


def certified_max_power(
    basis: LerBasis,
    w: NDArray[np.complex128],
    orthogonal_rows: int = 0,
    coordinates: Coordinates | None = None,
) -> float:
    """Return an upper bound of ``max_q |w^H a_q|^2`` over the LER samples (and band), linear.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    w : ndarray, shape (N,)
        Weights.
    orthogonal_rows : int
        ``h``: rows ``< h`` are bounded by ``||x[:h]||`` instead of evaluated.
        With none, and the basis' tiles built (:func:`nearfield.solvers.prepare`
        builds them), the maximum is :func:`nearfield.solvers.tiles.max_amplitude`'s:
        the same exact maximum, 5-10x faster for weights on every row (RZF's).
    coordinates : Coordinates, optional
        ``conj(B^H w)`` as the solver knows it, with a bound of its distance
        to the product itself: used instead of the product (an ``N x r`` pass
        over ``B``), the distance times ``max_q ||S_q||`` added to the bound;
        their ``peak``, when the solver found it, instead of the maximum.
    """
    h = min(max(int(orthogonal_rows), 0), basis.rank)
    known = None
    if coordinates is None:
        x_conj = np.dot(np.conj(w), basis.B)  # (B^H w)^*, without copying B
        slack = 0.0
    else:
        x_conj, known = coordinates.x_conj, coordinates.bounds
        slack = coordinate_slack(basis, coordinates.error)
    head = 0.0
    if coordinates is not None and coordinates.peak is not None:
        tail_max = coordinates.peak  # the solver's maximum over every column (DoSP's search)
    elif h == 0 and (tiles := built_tiles(basis)) is not None:
        # No orthogonal rows: the branch and bound would read all of S.
        tail_max = max_amplitude(basis, tiles, x_conj, known)
    else:
        tail_max = float(kernels.tail_max(x_conj, h, basis.S_blocks, basis.fine_row_max))
        head = vector_norm(x_conj[:h]) if h else 0.0
    w_norm = (
        vector_norm(w) if coordinates is None or coordinates.w_norm is None else coordinates.w_norm
    )
    bound = basis.band_amplitude(tail_max + head + slack + w_norm * basis.residual, w_norm)
    return bound * bound


def finalize(
    basis: LerBasis,
    a_us: NDArray[np.complex128],
    solution: Solution,
    t_linear: float,
    method: str,
    weak_user: str = DEFAULT_WEAK_USER,
) -> Precoder:
    """Return the certified :class:`Precoder` of a raw solution.

    ``method`` names the solver in the answer and its warnings; ``weak_user`` is
    its :attr:`~nearfield.solvers.method.Method.weak_user` template.

    What is returned when the solver's ``w`` fails the checks:

    - non-finite entries: the zero vector (no power anywhere), with a warning;
    - ``||w|| > 1``: ``w`` normalised to 1;
    - certified LER power above ``t``: ``w`` scaled by ``sqrt(t / bound)`` (the
      direction is kept, every power drops by the same factor), with a warning
      giving the factor. A returned ``w`` therefore always meets ``t`` on every
      sample, whatever the solver did.
    """
    coordinates = solution.coordinates
    known_norm = None if coordinates is None else coordinates.w_norm
    w, warnings, scale = _checked_weights(
        basis, solution.weights, solution.warnings, method, known_norm
    )
    if coordinates is not None and w is not solution.weights:
        # Normalised (||w|| was above 1 by rounding): the same coordinates, scaled; replaced
        # (invalid weights): none.
        coordinates = coordinates.scaled(scale, vector_norm(w)) if scale != 1.0 else None
    bound = certified_max_power(basis, w, solution.orthogonal_rows, coordinates)
    if bound > t_linear and coordinates is not None:
        # The coordinates' error bound must never be what scales an answer: the product decides.
        bound = certified_max_power(basis, w, solution.orthogonal_rows)
    factor = _threshold_factor(bound, t_linear)
    if factor != 1.0:
        w = w * factor
    user_power = float(abs(np.vdot(w, a_us)) ** 2)
    best_possible = (
        power_upper_bound(basis, a_us, t_linear, solution.coefficients)
        if user_power <= t_linear
        else None
    )
    return _precoder(
        basis, w, warnings, scale, factor, bound, user_power, t_linear, method,
        solution.k, solution.details, best_possible, weak_user,
    )  # fmt: skip


def _checked_weights(
    basis: LerBasis,
    weights: ArrayLike,
    notes: Sequence[str],
    method: str,
    known_norm: float | None = None,
) -> tuple[NDArray[np.complex128], list[str], float]:
    """Return ``(w, warnings, scale)``: the solver's ``w`` made finite and ``||w|| <= 1``.

    ``known_norm`` is ``||weights||`` when the solver computed it (its coordinates').
    """
    w = np.asarray(weights, dtype=np.complex128)
    warnings = list(notes)
    scale = 1.0
    right_shape = w.shape == (basis.n_elements,)
    if not right_shape:
        norm = math.nan
    else:
        norm = vector_norm(w) if known_norm is None or w is not weights else known_norm
    # A finite norm means finite entries; an infinite one may also come of huge finite ones.
    if not right_shape or (not math.isfinite(norm) and not np.all(np.isfinite(w))):
        warnings.append(f"{method} produced invalid weights; returning zero weights (no power)")
        w = np.zeros(basis.n_elements, dtype=np.complex128)
        norm = 0.0
    if norm > 1.0:
        scale /= norm
        w = w / norm
    return w, warnings, scale


def _threshold_factor(bound: float, t_linear: float) -> float:
    """Return the factor that brings a certified power ``bound`` below ``t`` (1 if it is)."""
    return math.sqrt(t_linear / bound) * _SCALE_MARGIN if bound > t_linear else 1.0


def _precoder(
    basis: LerBasis,
    w: NDArray[np.complex128],
    warnings: list[str],
    scale: float,
    factor: float,
    bound: float,
    user_power: float,
    t_linear: float,
    method: str,
    k: int | None,
    details: Mapping[str, float | int | str],
    best_possible: float | None = None,
    weak_user: str = DEFAULT_WEAK_USER,
) -> Precoder:
    """Return the :class:`Precoder` of checked weights ``w``, already multiplied by ``factor``.

    ``bound`` is the certified power before that factor, ``user_power`` that of
    the returned ``w``; ``warnings`` gets the scaling and weak-user notes
    (:func:`weak_user_warning`, with ``best_possible`` the upper bound of
    :func:`nearfield.solvers.bound.power_upper_bound`, computed for weak users only).
    """
    if factor != 1.0:
        scale *= factor
        bound *= factor * factor
        warnings.append(
            f"weights scaled by {factor:.6g} ({linear_to_db(factor * factor):.3f} dB) so that "
            f"the power on every LER sample stays below the threshold"
        )
    if user_power <= t_linear:
        unit = basis.radio.propagation.db_unit
        warnings.append(
            weak_user_warning(
                method, user_power, t_linear, best_possible, basis.power_scale, unit, weak_user
            )
        )
    return Precoder(
        weights=w,
        method=method,
        user_power=user_power,
        max_ler_power=bound,
        threshold=t_linear,
        k=k,
        rank=basis.rank if k is not None else None,
        scale=scale,
        details=dict(details),
        warnings=tuple(warnings),
    )


def _db_text(value: float, scale: float = 1.0, unit: str = "dB") -> str:
    """Return ``value * scale`` (linear) in dB with two decimals and ``unit``, never "-0.00"."""
    return f"{round(linear_to_db(value * scale), 2) + 0.0:.2f} {unit}"


def weak_user_warning(
    method: str,
    user_power: float,
    t_linear: float,
    best_possible: float | None,
    power_scale: float = 1.0,
    unit: str = "dB",
    template: str = DEFAULT_WEAK_USER,
) -> str:
    """Return the warning of a user whose power does not exceed the threshold.

    It says whose limit that is. ``best_possible`` is an upper bound of the
    user power of every precoder meeting ``t`` (None if not known): where it
    does not exceed ``t`` either, no precoder can serve the user; otherwise
    the method's own limit is named by its ``template``
    (:attr:`nearfield.solvers.method.Method.weak_user`), with the bound. Powers
    are internal; ``power_scale`` and ``unit`` give them in the LER's unit.
    """

    def db(value: float) -> str:
        return _db_text(value, power_scale, unit)

    head = f"user power {db(user_power)} does not exceed the threshold {db(t_linear)}"
    if best_possible is not None and best_possible <= t_linear:
        return (
            f"{head}, and no precoder can exceed it here: every precoder meeting the threshold "
            f"reaches at most {db(best_possible)} (a bound from the total "
            f"exposure the LER's samples allow)"
        )
    bound = (
        f"; a precoder meeting the threshold may reach up to {db(best_possible)} here "
        f"(an upper bound)"
        if best_possible is not None
        else ""
    )
    return head + template.format(method=method, bound=bound)


def certified_max_power_many(
    basis: LerBasis,
    weights: NDArray[np.complex128],
    orthogonal_rows: NDArray[np.intp],
    norms: NDArray[np.float64] | None = None,
    coordinates: NDArray[np.complex128] | None = None,
    coordinate_errors: NDArray[np.float64] | None = None,
    coordinate_peaks: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """Return :func:`certified_max_power` of every row of ``weights``, vectorised, linear.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    weights : ndarray, shape (U, N), complex128
        One ``w`` per row.
    orthogonal_rows : array_like of int, shape (U,)
        ``h`` of each ``w``.
    norms : ndarray, shape (U,), optional
        ``||w||`` of each row, if already known (computed otherwise).
    coordinates, coordinate_errors : ndarray, shape (U, r) and (U,), optional
        The rows' :class:`~nearfield.solvers.results.Coordinates` (errors NaN
        where not known: those rows' products are computed).
    coordinate_peaks : ndarray, shape (U,), optional
        Their ``peak`` (NaN where not known), used instead of the maximum.

    Notes
    -----
    The same bound: ``x = B^H w`` for all rows at once (as ``conj(W conj(B))``: no
    copy of ``W``), then, for rows without a ``peak``, the same compiled branch and
    bound over blocks (:func:`~nearfield.solvers.kernels.tail_max`) user by user, which measured
    faster than a lock-step one over users with matrix products on every LER
    tried (0.022 against 0.023 ms/user for 400 users on the paper's LER; 1.8
    against 7.8 ms/user for 5 users of a 15-frequency band). Equal to the
    one-by-one value to rounding (~1e-15 relative).
    """
    r = basis.rank
    h = np.clip(np.asarray(orthogonal_rows, dtype=np.intp), 0, r)
    slack = np.zeros(weights.shape[0])
    if coordinates is None or coordinate_errors is None:
        x_conj = np.conj(weights @ basis.B_conj)  # (U, r): row u is (B^H w_u)^*
    else:
        known = np.isfinite(coordinate_errors)
        x_conj = np.array(coordinates, dtype=np.complex128)
        unknown = np.flatnonzero(~known)
        if unknown.size:
            x_conj[unknown] = np.conj(weights[unknown] @ basis.B_conj)
        slack[known] = coordinate_slack(basis, coordinate_errors[known])
    in_tail = np.arange(r)[None, :] >= h[:, None]
    head = np.sqrt(np.sum(np.where(in_tail, 0.0, x_conj.real**2 + x_conj.imag**2), axis=1))
    n_users = weights.shape[0]
    tail_max = np.zeros(n_users)
    peaked = np.zeros(n_users, dtype=bool)
    if coordinates is not None and coordinate_errors is not None and coordinate_peaks is not None:
        peaked = np.isfinite(coordinate_errors) & np.isfinite(coordinate_peaks)
        tail_max[peaked] = coordinate_peaks[peaked]  # the solver's maximum over every column
        head[peaked] = 0.0
    if r:
        for u in np.flatnonzero(~peaked).tolist():
            tail_max[u] = kernels.tail_max(x_conj[u], int(h[u]), basis.S_blocks,
                                           basis.fine_row_max)  # fmt: skip
    if norms is None:
        norms = _row_norms(weights)
    bound = tail_max + head + slack + norms * basis.residual
    if basis.band_bound is not None:
        bound = basis.band_bound.amplitudes(bound, norms)
    return bound * bound


def _row_norms(rows: NDArray[np.complex128]) -> NDArray[np.float64]:
    """Return the 2-norm of every row of a complex ``(U, N)`` array."""
    return np.sqrt(row_norms_squared(rows))


def finalize_many(
    basis: LerBasis,
    a_users: NDArray[np.complex128],
    solutions: Sequence[Solution],
    t_linear: float,
    method: str,
    weak_user: str = DEFAULT_WEAK_USER,
) -> list[Precoder]:
    """Return :func:`finalize` of every solution, with the certificate vectorised over users.

    Parameters
    ----------
    a_users : ndarray, shape (N, U), complex128
        The users' steering vectors, one per column, in the order of ``solutions``.

    Other parameters as :func:`finalize`; the semantics are its own, user by user.
    """
    if a_users.shape[1] != len(solutions):
        raise ValueError(f"{a_users.shape[1]} users but {len(solutions)} solutions")
    n = basis.n_elements
    weights = np.zeros((len(solutions), n), dtype=np.complex128)
    for u, solution in enumerate(solutions):
        w = np.asarray(solution.weights)
        if w.shape == (n,):
            weights[u] = w
        else:  # made zero, with a warning, by _finalize_rows' checks
            weights[u] = np.nan
    return _finalize_rows(
        basis,
        a_users.T,
        weights,
        np.array([s.orthogonal_rows for s in solutions], dtype=np.intp),
        [s.warnings for s in solutions],
        [s.k for s in solutions],
        [s.details for s in solutions],
        t_linear,
        method,
        overwrite=True,
        weak_user=weak_user,
    )


def finalize_batch(
    basis: LerBasis,
    a_rows: NDArray[np.complex128],
    batch: BatchSolution,
    t_linear: float,
    method: str,
    overwrite: bool = False,
    weak_user: str = DEFAULT_WEAK_USER,
) -> list[Precoder]:
    """Return :func:`finalize` of every row of a :class:`BatchSolution`, vectorised.

    Parameters
    ----------
    a_rows : ndarray, shape (U, N), complex128
        The users' steering vectors, one per row.
    batch : BatchSolution
        The raw answers.
    overwrite : bool
        Whether the rows of ``batch.weights`` that need scaling may be scaled
        in place (no copy of the whole array); the default leaves them untouched.

    Other parameters as :func:`finalize`; the semantics are its own, row by
    row: non-finite rows become zeros with a warning, rows with ``||w|| > 1``
    are normalised, and rows whose certified power exceeds ``t`` are scaled.
    The returned precoders' weights are rows of one ``(U, N)`` array.
    """
    n_users = batch.weights.shape[0]
    return _finalize_rows(
        basis,
        a_rows,
        batch.weights,
        batch.orthogonal_rows,
        batch.warnings if batch.warnings is not None else [()] * n_users,
        [None] * n_users if batch.k is None else batch.k.tolist(),
        [batch.details] * n_users,
        t_linear,
        method,
        overwrite,
        weak_user,
        batch.coordinates,
        batch.coordinate_errors,
        batch.coefficients,
        batch.coordinate_peaks,
    )


def _finalize_rows(
    basis: LerBasis,
    a_rows: NDArray[np.complex128],
    raw: NDArray[np.complex128],
    orthogonal_rows: NDArray[np.intp],
    notes: Sequence[Sequence[str]],
    ks: Sequence[int | None],
    details: Sequence[Mapping[str, float | int | str]],
    t_linear: float,
    method: str,
    overwrite: bool,
    weak_user: str = DEFAULT_WEAK_USER,
    coordinates: NDArray[np.complex128] | None = None,
    coordinate_errors: NDArray[np.float64] | None = None,
    coefficients: NDArray[np.complex128] | None = None,
    coordinate_peaks: NDArray[np.float64] | None = None,
) -> list[Precoder]:
    """Return :func:`finalize_batch` of raw weights rows, with each row's notes, k and details.

    ``coordinates`` and ``coordinate_errors`` as :func:`certified_max_power_many` takes
    them (and ``coordinate_peaks``), for the raw rows: normalised rows get them scaled,
    replaced rows none. ``coefficients``: the users' ``conj(B^H a_u)`` rows, if the
    solver made them (the weak-user bound then needs no product with ``B``).
    """
    weights = raw
    n_users = weights.shape[0]
    warnings = [list(n) for n in notes]
    scales = np.ones(n_users)
    norms = _row_norms(weights)
    finite = np.isfinite(norms)
    big = np.flatnonzero(finite & (norms > 1.0))
    bad = np.flatnonzero(~finite)  # a non-finite entry, or a finite row whose norm overflows
    if (big.size or bad.size) and not overwrite:
        weights = weights.copy()
    if big.size:
        scales[big] = 1.0 / norms[big]
        weights[big] *= scales[big, None]
    for u in bad.tolist():
        weights[u], warnings[u], scales[u] = _checked_weights(basis, weights[u], notes[u], method)
    changed = np.concatenate([big, bad])
    norms[changed] = _row_norms(weights[changed])
    if coordinates is not None and coordinate_errors is not None and changed.size:
        # As finalize does with a Solution's coordinates (Coordinates.scaled).
        coordinates = coordinates.copy()
        coordinate_errors = coordinate_errors.copy()
        coordinates[big] *= scales[big, None]
        coordinate_errors[big] = Coordinates.scaled_error(
            coordinate_errors[big], scales[big], norms[big]
        )
        coordinate_errors[bad] = np.nan
        if coordinate_peaks is not None:
            coordinate_peaks = coordinate_peaks.copy()
            coordinate_peaks[big] *= scales[big]
            coordinate_peaks[bad] = np.nan
    bounds = certified_max_power_many(
        basis, weights, orthogonal_rows, norms, coordinates, coordinate_errors, coordinate_peaks
    )
    if coordinates is not None and coordinate_errors is not None:
        # As finalize: where the coordinates' bound is over t, the product's decides.
        for u in np.flatnonzero((bounds > t_linear) & np.isfinite(coordinate_errors)).tolist():
            bounds[u] = certified_max_power(basis, weights[u], int(orthogonal_rows[u]))
    factors = np.ones(n_users)
    over = np.flatnonzero(bounds > t_linear)
    if over.size:
        factors[over] = np.sqrt(t_linear / bounds[over]) * _SCALE_MARGIN
        if weights is raw and not overwrite:
            weights = weights.copy()
        weights[over] *= factors[over, None]
    user_power = np.abs(np.vecdot(weights, a_rows)) ** 2
    # The weak users' bounds in one call (the same loops as the single answer's); from the
    # solver's coefficients where it gave them, as finalize does, not a product with B each.
    best_possible: list[float | None] = [None] * n_users
    weak = np.flatnonzero(user_power <= t_linear)
    if weak.size:
        known = None if coefficients is None else coefficients[weak]
        bests = power_upper_bounds(basis, a_rows[weak], t_linear, known)
        for u, best in zip(weak.tolist(), bests.tolist(), strict=True):
            best_possible[u] = best
    return [
        _precoder(
            basis, w, warnings[u], float(scales[u]), float(factors[u]), float(bounds[u]),
            float(user_power[u]), t_linear, method, ks[u], details[u], best_possible[u],
            weak_user,
        )
        for u, w in enumerate(weights)
    ]  # fmt: skip
