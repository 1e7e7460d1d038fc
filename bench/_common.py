"""Helpers shared by the benchmarks: the paper's scenario and timing statistics."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nearfield.basis import LerBasis
from nearfield.decompose import build_basis
from precoder.config import LerSite, load_config, resolve_lers

ROOT = Path(__file__).resolve().parents[1]
PAPER_CONFIG = ROOT / "config" / "paper.yaml"
PAPER_USER_WL = (2200.0, -200.0)


def paper_site() -> LerSite:
    """Return the paper's LER ``room-a`` from config/paper.yaml."""
    return resolve_lers(load_config(PAPER_CONFIG))["room-a"]


def paper_basis() -> tuple[LerSite, LerBasis]:
    """Return the paper's LER and its basis (default builder), printing how long the build took."""
    site = paper_site()
    start = time.perf_counter()
    basis = build_basis(site.array.positions_wl, site.points_wl)
    print(
        f"basis built in {time.perf_counter() - start:.2f} s: N={basis.n_elements}, "
        f"Q={basis.n_samples}, rank={basis.rank}, tail residual {basis.residual:.2e}"
    )
    return site, basis


def user_positions(
    site: LerSite, count: int, seed: int = 0, margin_wl: float = 1500.0
) -> np.ndarray:
    """Return ``count`` random user positions (wavelengths) around the LER, none inside it."""
    rng = np.random.default_rng(seed)
    (x0, x1), (y0, y1) = site.region.bounds[:2]
    out: list[np.ndarray] = []
    while sum(len(o) for o in out) < count:
        pts = np.column_stack(
            [
                rng.uniform(max(x0 - margin_wl, 50.0), x1 + margin_wl, count),
                rng.uniform(y0 - margin_wl, y1 + margin_wl, count),
            ]
        )
        out.append(pts[~site.region.contains(pts, tolerance_wl=site.sampling_step_wl)])
    return np.concatenate(out)[:count]


@dataclass(frozen=True)
class Timing:
    """Latency statistics, in milliseconds."""

    median_ms: float
    p99_ms: float
    mean_ms: float
    count: int

    @classmethod
    def of(cls, seconds: Sequence[float] | np.ndarray) -> Timing:
        """Return the statistics of the latencies ``seconds``."""
        ms = np.asarray(seconds, dtype=np.float64) * 1e3
        return cls(float(np.median(ms)), float(np.percentile(ms, 99)), float(ms.mean()), len(ms))

    def __str__(self) -> str:
        return (
            f"median {self.median_ms:.3f} ms, p99 {self.p99_ms:.3f} ms, "
            f"mean {self.mean_ms:.3f} ms (n={self.count})"
        )


def time_each(func: Callable[[np.ndarray], object], inputs: np.ndarray, warmup: int = 20) -> Timing:
    """Return the latency of ``func(x)`` over every ``x`` in ``inputs`` (after a warm-up)."""
    for x in inputs[:warmup]:
        func(x)
    samples = np.empty(len(inputs))
    for i, x in enumerate(inputs):
        start = time.perf_counter()
        func(x)
        samples[i] = time.perf_counter() - start
    return Timing.of(samples)


def time_in_turns(
    funcs: Mapping[str, Callable[[np.ndarray], object]], inputs: np.ndarray, warmup: int = 20
) -> dict[str, Timing]:
    """Return each ``func(x)``'s latency over every ``x`` in ``inputs``, the funcs taking turns.

    For each input every func runs once, in an order rotated from one input to the
    next, so that a shared machine's slow moments weigh on all of them alike: their
    ratios are of the same moments.
    """
    names = list(funcs)
    for x in inputs[:warmup]:
        for name in names:
            funcs[name](x)
    samples = {name: np.empty(len(inputs)) for name in names}
    for i, x in enumerate(inputs):
        for j in range(len(names)):
            name = names[(i + j) % len(names)]
            start = time.perf_counter()
            funcs[name](x)
            samples[name][i] = time.perf_counter() - start
    return {name: Timing.of(seconds) for name, seconds in samples.items()}


