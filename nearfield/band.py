"""The frequency band of an access point, and the bound from its nodes to the whole band.

A :class:`Band` is ``fc (1 +- beta)``; the basis of a banded LER spans its
samples' steering vectors at the band's nodes (Chebyshev-Lobatto points), and
:class:`BandBound` turns the maximum over those nodes into a rigorous bound over
the whole interval (docs/wideband.md). Frequencies are ratios ``f / fc``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nearfield.points import FloatArray, frozen

#: Band nodes accepted (a count below 2 has no interval; above this the stored S is absurd).
MAX_BAND_NODES = 257


@dataclass(frozen=True)
class Band:
    """The frequency band ``[fc (1 - beta), fc (1 + beta)]``, ``beta = B / (2 fc)``.

    Attributes
    ----------
    relative_bandwidth : float
        ``B / fc``, in (0, 1).
    nodes : int
        ``F``: the frequencies a banded basis is built from and certified at
        (Chebyshev-Lobatto points of the band, both edges included; the carrier
        too when ``F`` is odd).
    """

    relative_bandwidth: float
    nodes: int

    def __post_init__(self) -> None:
        rel = float(self.relative_bandwidth)
        if not (math.isfinite(rel) and 0.0 < rel < 1.0):
            raise ValueError(f"relative bandwidth B/fc must be in (0, 1), got {rel!r}")
        if int(self.nodes) != self.nodes or not 2 <= self.nodes <= MAX_BAND_NODES:
            raise ValueError(
                f"a band needs 2 to {MAX_BAND_NODES} frequency nodes, got {self.nodes!r}"
            )

    @property
    def half_width(self) -> float:
        """``beta = B / (2 fc)``."""
        return 0.5 * float(self.relative_bandwidth)

    def node_ratios(self) -> FloatArray:
        """Return ``f / fc`` at the nodes, increasing: ``1 + beta x_i``, ``x_i = -cos(pi i/(F-1))``.

        The points are made exactly symmetric and the middle one (odd ``F``)
        exactly the carrier, 1.0, so the carrier's columns are the narrowband ones.
        """
        return 1.0 + self.half_width * lobatto_points(int(self.nodes))

    def dense_ratios(self, count: int) -> FloatArray:
        """Return ``count`` evenly spaced ``f / fc`` over the band, edges included."""
        return np.linspace(1.0 - self.half_width, 1.0 + self.half_width, int(count))

    def as_dict(self) -> dict[str, float | int]:
        """Return the band as JSON-friendly values (store header, API)."""
        return {"relative_bandwidth": float(self.relative_bandwidth), "nodes": int(self.nodes)}


def lobatto_points(count: int) -> FloatArray:
    """Return the Chebyshev-Lobatto points ``-cos(pi i / (count - 1))`` of [-1, 1], symmetric."""
    if count < 2:
        raise ValueError(f"need at least 2 Chebyshev-Lobatto points, got {count}")
    x = -np.cos(np.pi * np.arange(count) / (count - 1))
    half = count // 2
    x[count - half :] = -x[:half][::-1]
    if count % 2:
        x[half] = 0.0
    return x


def chebyshev_tail(c: float, degree: int) -> float:
    """Return a bound of ``max_{|x|<=1} |e^{-i a x} - p_m(x)|`` over ``|a| <= c``, degree ``m``.

    ``p_m`` is the degree-``m`` truncation of the Chebyshev series
    ``e^{-i a x} = sum_k eps_k (-i)^k J_k(a) T_k(x)``; with ``|T_k| <= 1`` and
    ``|J_k(a)| <= (|a|/2)^k / k!`` the tail is at most
    ``2 (c/2)^(m+1) / (m+1)! / (1 - (c/2)/(m+2))`` (infinite when ``c/2 >= m+2``).
    """
    half = 0.5 * float(c)
    if half >= degree + 2:
        return math.inf
    log_term = (degree + 1) * math.log(half) - math.lgamma(degree + 2) if half > 0 else -math.inf
    return 2.0 * math.exp(log_term) / (1.0 - half / (degree + 2))


@dataclass(frozen=True)
class BandBound:
    """How a maximum over the band's nodes bounds the maximum over the whole band.

    For one sample ``r``, ``g(f) = w^H a(r, f)``. Removing a reference phase,
    ``g`` is ``sum_n conj(w_n) alpha_n e^{-i a_n x}`` with ``x`` the position in
    the band (``f = fc (1 + beta x)``) and ``|a_n| <= c = pi beta D`` where ``D``
    is the largest spread ``max_n d_n - min_n d_n`` of element distances over
    the LER's samples (``spread_wl``). Truncating each exponential's Chebyshev
    series at degree ``m`` moves ``g`` by at most ``||w|| E_m`` with
    ``E_m = chebyshev_tail(c, m) max_q ||a(r_q)||``, leaving a polynomial of
    degree ``m``, whose maximum over [-1, 1] is at most ``kappa_m = 1 /
    cos(m pi / (2 (F - 1)))`` times its maximum over the ``F`` Chebyshev-Lobatto
    nodes (Ehlich and Zeller 1964; a complex polynomial through the real parts
    of its rotations). Hence, for every ``m < F - 1``,

    ``max_band |g| <= kappa_m (max_nodes |g| + ||w|| E_m) + ||w|| E_m``,

    and :meth:`amplitude` takes the best ``m``. Rigorous, and exact at the nodes.

    Attributes
    ----------
    kappa : ndarray, shape (F - 1,)
        ``kappa_m`` for ``m = 0 .. F - 2``.
    tail : ndarray, shape (F - 1,)
        ``E_m`` for the same ``m`` (absolute, in internal amplitude units).
    """

    kappa: FloatArray
    tail: FloatArray

    @classmethod
    def of(cls, band: Band, spread_wl: float, max_column_norm: float) -> BandBound:
        """Return the bound of ``band`` for an LER whose distance spread is ``spread_wl``."""
        n = int(band.nodes) - 1
        degrees = np.arange(n)
        kappa = 1.0 / np.cos(degrees * np.pi / (2.0 * n))
        c = math.pi * band.half_width * max(float(spread_wl), 0.0)
        tail = np.array([chebyshev_tail(c, int(m)) for m in degrees]) * float(max_column_norm)
        return cls(frozen(kappa), frozen(tail))

    def amplitude(self, node_amplitude: float, w_norm: float) -> float:
        """Return a bound of the band's max amplitude from the nodes' max ``node_amplitude``."""
        return float(self.amplitudes(np.array([node_amplitude]), np.array([w_norm]))[0])

    def amplitudes(self, node_amplitude: FloatArray, w_norm: FloatArray) -> FloatArray:
        """Return :meth:`amplitude` of many weight vectors at once, elementwise."""
        tail = np.asarray(w_norm, dtype=np.float64)[:, None] * self.tail[None, :]
        bounds = self.kappa[None, :] * (np.asarray(node_amplitude)[:, None] + tail) + tail
        return bounds.min(axis=1)

    def node_limit(self, amplitude_limit: float) -> float:
        """Return the largest node amplitude whose band bound stays within ``amplitude_limit``.

        Assumes ``||w|| <= 1``; 0 when no degree leaves room (the band cannot be certified).
        """
        limits = (amplitude_limit - self.tail) / self.kappa - self.tail
        return max(float(np.max(limits)), 0.0)


#: Largest Chebyshev tail the band's nodes are chosen for (internal amplitude: columns have
#: norm <= 1): 1e-7, 1 % of the amplitude of a -100 dB limit.
BAND_TAIL_TOLERANCE = 1e-7
#: Largest factor ``kappa`` the nodes are chosen for: 1.25, the nodes held 1.94 dB below the limit.
BAND_KAPPA_TARGET = 1.25


def choose_band_nodes(relative_bandwidth: float, spread_wl: float) -> int:
    """Return the fewest (odd) band nodes whose certificate is tight enough, from the geometry.

    The degree ``m`` is the smallest whose Chebyshev tail is below
    :data:`BAND_TAIL_TOLERANCE` for ``c = pi beta D`` (:class:`BandBound`); the
    nodes are then the fewest odd ``F`` with ``kappa_m <= BAND_KAPPA_TARGET``,
    ``F - 1 >= m pi / (2 arccos(1 / 1.25))``: about ``2.4 m``. The rule does not
    depend on the threshold, so neither does the basis. At most :data:`MAX_BAND_NODES`.
    """
    c = math.pi * 0.5 * float(relative_bandwidth) * max(float(spread_wl), 0.0)
    degree = 0
    while chebyshev_tail(c, degree) > BAND_TAIL_TOLERANCE:
        degree += 1
    intervals = math.ceil(degree * math.pi / (2.0 * math.acos(1.0 / BAND_KAPPA_TARGET)) - 1e-9)
    intervals = max(intervals + intervals % 2, 2, degree + 1 + (degree + 1) % 2)
    return min(intervals + 1, MAX_BAND_NODES)
