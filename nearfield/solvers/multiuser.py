"""Multi-user precoders: K users served at once, the summed exposure of all streams under t.

Problem. Users ``k = 1..K`` with steering vectors ``a_k`` (the columns of ``H``,
``N x K``) each get a stream ``w_k``. Maximise the smallest user power
``|w_k^H a_k|^2`` subject to the total transmit power ``sum_k ||w_k||^2 <= 1``
and the summed LER power ``sum_k |w_k^H a_q|^2 <= t`` on every constraint column
``q`` of the basis, with the interference ``w_j^H a_k`` (``j != k``) cancelled.

``dosp-zf`` (DoSP's idea applied to K users)
--------------------------------------------
Null the first ``k`` basis vectors (the LER's dominant subspace ``B_k``) and
zero-force among the users inside the rest: with ``P_k = I - B_k B_k^H``,
``G(k) = H^H P_k H`` (``K x K``) and ``E(k) = G(k)^-1``,

``W(k) = P_k H E(k)``, so that ``W^H H = I`` (no interference) and ``W^H W = E``.

User ``j``'s zero-forcing gain is ``g_j = 1 / E_jj``. With ``w_j = sqrt(p_j)
W_j / ||W_j||`` the max-min split of the linear program "maximise ``min_j p_j
g_j`` subject to ``sum_j p_j <= 1`` and ``sum_j p_j L_jq <= t``" (``L_jq`` the
unit stream's LER power, all ``>= 0``) gives every user the same power ``s``:
any user above the minimum could give power back without hurting another.
So ``p_j = s / g_j``, ``w_j = sqrt(s) W_j``, and

``s(k) = min(1 / trace E(k), t / leak(k))``, ``leak(k) = max_q ||E(k) z_q(k)||^2``,

where ``z_q(k) = (a_j^H P_k a_q)_j = (sum_{i >= k} conj(c_ij) S[i, q])_j`` (``c =
B^H H``) is the DoSP amplitude of every user at once. ``1 / trace E`` grows as
``k`` falls (``G(k)`` grows in the Loewner order), ``leak`` usually grows too.

The truncation: one ``k`` for all users, the best one over ``k = 0..r``,
found by :func:`best_common_k` without evaluating every ``k`` on every sample
(notes there): for 4 users on the paper's LER, 1 to 4 blocks of 512 samples
evaluated, the whole solve 100 to 150 times faster than the exhaustive
evaluation, with the same ``k`` (``python -m bench.multiuser``).

``dosp-rzf`` (regularised among the users)
------------------------------------------
Users close together cost zero-forcing much of their power (two users 14
wavelengths apart in range from the paper's array: 12 % each). ``dosp-rzf``
replaces ``E(k)`` by ``(G(k) + alpha I)^-1``, the regularisation ``alpha(k)`` as
large as lets every user's power exceed its interference by ``min_sir_db``
(default 20 dB; ``alpha = 0`` is ``dosp-zf``), and splits the power so that
every user receives the same power again (at which split the interference
ratios do not depend on the power). With ``T = W^H H = I - alpha E``, user ``k``
receives ``sum_{j != k} |T_jk|^2 / |T_jj|^2`` times its own power from the
others; ``alpha`` is found by bisection, for every ``k`` at once.

Users that cannot be served
---------------------------
:func:`servable_users` (the DoSP family) drops a user that single-user DoSP
itself reaches with less than ``min_zf_gain`` (default 1e-2) of its MRT power
``||a_k||^2`` at the threshold (inside the LER or in its shadow), then, one at a
time, the last user (in request order) whose zero-forcing gain among the users
still served, with nothing nulled, is below ``min_zf_gain`` (users the array
cannot tell apart). :func:`served_users`, the exact solver's, judges the gain
with the LER's whole dominant subspace nulled (that solver works outside it).
Dropped users get a zero stream and a warning; the others are served as if they
were not there. Earlier users take precedence: of two users at the same spot the
first is served.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from nearfield.basis import LerBasis
from nearfield.solvers.kernels import BOUND_SLACK
from nearfield.solvers.method import Cost, Method
from nearfield.solvers.multiuser_base import (
    MultiPrecoder,
    MultiSolution,
    MultiSolverFunction,
    MultiuserOptions,
    finalize_multiuser,
)
from nearfield.units import linear_to_db

#: The LER target: the certificate adds ``||w|| rho`` to every amplitude, so aim below it.
_RESIDUAL_SLACK = 1.01
_TARGET_MARGIN = 1e-9
#: ``s`` is taken this little below the power limit, so that ``sum ||w_k||^2`` stays <= 1.
_POWER_MARGIN = 1e-12
#: Relative tolerance of the search's comparisons (bounds against values).
_SEARCH_TOLERANCE = 1e-12
#: Regularisation of the gains' Gram inverse (relative to the largest ``||a_k||^2``):
#: users in the span of others get a gain of about this instead of a division by zero.
_GRAM_FLOOR = 1e-13
#: Bisection steps of dosp-rzf's regularisation (in log alpha over 18 decades: 1e-5 decades).
_ALPHA_STEPS = 24
_ALPHA_RANGE = (1e-12, 1e6)
#: Below this fraction of ||a_k||^2 outside the basis, H^H H - c^H c is recomputed exactly.
_CANCELLATION_FLOOR = 1e-4


@dataclass(frozen=True, eq=False)
class _Users:
    """The users' steering vectors and their coordinates in the basis."""

    H: NDArray[np.complex128]  # (N, K)
    c: NDArray[np.complex128]  # (r, K): B^H H
    gram: NDArray[np.complex128]  # (K, K): H^H H
    power_mrt: NDArray[np.float64]  # (K,): ||a_k||^2, MRT's power