def unavoidable_products(basis: LerBasis, a_us: np.ndarray, k: int) -> np.ndarray:
    """Return ``a - B_k c_k`` after ``c = B^H a``: the products no DoSP answer can avoid.

    Two reads of ``B`` (all its ``r`` columns, then the first ``k``): the floor a
    DoSP compute is compared with, for the steering vector ``a_us`` at DoSP's ``k``.
    """
    c = np.dot(a_us, basis.B_conj)
    return a_us - np.dot(basis.B[:, :k], c[:k])


def search_and_peak(
    basis: LerBasis, a_users: Sequence[np.ndarray], t: float, rounds: int = 3
) -> tuple[float, float]:
    """Return the medians (ms) of DoSP's search with its certificate's maximum, in one and in two.

    One: ``kernels.search_with_peak`` (the maximum at ``k_opt`` found from where the
    search stopped), what ``dosp.solve`` runs; two: ``kernels.decreasing_search`` then
    ``kernels.tail_max`` from scratch at its ``k``, as the certificate did before.
    Taking turns user by user (``rounds`` passes, the order swapped each pass), on the
    users whose projection does not cancel.
    """
    from nearfield.solvers import dosp, kernels

    blocks, row_max = basis.S_blocks, basis.fine_row_max
    cases = []
    for a_us in a_users:
        c_conj = np.dot(np.conj(a_us), basis.B)
        tail = kernels.tail_powers(c_conj)
        norm2 = float(np.vdot(a_us, a_us).real)
        p_perp = norm2 - float(tail[0])
        if p_perp >= dosp._CANCELLATION_FLOOR * norm2:  # the users DoSP searches as they are
            cases.append((c_conj, np.sqrt(t * np.append(tail + p_perp, p_perp))))

    def one(c_conj: np.ndarray, limit: np.ndarray) -> None:
        kernels.search_with_peak(c_conj, limit, limit, blocks, row_max)

    def two(c_conj: np.ndarray, limit: np.ndarray) -> None:
        k, _ = kernels.decreasing_search(c_conj, limit, limit, blocks, row_max)
        kernels.tail_max(c_conj, k, blocks, row_max)

    spent = np.empty((2, rounds * len(cases)))
    for i in range(spent.shape[1]):
        case = cases[i % len(cases)]
        turns = ((0, one), (1, two)) if (i // len(cases)) % 2 == 0 else ((1, two), (0, one))
        for row, func in turns:
            start = time.perf_counter()
            func(*case)
            spent[row, i] = time.perf_counter() - start
    one_ms, two_ms = np.median(spent, axis=1) * 1e3
    return float(one_ms), float(two_ms)


MEASURED_RUN = """
import json, resource, subprocess, sys, time
start = time.perf_counter()
done = subprocess.run(sys.argv[1:], capture_output=True, text=True)
seconds = time.perf_counter() - start
peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
print(json.dumps({"seconds": seconds, "peak_bytes": peak_kib * 1024, "status": done.returncode,
                  "stdout": done.stdout, "stderr": done.stderr[-3000:]}))
"""


@dataclass(frozen=True)
class MeasuredRun:
    """A whole process' wall time, peak resident memory and output."""

    seconds: float
    peak_bytes: int
    stdout: str

    @property
    def peak_gib(self) -> float:
        """Peak resident memory, GiB."""
        return self.peak_bytes / 1024**3


def measured_run(command: list[str], env: dict[str, str] | None = None) -> MeasuredRun:
    """Run ``command`` in a process of its own; return its time and peak RSS (raise if it fails).

    The peak is the child's own ``ru_maxrss``, measured by a small launcher
    process so that earlier children do not count.
    """
    import json
    import os
    import subprocess
    import sys

    launcher = [sys.executable, "-c", MEASURED_RUN, *command]
    result = subprocess.run(
        launcher, cwd=ROOT, env={**os.environ, **(env or {})}, capture_output=True, text=True
    )
    if result.returncode != 0:
        raise RuntimeError(f"launcher failed: {result.stderr[-3000:]}")
    report = json.loads(result.stdout)
    if report["status"] != 0:
        raise RuntimeError(f"{' '.join(command)} failed ({report['status']}):\n{report['stderr']}")
    return MeasuredRun(report["seconds"], report["peak_bytes"], report["stdout"])
