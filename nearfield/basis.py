"""The LER basis: the dominant left singular vectors of the LER's steering matrix.

For an LER sampled at ``Q`` points, ``A = [a(r_1) ... a(r_Q)]`` is ``N x Q``
with unit-norm columns and thin SVD ``A = B Sigma V^H``. The basis keeps the
``r`` components with ``sigma_j > sigma_rel_threshold * sigma_1`` (the paper's
``sigma_th = 1e-10 sigma_1``), as

- ``B`` (``N x r``, orthonormal columns, F-ordered so column slices are contiguous),
- ``S = B^H A = Sigma_r V_r^H`` (``r x Q``), which is all the real-time path
  needs besides ``B`` and avoids dividing by tiny singular values.

Two builders give the same basis:

- ``"svd"``: ``numpy.linalg.svd`` of ``A`` (about 5 s on the paper's LER);
- ``"randomized"`` (default): a randomized range finder with one step of
  subspace iteration (Halko, Martinsson & Tropp 2011, algorithms 4.4 and 5.1),
  which sketches ``A`` with ``l`` random vectors and takes the exact SVD of
  the ``l x Q`` projection ``Q_l^H A``. It works on ``A`` itself, not on the
  Gram matrix ``A A^H``, so it resolves singular values down to the same
  floor as the full SVD (about ``1e-13 sigma_1`` here) and keeps the same
  truncation ``sigma_th``. The sketch grows (doubling ``l``) until at least
  ``oversampling`` of its values fall below ``sigma_th``; at ``l = N`` it is
  exact. On the paper's LER it keeps rank 152, like the full SVD.

Both run their LAPACK factorisations (QR, SVD) with one BLAS thread and their
matrix products with all of them: OpenBLAS's threaded factorisations
synchronise their threads at every panel, and when the cores are shared with
other processes (the 2-core machines this runs on) each synchronisation can
wait for a time slice: measured 5-50x slower than one thread, while the
products keep their speed-up.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from functools import cache
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import ThreadpoolController

from nearfield.steering import steering_matrix

SIGMA_REL_THRESHOLD = 1e-10
"""Default truncation: keep ``sigma_j > 1e-10 sigma_1`` (the paper's sigma_th)."""

BASIS_ALGORITHM_VERSION = 1
"""Bumped when a change of the maths makes stored bases stale; part of the fingerprint."""

BuildMethod = Literal["randomized", "svd"]
ProgressCallback = Callable[[str], None]

_RANDOMIZED_START = 192
_SEARCH_BLOCK = 512
_OVERSAMPLING = 24
_RESIDUAL_CHUNK = 2048


def basis_fingerprint(
    elements_wl: NDArray[np.float64],
    points_wl: NDArray[np.float64],
    sigma_rel_threshold: float = SIGMA_REL_THRESHOLD,
) -> str:
    """Return a hex SHA-256 of everything a basis is built from.

    Two configurations with the same element positions, sample points (both
    in wavelengths, bit for bit) and truncation have the same fingerprint, so
    a stored basis can be reused; anything else changes it. The threshold
    ``t`` of an LER is not part of it: the basis does not depend on ``t``.
    """
    digest = hashlib.sha256()
    digest.update(
        f"ler-basis/v{BASIS_ALGORITHM_VERSION}/sigma_rel={sigma_rel_threshold!r}/".encode()
    )
    for name, arr in (("elements", elements_wl), ("points", points_wl)):
        contiguous = np.ascontiguousarray(arr, dtype="<f8")
        digest.update(f"{name}{contiguous.shape}".encode())
        digest.update(contiguous.tobytes())
    return digest.hexdigest()


@dataclass(frozen=True, eq=False)
class LerBasis:
    """Dominant subspace of one LER, everything the solvers need.

    Attributes
    ----------
    elements_wl : ndarray, shape (N, 2)
        Antenna positions, in wavelengths.
    points_wl : ndarray, shape (Q, 2)
        LER sample points, in wavelengths.
    B : ndarray, shape (N, r), complex128
        Orthonormal dominant left singular vectors, by decreasing singular value.
    S : ndarray, shape (r, Q), complex128
        ``B^H A``: row ``j`` is ``sigma_j v_j^H``.
    singular_values : ndarray, shape (m,), float64
        Every singular value the builder computed (``m >= r``), decreasing.
    sigma_rel_threshold : float
        Truncation used: ``sigma_j > sigma_rel_threshold * sigma_1`` kept.
    residual : float
        ``max_q ||a_q - B S[:, q]||``: how far the discarded tail can move any
        LER amplitude ``w^H a_q`` for ``||w|| <= 1``. Used by the certificate.
    fingerprint : str
        :func:`basis_fingerprint` of the inputs.
    method : str
        Builder that produced it (``"svd"`` or ``"randomized"``).
    """

    elements_wl: NDArray[np.float64]
    points_wl: NDArray[np.float64]
    B: NDArray[np.complex128]
    S: NDArray[np.complex128]
    singular_values: NDArray[np.float64]
    sigma_rel_threshold: float
    residual: float
    fingerprint: str
    method: str
    S_blocks: NDArray[np.complex128] = field(init=False, repr=False)
    block_row_max: NDArray[np.float64] = field(init=False, repr=False)
    B_conj: NDArray[np.complex128] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        n, r = self.B.shape
        if self.elements_wl.shape != (n, 2):
            raise ValueError(f"elements_wl has shape {self.elements_wl.shape}, expected ({n}, 2)")
        if self.S.shape != (r, self.points_wl.shape[0]):
            raise ValueError(
                f"S has shape {self.S.shape}, expected ({r}, {self.points_wl.shape[0]})"
            )
        if self.singular_values.shape[0] < r:
            raise ValueError("singular_values must hold at least the r kept values")
        B = np.asfortranarray(self.B, dtype=np.complex128)
        S = np.ascontiguousarray(self.S, dtype=np.complex128)
        for arr in (self.elements_wl, self.points_wl, B, S, self.singular_values):
            arr.setflags(write=False)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "S", S)
        # DoSP's search works on blocks of sample points: S_blocks[g] holds the
        # columns of block g (zero-padded, contiguous) and block_row_max[j, g]
        # = max_{q in g} |S[j, q]| is the per-block bound it skips steps with.
        q = S.shape[1]
        width = min(q, _SEARCH_BLOCK)
        n_blocks = -(-q // width)
        padded = np.zeros((r, n_blocks * width), dtype=np.complex128)
        padded[:, :q] = S
        S_blocks = np.ascontiguousarray(padded.reshape(r, n_blocks, width).transpose(1, 0, 2))
        block_row_max = np.abs(S_blocks).max(axis=2).T.copy()
        # conj(B), for the batched products ``rows @ conj(B)`` (= (B^H a_u)^T for the
        # users' rows a_u): conjugating the small basis once spares conjugating every
        # batch of steering vectors or weights (a U x N copy).
        B_conj = np.conj(B)
        for arr in (S_blocks, block_row_max, B_conj):
            arr.setflags(write=False)
        object.__setattr__(self, "S_blocks", S_blocks)
        object.__setattr__(self, "block_row_max", block_row_max)
        object.__setattr__(self, "B_conj", B_conj)

    @property
    def n_elements(self) -> int:
        """Number of antennas N."""
        return int(self.B.shape[0])

    @property
    def n_samples(self) -> int:
        """Number of LER sample points Q."""
        return int(self.S.shape[1])

    @property
    def rank(self) -> int:
        """Number r of basis vectors kept."""
        return int(self.B.shape[1])


def truncation_rank(singular_values: NDArray[np.float64], sigma_rel_threshold: float) -> int:
    """Return how many singular values exceed ``sigma_rel_threshold * sigma_1``."""
    if singular_values.size == 0 or singular_values[0] <= 0:
        return 0
    return int(np.count_nonzero(singular_values > sigma_rel_threshold * singular_values[0]))


def tail_residual(
    elements_wl: NDArray[np.float64],
    points_wl: NDArray[np.float64],
    B: NDArray[np.complex128],
    S: NDArray[np.complex128],
    A: NDArray[np.complex128] | None = None,
) -> float:
    """Return ``max_q ||a_q - B S[:, q]||``, computed in chunks of sample points."""
    worst = 0.0
    for start in range(0, points_wl.shape[0], _RESIDUAL_CHUNK):
        stop = min(start + _RESIDUAL_CHUNK, points_wl.shape[0])
        block = (
            A[:, start:stop]
            if A is not None
            else steering_matrix(elements_wl, points_wl[start:stop])
        )
        diff = block - B @ S[:, start:stop]
        worst = max(worst, float(np.sqrt(np.max(np.sum(np.abs(diff) ** 2, axis=0)))))
    return worst


def build_basis(
    elements_wl: NDArray[np.float64],
    points_wl: NDArray[np.float64],
    *,
    method: BuildMethod = "randomized",
    sigma_rel_threshold: float = SIGMA_REL_THRESHOLD,
    seed: int = 0,
    progress: ProgressCallback | None = None,
) -> LerBasis:
    """Return the LER basis of the array ``elements_wl`` and the samples ``points_wl``.

    Parameters
    ----------
    elements_wl : ndarray, shape (N, 2)
        Antenna positions, in wavelengths.
    points_wl : ndarray, shape (Q, 2)
        LER sample points, in wavelengths.
    method : {"randomized", "svd"}
        Builder; both keep ``sigma_j > sigma_rel_threshold * sigma_1``.
    sigma_rel_threshold : float
        Relative truncation threshold (the paper's ``sigma_th / sigma_1``).
    seed : int
        Seed of the randomized sketch, so builds are reproducible.
    progress : callable, optional
        Called with a stage name (``"steering"``, ``"decompose"``, ``"residual"``)
        as each stage starts.
    """
    if not 0.0 < sigma_rel_threshold < 1.0:
        raise ValueError(f"sigma_rel_threshold must be in (0, 1), got {sigma_rel_threshold!r}")
    if points_wl.shape[0] == 0:
        raise ValueError("the LER has no sample points")
    notify = progress or (lambda _stage: None)
    notify("steering")
    A = steering_matrix(elements_wl, points_wl)
    notify("decompose")
    if method == "svd":
        with _one_blas_thread():
            U, sigma, Vh = np.linalg.svd(A, full_matrices=False)
        r = truncation_rank(sigma, sigma_rel_threshold)
        B = U[:, :r]
        S = sigma[:r, None] * Vh[:r]
    elif method == "randomized":
        B, S, sigma = _randomized_basis(A, sigma_rel_threshold, np.random.default_rng(seed))
    else:
        raise ValueError(f"unknown basis method {method!r}; expected 'randomized' or 'svd'")
    notify("residual")
    residual = tail_residual(elements_wl, points_wl, B, S, A)
    return LerBasis(
        elements_wl=np.array(elements_wl, dtype=np.float64),
        points_wl=np.array(points_wl, dtype=np.float64),
        B=B,
        S=S,
        singular_values=np.array(sigma, dtype=np.float64),
        sigma_rel_threshold=sigma_rel_threshold,
        residual=residual,
        fingerprint=basis_fingerprint(elements_wl, points_wl, sigma_rel_threshold),
        method=method,
    )


@cache
def _blas_controller() -> ThreadpoolController:
    return ThreadpoolController()


def _one_blas_thread() -> AbstractContextManager[object]:
    """Return a context in which BLAS/LAPACK calls use one thread (see the module notes)."""
    return _blas_controller().limit(limits=1, user_api="blas")


def _orthonormal(Y: NDArray[np.complex128]) -> NDArray[np.complex128]:
    """Return an orthonormal basis of the columns of ``Y`` (Householder QR, one thread)."""
    with _one_blas_thread():
        return np.linalg.qr(Y, mode="reduced")[0]


def _randomized_basis(
    A: NDArray[np.complex128], sigma_rel_threshold: float, rng: np.random.Generator
) -> tuple[NDArray[np.complex128], NDArray[np.complex128], NDArray[np.float64]]:
    """Return ``(B, S, sigma)`` from a growing randomized range finder of ``A``."""
    n, q = A.shape
    size = min(n, q, _RANDOMIZED_START)
    while True:
        # Complex Gaussian sketch: pairs of standard normals viewed as (re, im).
        omega = rng.standard_normal((q, 2 * size)).view(np.complex128)
        basis = _orthonormal(A @ omega)
        # One step of subspace iteration, re-orthonormalised so that small
        # singular values are not lost to rounding (Halko et al., alg. 4.4).
        # A^H basis is formed as (basis^H A)^H: no conjugated copy of A.
        basis = _orthonormal(A @ _orthonormal((basis.conj().T @ A).conj().T))
        projected = basis.conj().T @ A
        # SVD of the l x Q projection through the R factor of its transpose:
        # the same singular values and left vectors, at a fraction of the cost.
        with _one_blas_thread():
            R = np.linalg.qr(projected.conj().T, mode="r")
            U_small, sigma, _ = np.linalg.svd(R[:size].conj().T)
        r = truncation_rank(sigma, sigma_rel_threshold)
        if r + _OVERSAMPLING <= size or size >= min(n, q):
            break
        size = min(n, q, 2 * size)
    B = basis @ U_small[:, :r]
    S = U_small[:, :r].conj().T @ projected
    return B, S, sigma