def _users(basis: LerBasis, a_users: NDArray[np.complex128]) -> _Users:
    H = np.asarray(a_users, dtype=np.complex128)
    if H.ndim != 2 or H.shape[0] != basis.n_elements or H.shape[1] < 1:
        raise ValueError(f"a_users must have shape (N={basis.n_elements}, K >= 1), got {H.shape}")
    if not np.all(np.isfinite(H)):
        raise ValueError("a_users has non-finite entries")
    c = basis.B_conj.T @ H  # B^H H, without conjugating B or the users' vectors
    gram = np.conj(H.T) @ H
    return _Users(H=H, c=c, gram=gram, power_mrt=np.real(np.diag(gram)).copy())


def _gram_outside(basis: LerBasis, users: _Users) -> NDArray[np.complex128]:
    """Return ``H^H (I - B B^H) H``, its diagonal from the projections themselves if it cancels.

    ``H^H H - c^H c`` loses every digit of ``||a - B c||^2`` for a user inside
    the LER or in its shadow (it can be 1e-22 of ``||a||^2``): such a user's
    warning then quotes the true figure.
    """
    gram = users.gram - np.conj(users.c.T) @ users.c
    flagged = np.flatnonzero(np.real(np.diag(gram)) < _CANCELLATION_FLOOR * users.power_mrt)
    if flagged.size:  # the others' entries with them are exact to ~1e-16: enough to drop them
        perp = users.H[:, flagged] - basis.B @ users.c[:, flagged]
        gram[flagged, flagged] = np.sum(perp.real**2 + perp.imag**2, axis=0)
    return gram


def zero_forcing_gains(gram: NDArray[np.complex128]) -> NDArray[np.float64]:
    """Return ``g_j = 1 / [G^-1]_jj`` for a Gram matrix ``G`` of projected steering vectors.

    ``g_j`` is the squared distance of user ``j``'s vector from the span of the
    others: the power a unit-norm zero-forcing ``w_j`` delivers to it. A
    vanishing floor (1e-13 of the largest diagonal entry) regularises ``G``,
    so a user in the span of the others gets about that instead of a division
    by zero.
    """
    k = gram.shape[0]
    floor = _GRAM_FLOOR * max(float(np.max(np.real(np.diag(gram)))), 1e-300)
    inverse = np.linalg.inv(gram + floor * np.eye(k))
    return 1.0 / np.maximum(np.real(np.diag(inverse)), 1e-300)


def served_users(
    gram_perp: NDArray[np.complex128], power_mrt: NDArray[np.float64], min_zf_gain: float
) -> tuple[NDArray[np.bool_], list[str]]:
    """Return ``(served, warnings)``: which users get a stream, and why the others do not.

    Parameters
    ----------
    gram_perp : ndarray, shape (K, K)
        ``H^H (I - B B^H) H``: the users' Gram matrix outside the LER's dominant subspace.
    power_mrt : ndarray, shape (K,)
        ``||a_k||^2``.
    min_zf_gain : float
        The least zero-forcing gain, relative to ``||a_k||^2``, of a served user.

    Notes
    -----
    Users are dropped one at a time, the last (in request order) of those whose
    gain among the users still served is below ``min_zf_gain``, and the gains
    recomputed: dropping one of two users at the same spot restores the
    other's gain.
    """
    n_users = power_mrt.size
    served = power_mrt > 0
    warnings = [
        f"user {u} is not served: its steering vector is zero (no power reaches it)"
        for u in np.flatnonzero(~served).tolist()
    ]
    for idx, drop, gain in _drop_low_gains(gram_perp, power_mrt, served, min_zf_gain):
        warnings.append(_drop_reason(gram_perp, power_mrt, idx, drop, gain, min_zf_gain))
    if n_users and not served.any():
        warnings.append("no user can be served: every stream is zero")
    return served, warnings


