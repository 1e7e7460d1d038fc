"""Compiled inner loops of DoSP's search and of the exposure certificate (numba).

Both walk the basis' blocks of samples (``LerBasis.S_blocks``, ``(G, r, W)``)
in *fine blocks* of :data:`nearfield.basis.FINE_BLOCK` columns, with the
per-fine-block row maxima ``LerBasis.fine_row_max`` (``(r, G P)``, ``P`` fine
blocks per block, fine block ``b`` being columns ``(b % P) f .. (b % P + 1) f``
of block ``b // P``). Written as compiled loops rather than numpy calls (BLAS
only for a fine block's exact evaluation, see below): the
search makes a few hundred small decisions per user, each a numpy call's
overhead if written in numpy, and fine blocks (a tighter bound, less of ``S``
read) only pay off without a call's overhead per block (docs/performance.md
has the figures).

The exact evaluation of a fine block (``amp += S[lo:hi, b]^T c[lo:hi]``) is
one BLAS ``zgemv`` on the block's rows in place (leading dimension the
block's width, no copy), called through SciPy's ``cython_blas`` as an
external symbol (so the kernels stay cacheable): BLAS is about three times
as fast per complex multiply-add as the compiled loop, whose complex
arithmetic the compiler does not vectorise. The coefficients must be
contiguous (``incx = 1``): the callers pass the products they just computed.

The kernels release the GIL (``nogil``) and are compiled on first use and
cached on disk (``cache=True``; ``NUMBA_CACHE_DIR`` moves the cache);
:func:`warm_up` compiles them for a basis' array types ahead of a request.
"""

from __future__ import annotations

import math

import llvmlite.binding as llvm
import numpy as np
from numba import njit, types
from numba.extending import get_cython_function_address
from numpy.typing import NDArray

#: Bounds are inflated by this much so that their own rounding never makes them unsafe.
BOUND_SLACK = 1.0 + 1e-12
#: Rows of a fine block the certificate adds before it checks whether the block can be dropped.
_CERTIFICATE_ROWS = 16
#: float64's unit roundoff.
UNIT_64 = 2.0**-53

# SciPy's Fortran-convention zgemv (all arguments by address, 32-bit integers), registered
# under a name of ours: the kernels refer to it by that name, so numba can cache them.
_ZGEMV = "nearfield_kernels_zgemv"
llvm.add_symbol(_ZGEMV, get_cython_function_address("scipy.linalg.cython_blas", "zgemv"))
_zgemv = types.ExternalFunction(_ZGEMV, types.void(*([types.voidptr] * 11)))
_NO_TRANSPOSE = ord("N")
#: Rows per zgemv call: 128 x 16 = 2048 entries stays below OpenBLAS's threading threshold
#: (1024 x GEMM_MULTITHREAD_THRESHOLD = 4096 entries): with two BLAS threads, calls on a
#: whole fine block were threaded, and the thread start-up cost far more than the product.
_BLAS_ROWS = 16