def servable_users(
    basis: LerBasis, users: _Users, t_linear: float, min_zf_gain: float
) -> tuple[NDArray[np.bool_], list[str]]:
    """Return ``(served, warnings)`` for the DoSP family: users that a common ``k`` can serve.

    A user is dropped when single-user DoSP itself (its own decreasing search
    over ``k``) reaches less than ``min_zf_gain`` of its MRT power at this
    threshold (the LER's subspace holds nearly all of its steering vector), or
    when, among the users still served, its zero-forcing gain with nothing
    nulled is below ``min_zf_gain`` (the array cannot tell it from another);
    the last such user in request order first, the gains then recomputed.
    Judged with the whole dominant subspace nulled instead, a user beside the
    LER that DoSP serves at -1 dB (k = 22 of 124) was dropped for a gain of
    -78 dB that no common ``k`` below ``r`` has.
    """
    from nearfield.solvers import dosp  # at call time: the package imports this module

    n_users = users.power_mrt.size
    served = users.power_mrt > 0
    warnings = [
        f"user {u} is not served: its steering vector is zero (no power reaches it)"
        for u in np.flatnonzero(~served).tolist()
    ]
    for u in np.flatnonzero(served).tolist():
        alone = dosp.solve(basis, users.H[:, u], t_linear).weights
        gain = float(abs(np.vdot(alone, users.H[:, u])) ** 2) / users.power_mrt[u]
        if gain < min_zf_gain:
            served[u] = False
            warnings.append(
                f"user {u} is not served (zero stream): DoSP alone reaches only "
                f"{linear_to_db(gain):.1f} dB of its MRT power at this limit: the LER's dominant "
                f"subspace holds nearly all of its steering vector (inside the LER, in its "
                f"shadow or against it)"
            )
    for idx, drop, gain in _drop_low_gains(users.gram, users.power_mrt, served, min_zf_gain):
        closest, correlation = _closest_user(users.gram, idx, drop)
        warnings.append(
            f"user {drop} is not served (zero stream): its zero-forcing gain among the users "
            f"is {linear_to_db(gain):.1f} dB: the array cannot separate it from the other users "
            f"(most of all user {closest}, correlation {correlation:.6f})"
        )
    if n_users and not served.any():
        warnings.append("no user can be served: every stream is zero")
    return served, warnings


def _drop_reason(
    gram_perp: NDArray[np.complex128],
    power_mrt: NDArray[np.float64],
    candidates: NDArray[np.intp],
    user: int,
    gain: float,
    min_zf_gain: float,
) -> str:
    """Return the warning of a user that is not served: in the LER's subspace, or inseparable."""
    outside = max(float(np.real(gram_perp[user, user])), 0.0) / power_mrt[user]
    head = f"user {user} is not served (zero stream): its zero-forcing gain is "
    if outside < min_zf_gain:
        return (
            f"{head}{linear_to_db(gain):.1f} dB: only {linear_to_db(outside):.1f} dB of its "
            f"MRT power lies outside the LER's dominant subspace (the user is inside the LER "
            f"or in its shadow)"
        )
    closest, correlation = _closest_user(gram_perp, candidates, user)
    return (
        f"{head}{linear_to_db(gain):.1f} dB: the array cannot separate it from the other "
        f"users (most of all user {closest}, correlation {correlation:.6f})"
    )


def _drop_low_gains(
    gram: NDArray[np.complex128],
    power_mrt: NDArray[np.float64],
    served: NDArray[np.bool_],
    min_zf_gain: float,
) -> Iterator[tuple[NDArray[np.intp], int, float]]:
    """Drop (in ``served``, in place) users whose zero-forcing gain in ``gram`` is too low.

    One at a time, the last in request order first, the gains recomputed among those
    left; yields ``(users served before, the one dropped, its gain)`` for each.
    """
    while served.any():
        idx = np.flatnonzero(served)
        gains = zero_forcing_gains(gram[np.ix_(idx, idx)]) / power_mrt[idx]
        low = np.flatnonzero(gains < min_zf_gain)
        if not low.size:
            return
        drop = int(idx[low[-1]])
        served[drop] = False
        yield idx, drop, float(gains[low[-1]])


def _closest_user(
    gram: NDArray[np.complex128], candidates: NDArray[np.intp], user: int
) -> tuple[int, float]:
    """Return the user of ``candidates`` most correlated with ``user`` in ``gram``, and how much."""
    others = candidates[candidates != user]
    diag = np.maximum(np.real(np.diag(gram)), 1e-300)
    correlation = np.abs(gram[user, others]) / np.sqrt(diag[user] * diag[others])
    best = int(np.argmax(correlation))
    return int(others[best]), float(correlation[best])


class _Family:
    """Precoders indexed by the truncation ``k = 0..r``, computed from ``k = r`` down on demand.

    For truncation ``k``: the streams are ``sqrt(s) P_k H column_mix[k]`` (one
    column per served user), their LER amplitudes at sample ``q`` are
    ``sqrt(s) row_mix[k] z_q(k)``, ``s <= s_power[k]`` keeps the total power at
    most 1, and ``mix_norm[k] >= ||row_mix[k]||_2``. Rows ``>= filled`` are
    valid; for every ``k < filled``, ``s_power[k] <= s_power_ceiling`` and
    ``||row_mix[k] z||^2 >= leak_floor ||z||^2``.

    The search usually needs only the rows near ``k = r`` (on the paper's LER,
    about 20 of 152): computing the others would cost more than the rest of
    the solve for 16 users.
    """

    def __init__(self, gram_perp: NDArray[np.complex128], c: NDArray[np.complex128]) -> None:
        r, n_users = c.shape
        self.rank = r
        self._c = c
        shape = (r + 1, n_users, n_users)
        self.gram = np.empty(shape, dtype=np.complex128)
        self.gram[r] = gram_perp  # G(r) = H^H (I - B B^H) H; G(k) = G(k + 1) + terms[k]
        self.row_mix = np.empty(shape, dtype=np.complex128)
        self.column_mix = np.empty(shape, dtype=np.complex128)
        self.mix_norm = np.empty(r + 1)
        self.s_power = np.empty(r + 1)
        self.details: dict[str, NDArray[np.float64]] = {}
        self.filled = r + 1
        self.s_power_ceiling = math.inf
        self.leak_floor = 0.0

    def ensure(self, low: int) -> None:
        """Make rows ``>= low`` valid."""
        low = max(int(low), 0)
        top = self.filled
        if low >= top:
            return
        below = min(top, self.rank)  # rows low..below-1 come from G(below) by the terms
        c = self._c[low:below]
        terms = np.conj(c)[:, :, None] * c[:, None, :]  # conj(c_ia) c_ib, rows low..below-1
        self.gram[low:below] = self.gram[below] + np.cumsum(terms[::-1], axis=0)[::-1]
        self._fill(slice(low, top))
        self.filled = low

    def _fill(self, rows: slice) -> None:
        raise NotImplementedError


class _ZeroForcing(_Family):
    """dosp-zf: ``E(k) = G(k)^-1`` for both mixes (unit-gain zero-forcing, every user ``s``)."""

    def __init__(self, gram_perp: NDArray[np.complex128], c: NDArray[np.complex128],
                 gram: NDArray[np.complex128], _options: MultiuserOptions) -> None:  # fmt: skip
        super().__init__(gram_perp, c)
        # k = 0 (nothing nulled) bounds every k: G(k) <= G(0) = H^H H in the Loewner order.
        self.s_power_ceiling = 1.0 / float(np.real(np.trace(np.linalg.inv(gram))))
        self.leak_floor = 1.0 / float(np.linalg.eigvalsh(gram)[-1]) ** 2

    def _fill(self, rows: slice) -> None:
        E = np.linalg.inv(self.gram[rows])
        self.row_mix[rows] = E
        self.column_mix[rows] = E
        # ||E||_2 <= ||E||_inf for a Hermitian E: tight when the users are well apart.
        self.mix_norm[rows] = np.max(np.sum(np.abs(E), axis=2), axis=1)
        self.s_power[rows] = 1.0 / np.real(np.einsum("kjj->k", E))


def _interference_ratio(E: NDArray[np.complex128], alpha: NDArray[np.float64]) -> NDArray:
    """Return ``max_k sum_{j != k} |T_jk|^2 / |T_jj|^2``, ``T = I - alpha E``, per stack entry."""
    diag = 1.0 - alpha[:, None] * np.real(np.einsum("kjj->kj", E))  # T_jj, in (0, 1]
    off = (alpha[:, None, None] * np.abs(E)) ** 2 / (diag**2)[:, :, None]  # row j: stream j
    n = E.shape[1]
    off[:, np.arange(n), np.arange(n)] = 0.0
    return off.sum(axis=1).max(axis=1)