@njit(cache=True, nogil=True)
def _fine_layout(
    blocks: NDArray[np.complex128], fine_row_max: NDArray[np.float64]
) -> tuple[int, int]:
    """Return ``(P, f)``: fine blocks per block and their width, as the basis laid them out."""
    per = fine_row_max.shape[1] // blocks.shape[0]
    return per, -(-blocks.shape[2] // per)


@njit(cache=True, nogil=True)
def _fine_block(b: int, per: int, fine: int, width: int) -> tuple[int, int, int]:
    """Return ``(block, first column, end column)`` of fine block ``b``."""
    start = (b % per) * fine
    return b // per, start, min(start + fine, width)


@njit(cache=True, nogil=True)
def _gemv_scalars() -> tuple[NDArray[np.int32], NDArray[np.complex128], NDArray[np.uint8]]:
    """Return the by-address scalars of :func:`_accumulate`'s zgemv: ``(ints, ones, "N")``.

    ``ints`` holds ``m, n, lda, 1`` (the first three set per call); ``ones`` is
    ``alpha = beta = 1``.
    """
    ints = np.ones(4, dtype=np.int32)
    ones = np.ones(1, dtype=np.complex128)
    trans = np.full(1, _NO_TRANSPOSE, dtype=np.uint8)
    return ints, ones, trans


@njit(cache=True, nogil=True)
def _accumulate(
    amp: NDArray[np.complex128],
    coefficients: NDArray[np.complex128],
    block: NDArray[np.complex128],
    lo: int,
    hi: int,
    start: int,
    stop: int,
    scalars: tuple[NDArray[np.int32], NDArray[np.complex128], NDArray[np.uint8]],
) -> float:
    """Add ``sum_{lo <= j < hi} coefficients[j] block[j, start:stop]`` to ``amp``.

    ``block`` is C-ordered ``(r, W)``: read as a Fortran ``(W, r)`` matrix, its
    rows ``start:stop`` and columns ``lo:hi`` are the operand of ``zgemv("N")``
    with leading dimension ``W``, :data:`_BLAS_ROWS` columns a call (each call
    on one thread, whatever the BLAS threads). Returns ``max |amp|`` after the
    addition.
    """
    ints, ones, trans = scalars
    ints[0] = stop - start
    ints[2] = block.shape[1]
    for first in range(lo, hi, _BLAS_ROWS):
        ints[1] = min(_BLAS_ROWS, hi - first)
        _zgemv(
            trans.ctypes, ints[0:].ctypes, ints[1:].ctypes, ones.ctypes,
            block[first:, start:].ctypes, ints[2:].ctypes, coefficients[first:].ctypes,
            ints[3:].ctypes, ones.ctypes, amp.ctypes, ints[3:].ctypes,
        )  # fmt: skip
    peak = 0.0
    for q in range(stop - start):
        peak = max(peak, amp[q].real * amp[q].real + amp[q].imag * amp[q].imag)
    return math.sqrt(peak)


@njit(cache=True, nogil=True)
def _raise_bounds(
    bound: NDArray[np.float64], weight: float, row_max: NDArray[np.float64], level: float
) -> bool:
    """Add ``weight * row_max`` to ``bound``; return whether some bound exceeds ``level``.

    The answer is an integer OR over the blocks, which the compiler vectorises
    (a floating-point maximum it would not, without reordering licence).
    """
    over = 0
    for b in range(bound.size):
        bound[b] += weight * row_max[b]
        over |= bound[b] > level
    return over != 0


@njit(cache=True, nogil=True)
def tail_powers(c: NDArray[np.complex128]) -> NDArray[np.float64]:
    """Return ``tail[k] = sum_{j >= k} |c_j|^2`` (``k = 0..r-1``), summed from the end.

    numpy's ``cumsum(|c|^2 reversed)`` reversed, bit for bit (the same sequential
    sums), in one pass instead of five array operations.
    """
    out = np.empty(c.size)
    total = 0.0
    for j in range(c.size - 1, -1, -1):
        total += c[j].real * c[j].real + c[j].imag * c[j].imag
        out[j] = total
    return out


@njit(cache=True, nogil=True)
def decreasing_search(
    c_conj: NDArray[np.complex128],
    limit: NDArray[np.float64],
    limit_high: NDArray[np.float64],
    blocks: NDArray[np.complex128],
    fine_row_max: NDArray[np.float64],
) -> tuple[int, bool]:
    """Return ``(k_opt, certain)`` of DoSP's decreasing search from ``k = r``.

    Step ``k`` is feasible when ``max_q |amp_k[q]| <= limit[k]``, with
    ``amp_k = sum_{j >= k} conj(c_j) S[j, :]``; ``k_opt`` is the last feasible
    step going down (0 if all are). Per fine block ``b`` the bound
    ``M_b + sum_{k <= j < k_b} |c_j| max_{q in b} |S[j, q]|`` (``M_b`` the exact
    maximum where ``b`` was last evaluated, at ``k_b``) is kept up to date step
    by step; a fine block is evaluated exactly (rows ``k..k_b``, added to its
    amplitudes) only when its bound exceeds the limit, and a step is
    infeasible only from an exact evaluation: ``k_opt`` is the step-by-step
    search's.

    ``limit_high >= limit`` is a second, optimistic limit (the same array when
    ``limit`` is exact): ``certain`` is False when the exact maximum that
    stopped the search lies between the two, i.e. when the limits' own
    uncertainty could decide the step.
    """
    k, certain, _, _, _ = _searched(c_conj, limit, limit_high, blocks, fine_row_max)
    return k, certain


@njit(cache=True, nogil=True)
def search_with_peak(
    c_conj: NDArray[np.complex128],
    limit: NDArray[np.float64],
    limit_high: NDArray[np.float64],
    blocks: NDArray[np.complex128],
    fine_row_max: NDArray[np.float64],
) -> tuple[int, bool, float]:
    """Return :func:`decreasing_search`'s ``(k_opt, certain)`` and ``max_q |amp_(k_opt)[q]|``.

    The maximum is :func:`tail_max`'s of ``c_conj`` at ``h = k_opt`` (to rounding),
    found from where the search stopped (:func:`_resumed_max`), for the certificate
    of the weights; -1.0 when ``certain`` is False (the caller then solves again).
    """
    k, certain, bound, evaluated_at, amplitudes = _searched(
        c_conj, limit, limit_high, blocks, fine_row_max
    )
    if not certain:
        return k, certain, -1.0
    peak = _resumed_max(c_conj, k, blocks, fine_row_max, bound, evaluated_at, amplitudes)
    return k, certain, peak


@njit(cache=True, nogil=True)
def search_user(
    c_conj: NDArray[np.complex128],
    tail: NDArray[np.float64],
    p_perp: float,
    t_linear: float,
    uncertainty: float,
    blocks: NDArray[np.complex128],
    fine_row_max: NDArray[np.float64],
) -> tuple[int, bool, float]:
    """Return :func:`search_with_peak`'s ``(k_opt, certain, maximum)`` for one user's powers.

    ``P_us(k) = p_perp + tail[k]`` (``p_perp`` at ``k = r``; ``tail`` as
    :func:`tail_powers` gives it), with ``p_perp`` known to ``+- uncertainty``:
    the limits ``sqrt(t P_us(k))``, or with an uncertainty the pessimistic
    ``sqrt(t (P_us(k) - min(uncertainty, p_perp)))`` and the optimistic
    ``sqrt(t max(P_us(k) + uncertainty, 0))``, are made here, with the very
    operations numpy made them with (the same bits), in the call that searches.
    """
    r = tail.size
    limit = np.empty(r + 1)
    high = np.empty(r + 1) if uncertainty else limit
    lowered = min(uncertainty, p_perp)
    for j in range(r + 1):
        power = p_perp + tail[j] if j < r else p_perp
        if uncertainty:
            limit[j] = math.sqrt(t_linear * (power - lowered))
            high[j] = math.sqrt(t_linear * max(power + uncertainty, 0.0))
        else:
            limit[j] = math.sqrt(t_linear * power)
    return search_with_peak(c_conj, limit, high, blocks, fine_row_max)


@njit(cache=True, nogil=True)
def search_many(
    c_conj_rows: NDArray[np.complex128],
    user_power_by_k: NDArray[np.float64],
    t_linear: float,
    active: NDArray[np.bool_],
    blocks: NDArray[np.complex128],
    fine_row_max: NDArray[np.float64],
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Return :func:`search_with_peak`'s ``k_opt`` and maximum for many users, in one call.

    ``c_conj_rows`` is ``(U, r)``, C-ordered (row ``u``: ``conj(B^H a_u)``);
    ``user_power_by_k`` is ``(r + 1, U)`` (column ``u``: ``P_us(k)``, known
    exactly: the limits are ``sqrt(t P_us(k))``, so every search is certain).
    Users not ``active`` get ``k = 0`` and a maximum of NaN. The same search as
    one call per user (the same limits to the bit, the same kernel), without a
    Python call per user, and without the GIL for the whole batch.
    """
    n_users = c_conj_rows.shape[0]
    k_out = np.zeros(n_users, dtype=np.int64)
    peaks = np.full(n_users, np.nan)
    limit = np.empty(user_power_by_k.shape[0])
    for u in range(n_users):
        if not active[u]:
            continue
        for j in range(limit.size):
            limit[j] = math.sqrt(t_linear * user_power_by_k[j, u])
        k_out[u], _, peaks[u] = search_with_peak(c_conj_rows[u], limit, limit, blocks, fine_row_max)
    return k_out, peaks


@njit(cache=True, nogil=True)
def _searched(
    c_conj: NDArray[np.complex128],
    limit: NDArray[np.float64],
    limit_high: NDArray[np.float64],
    blocks: NDArray[np.complex128],
    fine_row_max: NDArray[np.float64],
) -> tuple[int, bool, NDArray[np.float64], NDArray[np.int64], NDArray[np.complex128]]:
    """Run :func:`decreasing_search`; return ``(k_opt, certain)`` and its state where it stopped.

    The state: each fine block's bound, the step it was last evaluated at (``r``:
    never) and its amplitudes summed since.
    """
    n_blocks, r, width = blocks.shape
    n_fine = fine_row_max.shape[1]
    per, fine = _fine_layout(blocks, fine_row_max) if r and n_blocks else (1, 0)
    bound = np.zeros(n_fine)
    evaluated_at = np.full(n_fine, r, dtype=np.int64)  # r: never evaluated
    amplitudes = np.empty((n_fine, fine), dtype=np.complex128)
    if r == 0 or n_blocks == 0:
        return 0, True, bound, evaluated_at, amplitudes
    if c_conj.strides[0] != c_conj.itemsize:
        raise ValueError("c_conj must be contiguous (BLAS reads it with unit stride)")
    scalars = _gemv_scalars()
    for k in range(r - 1, -1, -1):
        lim = limit[k]
        if not _raise_bounds(bound, abs(c_conj[k]), fine_row_max[k], lim / BOUND_SLACK):
            continue  # every fine block's bound proves step k feasible
        for b in range(n_fine):
            if bound[b] * BOUND_SLACK <= lim:
                continue
            g, start, stop = _fine_block(b, per, fine, width)
            if evaluated_at[b] == r:
                amplitudes[b, :] = 0.0
            peak = _accumulate(
                amplitudes[b], c_conj, blocks[g], k, evaluated_at[b], start, stop, scalars
            )
            evaluated_at[b] = k
            if peak > lim:
                return k + 1, peak > limit_high[k], bound, evaluated_at, amplitudes
            bound[b] = peak
    return 0, True, bound, evaluated_at, amplitudes


@njit(cache=True, nogil=True)
def tail_max(
    x_conj: NDArray[np.complex128],
    h: int,
    blocks: NDArray[np.complex128],
    fine_row_max: NDArray[np.float64],
) -> float:
    """Return ``max_q |x[h:]^H S[h:, q]|`` over every column of ``S`` (``x_conj = conj(x)``).

    Branch and bound over fine blocks: each one's triangle-inequality bound
    ``sum_{j >= h} |x_j| max_{q in b} |S[j, q]|`` is computed, and fine blocks
    are evaluated in decreasing order of it until no remaining bound exceeds
    the maximum found. A block is evaluated :data:`_CERTIFICATE_ROWS` rows at a
    time and dropped as soon as the maximum of its partial sums plus the
    triangle bound of its remaining rows cannot exceed that maximum: after the
    first block, most are dropped after a few rows (the first rows weigh most,
    ``S[j, :] = sigma_j v_j^H``). The maximum is exact (to rounding).
    """
    n_blocks, r, width = blocks.shape
    n_fine = fine_row_max.shape[1]
    if h >= r or n_blocks == 0:
        return 0.0
    if x_conj.strides[0] != x_conj.itemsize:
        raise ValueError("x_conj must be contiguous (BLAS reads it with unit stride)")
    per, fine = _fine_layout(blocks, fine_row_max)
    upper = np.zeros(n_fine)
    for j in range(h, r):
        weight = abs(x_conj[j])
        row_max = fine_row_max[j]
        for b in range(n_fine):
            upper[b] += weight * row_max[b]
    best = 0.0
    amp = np.empty(fine, dtype=np.complex128)
    rest = np.empty(r + 1)  # the scratch of _block_peak
    scalars = _gemv_scalars()
    for _ in range(n_fine):
        b = np.argmax(upper)  # a few are evaluated: selecting beats sorting them all
        if upper[b] * BOUND_SLACK <= best:
            break
        upper[b] = -1.0
        g, start, stop = _fine_block(b, per, fine, width)
        best = _block_peak(x_conj, h, blocks[g], fine_row_max, b, start, stop, best, amp, rest,
                           scalars)  # fmt: skip
    return best


@njit(cache=True, nogil=True)
def _block_peak(
    x_conj: NDArray[np.complex128],
    h: int,
    block: NDArray[np.complex128],
    fine_row_max: NDArray[np.float64],
    b: int,
    start: int,
    stop: int,
    best: float,
    amp: NDArray[np.complex128],
    rest: NDArray[np.float64],
    scalars: tuple[NDArray[np.int32], NDArray[np.complex128], NDArray[np.uint8]],
) -> float:
    """Return ``max(best, max |x[h:]^H S[h:, q]|)`` over fine block ``b`` (columns ``start:stop``).

    Summed :data:`_CERTIFICATE_ROWS` rows at a time into ``amp``, and dropped (``best``
    returned) as soon as its partial maximum plus the triangle bound of its remaining
    rows (``rest``, scratch of ``r + 1``) cannot exceed ``best``.
    """
    r = x_conj.size
    rest[r] = 0.0
    for j in range(r - 1, h - 1, -1):
        rest[j] = rest[j + 1] + abs(x_conj[j]) * fine_row_max[j, b]
    amp[:] = 0.0
    peak = 0.0
    lo = h
    while lo < r:
        hi = min(lo + _CERTIFICATE_ROWS, r)
        peak = _accumulate(amp, x_conj, block, lo, hi, start, stop, scalars)
        lo = hi
        if (peak + rest[hi]) * BOUND_SLACK <= best:
            return best  # this block cannot hold the maximum
    return max(best, peak)


@njit(cache=True, nogil=True)
def _resumed_max(
    c_conj: NDArray[np.complex128],
    h: int,
    blocks: NDArray[np.complex128],
    fine_row_max: NDArray[np.float64],
    bound: NDArray[np.float64],
    evaluated_at: NDArray[np.int64],
    amplitudes: NDArray[np.complex128],
) -> float:
    """Return :func:`tail_max` of ``c_conj`` at ``h`` from the search's state (``k_opt = h``).

    The search stopped at step ``f = h - 1`` (or ran through, ``h = 0``), so a fine
    block's amplitudes are summed from row ``evaluated_at[b]``: ``f`` for those it
    evaluated in that step (row ``f`` is taken off again, one row), ``h`` or above
    for the others (the rows down to ``h`` are added), none for blocks it never
    evaluated (summed as :func:`tail_max` does). The bounds it kept are valid at
    ``h`` once row ``f``'s share is taken off them (a block evaluated at ``f``:
    added, as its bound is then its maximum at ``f``); the branch and bound then
    runs on those (docs/performance.md has its cost against :func:`tail_max`'s).
    The state is used up (amplitudes and bounds change).
    """
    n_blocks, r, width = blocks.shape
    n_fine = fine_row_max.shape[1]
    if h >= r or n_blocks == 0:
        return 0.0
    per, fine = _fine_layout(blocks, fine_row_max)
    failed = h - 1
    upper = bound
    undo = np.zeros(r, dtype=np.complex128)
    if failed >= 0:
        weight = abs(c_conj[failed])
        row = fine_row_max[failed]
        undo[failed] = -c_conj[failed]
        for b in range(n_fine):
            if evaluated_at[b] == failed:
                upper[b] += weight * row[b]
            else:
                # A sum less its last term: the subtraction's rounding is relative to the sum,
                # not to the difference, hence the absolute term (4 u of the sum).
                total = upper[b]
                upper[b] = (total - weight * row[b]) * BOUND_SLACK + 4.0 * UNIT_64 * total
    best = 0.0
    amp = np.empty(fine, dtype=np.complex128)
    rest = np.empty(r + 1)  # the scratch of _block_peak, for blocks never evaluated
    scalars = _gemv_scalars()
    for _ in range(n_fine):
        b = np.argmax(upper)
        if upper[b] * BOUND_SLACK <= best:
            break
        upper[b] = -1.0
        g, start, stop = _fine_block(b, per, fine, width)
        at = evaluated_at[b]
        if at < r:
            kept = amplitudes[b]
            if at == failed:
                peak = _accumulate(kept, undo, blocks[g], failed, h, start, stop, scalars)
            else:
                peak = _accumulate(kept, c_conj, blocks[g], h, at, start, stop, scalars)
            best = max(best, peak)
        else:
            best = _block_peak(c_conj, h, blocks[g], fine_row_max, b, start, stop, best, amp,
                               rest, scalars)  # fmt: skip
    return best


@njit(cache=True, nogil=True)
def projected_coordinates(
    c_conj: NDArray[np.complex128], k: int, projected_norm: float
) -> tuple[NDArray[np.complex128], float, float]:
    """Return ``(x_conj, ||c[:k]||, ||x_conj||)`` of DoSP's weights' coordinates, in one pass.

    ``x_conj`` is ``c_conj`` with its first ``k`` entries 0, the others divided by
    ``projected_norm`` as numpy divides a complex by a real (each part times ``1 / n``:
    the same bits). One compiled call instead of six numpy ones on ``r`` numbers (the
    real-time path).
    """
    r = c_conj.size
    x_conj = np.zeros(r, dtype=np.complex128)
    head = 0.0
    for j in range(min(k, r)):
        head += c_conj[j].real * c_conj[j].real + c_conj[j].imag * c_conj[j].imag
    x_norm = 0.0
    reciprocal = 1.0 / projected_norm
    for j in range(max(k, 0), r):
        re = c_conj[j].real * reciprocal
        im = c_conj[j].imag * reciprocal
        x_conj[j] = complex(re, im)
        x_norm += re * re + im * im
    return x_conj, math.sqrt(head), math.sqrt(x_norm)


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract", "nsz"})
def float32_rows_product(
    v: NDArray[np.complex128], b_re: NDArray[np.float32], b_im: NDArray[np.float32]
) -> NDArray[np.complex128]:
    """Return ``conj(B32^H v) = v^H B32``, shape (r,), from float32 rows of ``B``, float64 sums.

    ``b_re``, ``b_im`` are :meth:`nearfield.basis.LerBasis.float32_rows`: one
    element's row contiguous, so the pass reads ``B`` once, element by element
    (the sums in any order: reassociation lets them vectorise).
    """
    n, r = b_re.shape
    x_re = np.zeros(r)
    x_im = np.zeros(r)
    for i in range(n):
        v_re = v[i].real
        v_im = v[i].imag
        row_re = b_re[i]
        row_im = b_im[i]
        for j in range(r):
            # conj(v) b = (v_re - j v_im)(b_re + j b_im)
            x_re[j] += v_re * row_re[j] + v_im * row_im[j]
            x_im[j] += v_re * row_im[j] - v_im * row_re[j]
    out = np.empty(r, dtype=np.complex128)
    for j in range(r):
        out[j] = complex(x_re[j], x_im[j])
    return out


@njit(cache=True, nogil=True)
def gather_columns(
    blocks: NDArray[np.complex128], columns: NDArray[np.intp]
) -> NDArray[np.complex128]:
    """Return the columns ``columns`` of ``S`` (stored as ``blocks``) as the rows of a (K, r) array.

    A compiled loop: numpy's fancy indexing of the blocks took 1.4x its time (256 columns).
    """
    _, r, width = blocks.shape
    out = np.empty((columns.size, r), dtype=np.complex128)
    for k in range(columns.size):
        g = columns[k] // width
        c = columns[k] - g * width
        for j in range(r):
            out[k, j] = blocks[g, j, c]
    return out


def warm_up(blocks: NDArray[np.complex128], fine_row_max: NDArray[np.float64]) -> None:
    """Compile (or load from the disk cache) DoSP's kernels for these arrays' types."""
    r = blocks.shape[1]
    c = np.zeros(r, dtype=np.complex128)
    limit = np.ones(r + 1)
    tail_powers(c)
    decreasing_search(c, limit, limit, blocks, fine_row_max)
    search_with_peak(c, limit, limit, blocks, fine_row_max)
    search_user(c, np.zeros(r), 1.0, 1.0, 0.0, blocks, fine_row_max)
    search_user(c, np.zeros(r), 1.0, 1.0, 1e-9, blocks, fine_row_max)
    search_many(
        np.zeros((1, r), dtype=np.complex128), np.ones((r + 1, 1)), 1.0,
        np.ones(1, dtype=np.bool_), blocks, fine_row_max,
    )  # fmt: skip
    tail_max(c, 0, blocks, fine_row_max)
    projected_coordinates(c, 0, 1.0)


__all__ = [
    "BOUND_SLACK",
    "UNIT_64",
    "decreasing_search",
    "gather_columns",
    "projected_coordinates",
    "search_many",
    "search_user",
    "search_with_peak",
    "tail_max",
    "tail_powers",
    "warm_up",
]