class _Regularised(_Family):
    """dosp-rzf: ``E = (G + alpha I)^-1``, ``alpha(k)`` the largest meeting ``min_sir_db``.

    Every row is computed at once (no ceiling or floor is known for rows not computed).
    """

    def __init__(self, gram_perp: NDArray[np.complex128], c: NDArray[np.complex128],
                 _gram: NDArray[np.complex128], options: MultiuserOptions) -> None:  # fmt: skip
        super().__init__(gram_perp, c)
        self._limit = 10.0 ** (-options.min_sir_db / 10.0)
        self.details["alpha"] = np.zeros(self.rank + 1)
        self.ensure(0)

    def _fill(self, rows: slice) -> None:
        lam, V = np.linalg.eigh(self.gram[rows])
        lam = np.maximum(lam, 0.0)
        Vh = np.conj(np.swapaxes(V, 1, 2))

        def inverse(alpha: NDArray[np.float64]) -> NDArray[np.complex128]:
            return (V / (lam + alpha[:, None])[:, None, :]) @ Vh

        def meets(alpha: NDArray[np.float64]) -> NDArray[np.bool_]:
            return _interference_ratio(inverse(alpha), alpha) <= self._limit

        scale = np.maximum(lam[:, -1], 1e-300)
        lo = np.log(_ALPHA_RANGE[0] * scale)
        hi = np.log(_ALPHA_RANGE[1] * scale)
        # alpha = 0 always meets the limit (no interference); keep the largest alpha that does.
        ok_hi = meets(np.exp(hi))
        for _ in range(_ALPHA_STEPS):
            mid = 0.5 * (lo + hi)
            ok = meets(np.exp(mid))
            lo = np.where(ok, mid, lo)
            hi = np.where(ok, hi, mid)
        alpha = np.where(ok_hi, np.exp(hi), np.exp(lo))
        alpha = np.where(meets(alpha), alpha, 0.0)  # (only if the ratio were not monotone)
        E = inverse(alpha)
        t_diag = 1.0 - alpha[:, None] * np.real(np.einsum("kjj->kj", E))  # T_jj
        # ||W_j||^2 = (E G E)_jj = sum_i |V_ji|^2 lam_i / (lam_i + alpha)^2.
        norm2 = np.einsum("kji,ki->kj", np.abs(V) ** 2, lam / (lam + alpha[:, None]) ** 2)
        gain = t_diag**2 / norm2  # stream j's power at user j per unit of its power
        unit = 1.0 / t_diag  # w_j = sqrt(s) W_j / T_jj: every user receives s
        self.column_mix[rows] = E * unit[:, None, :]
        self.row_mix[rows] = E * unit[:, :, None]
        self.mix_norm[rows] = np.max(unit, axis=1) / (lam[:, 0] + alpha)
        self.s_power[rows] = 1.0 / np.sum(1.0 / gain, axis=1)
        self.details["alpha"][rows] = alpha


#: Rows of a family computed when the search first needs rows below those it has
#: (doubled at each extension).
_WINDOW = 24


def best_common_k(
    basis: LerBasis, c: NDArray[np.complex128], family: _Family, t_target: float
) -> tuple[int, float, int]:
    """Return ``(k, s, blocks evaluated)``: the ``k`` maximising ``s(k)`` and that ``s``.

    ``s(k) = min(s_power[k], t_target / leak(k))`` with ``leak(k) = max_q
    ||row_mix[k] z_q(k)||^2`` and ``z_q(k) = sum_{i >= k} conj(c_i) S[i, q]``
    (the arrays of ``family``).

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    c : ndarray, shape (r, K)
        ``B^H H`` of the served users.
    family : _Family
        The precoders by ``k``, computed as the search needs them.
    t_target : float
        The summed LER power allowed, linear.

    Notes
    -----
    As DoSP's search does (:func:`nearfield.solvers.dosp.decreasing_search`),
    it keeps for every block ``g`` of samples the exact ``z_q`` where it was
    last evaluated (``k_g``) and ``M_g = max_{q in g} ||z_q(k_g)||``. For every
    ``k`` the triangle inequality bounds

    ``max_{q in g} ||row_mix[k] z_q(k)|| <= mix_norm[k] (M_g + ||T_g(k)||)``,
    ``T_g(k)_j = sum_{i between k and k_g} |c_ij| max_{q in g} |S[i, q]|``,

    an upper bound of ``leak(k)``, hence a lower bound ``lb(k)`` of ``s(k)``
    (achievable). Every exactly evaluated block adds its worst sample as a
    *witness*, whose exact ``leak`` gives an upper bound ``ub(k)`` (below the
    rows of ``family`` computed so far, from ``leak_floor`` and
    ``s_power_ceiling``). A ``k`` is settled when ``ub(k)`` cannot beat the
    best value found or ``lb(k) = ub(k)``. While some ``k`` is not, the search
    evaluates one exactly: the blocks whose bound matters, by decreasing bound,
    until the rest cannot change ``s(k)``. Which ``k``: first the highest
    unsettled one (just below the ``k`` the bounds prove feasible from ``k =
    r``: where the LER starts to bind, usually; on the paper's LER, 2 to 4
    blocks at one or two ``k`` in all), then the one with the largest
    ``ub(k)`` (with a loose threshold the best ``k`` can be far below, even
    0, and ``s`` can grow slowly all the way down: going down one ``k`` at a
    time evaluated 1,431 blocks there, against 50). The order only changes
    the work: the result is the best ``k`` over all ``k = 0..r`` (to the
    bounds' relative slack of 1e-12), as the evaluation of every ``k`` on
    every sample would find.
    """
    r, n_users = c.shape
    blocks = basis.S_blocks  # (G, r, width)
    n_blocks = blocks.shape[0]
    c_conj = np.conj(c)
    c_abs = np.abs(c) * BOUND_SLACK
    # tail[k, j, g] = sum_{i >= k} |c_ij| max_{q in g} |S[i, q]|, rows filled with the family's.
    tail = np.empty((r + 1, n_users, n_blocks))
    tail[r] = 0.0
    tail_filled = r

    def fill_tail(low: int) -> None:
        nonlocal tail_filled
        if low < tail_filled:
            terms = c_abs[low:tail_filled, :, None] * basis.block_row_max[low:tail_filled, None, :]
            tail[low:tail_filled] = tail[tail_filled] + np.cumsum(terms[::-1], axis=0)[::-1]
            tail_filled = low

    block_index = np.arange(n_blocks)
    evaluated_at = np.full(n_blocks, r)
    z_max = np.zeros(n_blocks)
    amplitudes: list[NDArray[np.complex128] | None] = [None] * n_blocks  # None: z(r) = 0
    witnesses: list[NDArray[np.complex128]] = []  # z(k) of each witness sample, (r + 1, K)
    leak_low = np.zeros(r + 1)  # exact on the family's rows, a lower bound below them
    settled = np.zeros(r + 1, dtype=bool)
    settled[r] = True  # z(r) = 0: s(r) = s_power[r]
    window = _WINDOW

    def extend(low: int) -> None:
        old = family.filled
        family.ensure(low)
        fill_tail(family.filled)
        new = slice(family.filled, old)
        leak_low[new] = 0.0
        for z in witnesses:
            mixed = np.matmul(family.row_mix[new], z[new, :, None])[:, :, 0]
            np.maximum(leak_low[new], np.sum(mixed.real**2 + mixed.imag**2, axis=1),
                       out=leak_low[new])  # fmt: skip

    def add_witness(column: NDArray[np.complex128]) -> None:
        z = np.zeros((r + 1, n_users), dtype=np.complex128)
        z[:r] = np.cumsum((c_conj * column[:, None])[::-1], axis=0)[::-1]
        witnesses.append(z)
        low = family.filled
        mixed = np.matmul(family.row_mix[low:], z[low:, :, None])[:, :, 0]
        np.maximum(leak_low[low:], np.sum(mixed.real**2 + mixed.imag**2, axis=1),
                   out=leak_low[low:])  # fmt: skip
        np.maximum(leak_low[:low], family.leak_floor * np.sum(z[:low].real ** 2
                   + z[:low].imag ** 2, axis=1), out=leak_low[:low])  # fmt: skip

    extend(r - window)
    best_k, best_s = r, float(family.s_power[r])
    evaluations, first = 0, True
    with np.errstate(divide="ignore"):
        while True:
            low = family.filled
            delta = np.abs(tail[low:] - tail[evaluated_at, :, block_index].T[None])
            bound = family.mix_norm[low:, None] * (
                z_max[None, :] + np.sqrt(np.sum(delta**2, axis=1))
            )  # (rows, G): amplitude bounds of every block at every k >= low
            s_power = family.s_power[low:]
            s_low = np.minimum(s_power, t_target / np.max(bound, axis=1) ** 2)
            s_high = np.minimum(s_power, t_target / leak_low[low:])
            i = int(np.argmax(s_low))
            if s_low[i] > best_s:
                best_k, best_s = low + i, float(s_low[i])
            settled[low:] |= (s_high <= best_s * (1.0 + _SEARCH_TOLERANCE)) | (
                s_low >= s_high * (1.0 - _SEARCH_TOLERANCE)
            )
            unsettled = low + np.flatnonzero(~settled[low:])
            if not unsettled.size:
                # The family's rows are settled: are those below them?
                s_high_below = np.minimum(family.s_power_ceiling, t_target / leak_low[:low])
                below = np.flatnonzero(s_high_below > best_s * (1.0 + _SEARCH_TOLERANCE))
                if not below.size:
                    break
                window *= 2
                extend(int(below[-1]) + 1 - window)
                continue
            if first:  # from the top: where the LER starts to bind, usually
                step = int(unsettled[-1])
            else:  # the most promising k: the largest upper bound of s
                step = int(unsettled[int(np.argmax(s_high[unsettled - low]))])
                if step < low:
                    extend(step)
                    continue
            first = False
            row = step - low
            full = t_target / family.s_power[step]  # leak up to this: s(step) = s_power[step]
            prune = t_target / best_s  # leak at or above this: s(step) <= best
            found = 0.0
            for g in np.argsort(-bound[row]).tolist():
                if bound[row, g] ** 2 <= max(found, full):
                    break
                at = int(evaluated_at[g])
                z = amplitudes[g]
                if z is None or at != step:  # bring the amplitudes from k_g to step, exactly
                    rows = slice(min(step, at), max(step, at))
                    update = c_conj[rows].T @ blocks[g, rows]  # (K, width)
                    if z is None:
                        z = update  # from k_g = r, where z = 0 (step < r)
                    elif step < at:
                        z = z + update
                    else:
                        z = z - update
                    amplitudes[g] = z
                    evaluated_at[g] = step
                    z_max[g] = math.sqrt(float(np.max(np.sum(z.real**2 + z.imag**2, axis=0))))
                mixed = family.row_mix[step] @ z
                leak = np.sum(mixed.real**2 + mixed.imag**2, axis=0)
                worst = int(np.argmax(leak))
                found = max(found, float(leak[worst]))
                add_witness(blocks[g, :, worst])
                evaluations += 1
                if found >= prune:
                    break
            if found < prune:
                s_step = float(family.s_power[step]) if found <= full else t_target / found
                if s_step > best_s:
                    best_k, best_s = step, s_step
            settled[step] = True
    return best_k, best_s, evaluations


def _target(basis: LerBasis, t_linear: float) -> float:
    """Return the summed LER power to aim at, so that the certificate needs no scaling."""
    root = math.sqrt(t_linear) * (1.0 - _TARGET_MARGIN)
    limit = root - _RESIDUAL_SLACK * basis.residual
    if limit < 0.5 * root:  # a poor basis: aim at t, let the certificate scale
        limit = root
    return limit * limit


def _check_threshold(t_linear: float) -> None:
    if not (math.isfinite(t_linear) and 0.0 < t_linear <= 1.0):
        raise ValueError(f"t_linear must be in (0, 1], got {t_linear!r}")


def _solve_dosp_family(
    basis: LerBasis,
    a_users: NDArray[np.complex128],
    t_linear: float,
    options: MultiuserOptions,
    family_of: Callable[..., _Family],
) -> MultiSolution:
    """Return the dosp-zf / dosp-rzf solution with the precoders of ``family_of``."""
    _check_threshold(t_linear)
    users = _users(basis, a_users)
    r = basis.rank
    n_users = users.H.shape[1]
    gram_perp = _gram_outside(basis, users)
    served, warnings = servable_users(basis, users, t_linear, options.min_zf_gain)
    idx = np.flatnonzero(served)
    weights = np.zeros((n_users, basis.n_elements), dtype=np.complex128)
    details: dict[str, float | int | str] = {"k_init": r, "served_users": int(idx.size)}
    if not idx.size:
        return MultiSolution(weights, tuple(served.tolist()), None, 0, details, tuple(warnings))
    if idx.size == n_users:  # every user served (the usual case): no copies
        c, H, gram_perp_s, gram_s = users.c, users.H, gram_perp, users.gram
    else:
        c, H = users.c[:, idx], users.H[:, idx]
        gram_perp_s, gram_s = gram_perp[np.ix_(idx, idx)], users.gram[np.ix_(idx, idx)]
    family = family_of(gram_perp_s, c, gram_s, options)
    k, s, evaluations = best_common_k(basis, c, family, _target(basis, t_linear))
    s *= 1.0 - _POWER_MARGIN
    # Rows w_j^T of sqrt(s) P_k H M = sqrt(s) (H M - B_k (c_k M)), M = column_mix[k],
    # formed as rows directly (H.T and B_k.T are C-ordered views: no transposed copies).
    mix = family.column_mix[k] * math.sqrt(s)
    rows = mix.T @ H.T - (c[:k] @ mix).T @ basis.B[:, :k].T
    if idx.size == n_users:
        weights = rows
    else:
        weights[idx] = rows
    details |= {
        "blocks_evaluated": evaluations,
        "family_rows": r + 1 - family.filled,
        "limited_by": "transmit_power" if s >= family.s_power[k] * (1 - 1e-9) else "ler",
    }
    for name, values in family.details.items():
        details[name] = float(values[k])
    return MultiSolution(
        weights=weights,
        served=tuple(served.tolist()),
        k=k,
        orthogonal_rows=k,
        details=details,
        warnings=tuple(warnings),
    )


def solve_dosp_zf(
    basis: LerBasis,
    a_users: NDArray[np.complex128],
    t_linear: float,
    options: MultiuserOptions | None = None,
) -> MultiSolution:
    """Return dosp-zf's streams: zero-forcing among the users in the complement of ``B_k``.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    a_users : ndarray, shape (N, K), complex128
        The users' steering vectors, one per column (any norms).
    t_linear : float
        Threshold ``t`` on the summed LER power ``sum_k |w_k^H a_q|^2``, linear, in (0, 1].
    options : MultiuserOptions, optional
        ``min_zf_gain`` (which users are served).

    Returns
    -------
    MultiSolution
        ``k`` the common truncation (best over all ``k``), every served user
        with the same power, no interference (to rounding). ``details``:
        ``k_init`` (the rank), ``served_users``, ``blocks_evaluated`` (blocks of
        512 samples the search evaluated exactly), ``limited_by``
        (``transmit_power`` or ``ler``).
    """
    return _solve_dosp_family(basis, a_users, t_linear, options or MultiuserOptions(), _ZeroForcing)


def solve_dosp_rzf(
    basis: LerBasis,
    a_users: NDArray[np.complex128],
    t_linear: float,
    options: MultiuserOptions | None = None,
) -> MultiSolution:
    """Return dosp-rzf's streams: regularised zero-forcing in the complement of ``B_k``.

    As :func:`solve_dosp_zf`, with the interference allowed up to
    ``options.min_sir_db`` below each user's power (default 20 dB) in exchange
    for more power when users are close together. ``details`` adds ``alpha``,
    the regularisation at the chosen ``k`` (0: plain zero-forcing).
    """
    return _solve_dosp_family(basis, a_users, t_linear, options or MultiuserOptions(), _Regularised)


def _pass_units(n: int, r: int, m: int) -> float:
    # Each user's columns against the LER's whole subspace (the search over the common k).
    return r * m


ZERO_FORCING = Method(
    name="dosp-zf",
    summary="zero-forcing among the users in the complement of the LER's dominant subspace, "
    "interference cancelled, the power split max-min",
    solve=solve_dosp_zf,
    cost=Cost(_pass_units, paper_seconds=0.45e-3, floor_seconds=0.1e-3),
    multiuser=True,
)

REGULARISED = Method(
    name="dosp-rzf",
    summary="regularised zero-forcing in the complement of the LER's dominant subspace, the "
    "interference allowed down to min_sir_db below each user's power",
    solve=solve_dosp_rzf,
    cost=Cost(_pass_units, paper_seconds=1.3e-3, floor_seconds=0.3e-3),
    multiuser=True,
)

#: The multi-user methods by name, in the API's order.
MULTIUSER_METHODS: MappingProxyType[str, Method] = MappingProxyType(
    {m.name: m for m in (ZERO_FORCING, REGULARISED)}
)
MULTIUSER_SOLVERS: MappingProxyType[str, MultiSolverFunction] = MappingProxyType(
    {name: m.solve for name, m in MULTIUSER_METHODS.items()}
)


def solve_multiuser(
    method: str,
    basis: LerBasis,
    a_users: NDArray[np.complex128],
    t_linear: float,
    options: MultiuserOptions | None = None,
) -> MultiPrecoder:
    """Return the certified streams of ``method`` for the users ``a_users`` (one per column).

    Every result passes :func:`nearfield.solvers.multiuser_base.finalize_multiuser`.

    Raises
    ------
    KeyError
        If ``method`` is not a registered multi-user solver.
    """
    try:
        solver = MULTIUSER_SOLVERS[method]
    except KeyError:
        known = ", ".join(sorted(MULTIUSER_SOLVERS))
        raise KeyError(f"unknown multi-user method {method!r}; expected one of {known}") from None
    solution = solver(basis, a_users, basis.node_threshold(t_linear), options or MultiuserOptions())
    return finalize_multiuser(basis, np.asarray(a_users), solution, t_linear, method)
