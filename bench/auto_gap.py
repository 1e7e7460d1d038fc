"""``auto`` against the exact optimum: gap in dB and compute time over a grid of user positions.

Run: ``python -m bench.auto_gap [--quick] [--side 11] [--repeats 4] [--cache DIR] [--case TEXT]``

Cases (each a grid of ``side x side`` user positions, those inside the LER left out):

- the paper's LER (config/paper.yaml) at t = -40 dB and t = -80 dB, users over
  Fig. 5's window (x 10..3500, y -1500..2000 wavelengths);
- the paper's LER at t = -40 dB, users in DoSP's shadow: the wedge between the array
  and the LER (x 10..2000 wavelengths, y across the LER's width, 0..500) and behind
  the LER (x 2500..3500, same y);
- a 28 GHz corridor (config/corridor-28ghz.yaml: a 256-element ULA, a 6 m x
  1.2 m corridor 3-9 m in front of it, t = -40 dB), users over x 0.3..10 m,
  y -2.5..3.5 m, in metres as a client sends them.

For every position it computes the exact optimum (``optimal``, ~0.5-2 s a
position; cached in ``DIR``, default ``out/auto_gap``, keyed by the basis
fingerprint, threshold and position, so a rerun only times the real-time
methods), then times ``dosp``, ``rzf`` and ``auto`` ``--repeats`` times each,
interleaved (DoSP and auto taking turns at coming first), from the user's
position (steering vector, solve and exposure certificate: what
``compute_ms`` reports), one BLAS thread.

Printed per case and method: over the positions where the optimum serves
the user (optimum >= -30 dB relative to MRT), the gap to the optimum in dB
(median, 90th and 99th percentile, worst) and the share within 1 dB and 3
dB; over all timed calls, the compute time (median, p99, ms); for ``auto``,
how often each candidate was chosen; and where DoSP is within 0.1 dB of MRT
(the fast path), the ratio of auto's time to DoSP's (median of the per-
position ratios of the median times, and of the sums). The machine's load
average is printed with the figures: on shared cores the timings move with it.
"""

from __future__ import annotations

import argparse
import collections
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from bench._common import PAPER_CONFIG, ROOT
from nearfield.basis import LerBasis
from nearfield.decompose import build_basis
from nearfield.solvers import Precoder, auto, prepare, solve
from nearfield.solvers.base import finalize
from nearfield.steering import steering_vector
from precoder.config import LerSite, load_config, resolve_lers

CORRIDOR_CONFIG = ROOT / "config" / "corridor-28ghz.yaml"
METHODS = ("dosp", "rzf", "auto")
#: Where the optimum "serves" the user: at least this much, dB relative to MRT.
SERVED_DB = -30.0
#: DoSP within this much of MRT (dB) is the fast path.
FAST_PATH_DB = 0.1


@dataclass(frozen=True)
class Case:
    """A scenario: an LER, a threshold and a window of user positions in the LER's unit."""

    name: str
    site: LerSite
    threshold_db: float
    x_range: tuple[float, float]
    y_range: tuple[float, float]


@dataclass
class Result:
    """What one case measured: per position the optimum and each method's power and times."""

    case: Case
    positions: np.ndarray
    optimum_db: np.ndarray
    mrt_db: np.ndarray
    power_db: dict[str, np.ndarray] = field(default_factory=dict)
    times_ms: dict[str, np.ndarray] = field(default_factory=dict)  # (positions, repeats)
    chosen: list[str] = field(default_factory=list)
    stopped: list[str] = field(default_factory=list)


def cases() -> list[Case]:
    """Return the cases of the module notes."""
    paper = resolve_lers(load_config(PAPER_CONFIG))["room-a"]
    corridor = resolve_lers(load_config(CORRIDOR_CONFIG))["corridor"]
    window = ((10.0, 3500.0), (-1500.0, 2000.0))
    return [
        Case("paper LER, t = -40 dB", paper, -40.0, *window),
        Case("paper LER, t = -80 dB", paper, -80.0, *window),
        # DoSP's cliff: between the array and the LER's near edge, across the LER's width,
        # and behind the LER (the grid leaves out the positions inside it).
        Case(
            "paper LER, t = -40 dB, shadow wedge and behind",
            paper,
            -40.0,
            (10.0, 3500.0),
            (0.0, 500.0),
        ),
        Case("28 GHz corridor (m), t = -40 dB", corridor, -40.0, (0.3, 10.0), (-2.5, 3.5)),
    ]


def grid(case: Case, side: int) -> np.ndarray:
    """Return the case's user positions (its unit), ``side x side`` minus those in the LER."""
    xs = np.linspace(*case.x_range, side)
    ys = np.linspace(*case.y_range, side)
    users = np.array([(x, y) for y in ys for x in xs])
    inside = case.site.region.contains(users * case.site.wavelengths_per_unit)
    return users[~inside]


def _cache_key(basis: LerBasis, threshold_db: float, user: np.ndarray) -> str:
    text = f"{basis.fingerprint}/{threshold_db!r}/{float(user[0])!r}/{float(user[1])!r}"
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def optimum_db(
    case: Case, basis: LerBasis, users: np.ndarray, cache_dir: Path | None
) -> np.ndarray:
    """Return the exact optimum's user power (dB rel. MRT) at every position, cached."""
    path = None if cache_dir is None else cache_dir / "optimum.json"
    known: dict[str, float] = {}
    if path is not None and path.exists():
        known = json.loads(path.read_text(encoding="utf-8"))
    t = 10 ** (case.threshold_db / 10)
    wl = case.site.wavelengths_per_unit
    out = np.empty(users.shape[0])
    start, computed = time.perf_counter(), 0
    for i, user in enumerate(users):
        key = _cache_key(basis, case.threshold_db, user)
        if key not in known:
            a_us = steering_vector(basis.elements_wl, user * wl)
            known[key] = solve("optimal", basis, a_us, t).user_power_db
            computed += 1
            if path is not None and computed % 10 == 0:
                _write_json(path, known)
        out[i] = known[key]
    if path is not None and computed:
        _write_json(path, known)
    if computed:
        print(f"  optimum at {computed} new positions in {time.perf_counter() - start:.0f} s")
    return out


def _write_json(path: Path, data: dict[str, float]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data), encoding="utf-8")
    tmp.replace(path)


def _solve(
    method: str, basis: LerBasis, a_us: np.ndarray, t: float, budget_s: float | None
) -> Precoder:
    """Return ``solve(method, ...)``, auto with ``budget_s`` instead of its default if given."""
    if method == "auto" and budget_s is not None:
        return finalize(basis, a_us, auto.solve(basis, a_us, t, budget_s=budget_s), t, "auto")
    return solve(method, basis, a_us, t)


def measure(
    case: Case, side: int, repeats: int, cache_dir: Path | None, budget_s: float | None = None
) -> Result:
    """Return the case's :class:`Result` (module notes); ``budget_s``: auto's, if not default."""
    site = case.site
    start = time.perf_counter()
    basis = build_basis(site.array.positions_wl, site.points_wl)
    prepare(basis)
    print(
        f"{case.name}: N={basis.n_elements}, Q={basis.n_samples}, rank {basis.rank} "
        f"(basis {time.perf_counter() - start:.1f} s)"
    )
    users = grid(case, side)
    optimum = optimum_db(case, basis, users, cache_dir)
    t = 10 ** (case.threshold_db / 10)
    wl = site.wavelengths_per_unit
    result = Result(case, users, optimum, np.empty(users.shape[0]))
    powers = {m: np.empty(users.shape[0]) for m in METHODS}
    times = {m: np.empty((users.shape[0], repeats)) for m in METHODS}
    for warm in users[:3]:  # first calls build caches
        for method in METHODS:
            _solve(method, basis, steering_vector(basis.elements_wl, warm * wl), t, budget_s)
    for i, user in enumerate(users):
        position_wl = user * wl
        for rep in range(repeats):
            # DoSP and auto take turns at coming first (after the previous RZF has evicted
            # their data from the caches): the fast-path ratio compares like with like.
            order = ("dosp", "auto", "rzf") if rep % 2 == 0 else ("auto", "dosp", "rzf")
            for method in order:
                begin = time.perf_counter()
                a_us = steering_vector(basis.elements_wl, position_wl)
                precoder = _solve(method, basis, a_us, t, budget_s)
                times[method][i, rep] = (time.perf_counter() - begin) * 1e3
                if rep == 0:
                    powers[method][i] = precoder.user_power_db
                    if method == "auto":
                        result.chosen.append(str(precoder.details["chosen"]))
                        result.stopped.append(str(precoder.details["stopped"]))
        a_us = steering_vector(basis.elements_wl, position_wl)
        result.mrt_db[i] = 10 * np.log10(float(np.vdot(a_us, a_us).real))
    result.power_db, result.times_ms = powers, times
    return result


def _percentiles(values: np.ndarray) -> str:
    if values.size == 0:
        return "n/a"
    p50, p90, p99 = np.percentile(values, [50, 90, 99])
    return f"{p50:.2f} / {p90:.2f} / {p99:.2f} / {values.max():.2f}"


def report(result: Result) -> list[str]:
    """Return the Markdown lines of one case's figures."""
    optimum_rel = result.optimum_db - result.mrt_db
    served = optimum_rel >= SERVED_DB
    lines = [
        f"### {result.case.name}",
        "",
        f"{result.positions.shape[0]} positions, the optimum serves {int(served.sum())} "
        f"(optimum >= {SERVED_DB:g} dB rel. MRT).",
        "",
        "| method | gap to optimum, dB: median / p90 / p99 / worst | within 1 dB | within 3 dB "
        "| compute ms: median / p99 |",
        "|---|---|---|---|---|",
    ]
    for method in METHODS:
        gap = (result.optimum_db - result.power_db[method])[served]
        ms = result.times_ms[method].ravel()
        within1 = 100.0 * float(np.mean(gap <= 1.0)) if gap.size else float("nan")
        within3 = 100.0 * float(np.mean(gap <= 3.0)) if gap.size else float("nan")
        lines.append(
            f"| {method} | {_percentiles(gap)} | {within1:.1f} % | {within3:.1f} % "
            f"| {np.median(ms):.2f} / {np.percentile(ms, 99):.2f} |"
        )
    counts = collections.Counter(result.chosen)
    lines.append("")
    lines.append(
        "auto chose: " + ", ".join(f"{name} {counts[name]}" for name in ("dosp", "rzf", "refined"))
    )
    ends = collections.Counter(result.stopped)
    lines.append("auto stopped: " + ", ".join(f"{k} {v}" for k, v in sorted(ends.items())))
    fast = (result.power_db["dosp"] - result.mrt_db) >= -FAST_PATH_DB
    if np.any(fast):
        dosp_ms = np.median(result.times_ms["dosp"][fast], axis=1)
        auto_ms = np.median(result.times_ms["auto"][fast], axis=1)
        ratio = float(np.median(auto_ms / dosp_ms))
        lines.append(
            f"fast path (DoSP within {FAST_PATH_DB:g} dB of MRT, {int(fast.sum())} positions): "
            f"auto / DoSP time, median of the per-position ratios {ratio:.2f}, "
            f"of the sums {auto_ms.sum() / dosp_ms.sum():.2f}"
        )
    return lines


def main(argv: list[str] | None = None) -> None:
    """Measure every case and print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="6 x 6 grids, 2 repeats")
    parser.add_argument("--side", type=int, default=11, help="grid side (positions per axis)")
    parser.add_argument("--repeats", type=int, default=4, help="timed calls per method and user")
    parser.add_argument("--cache", type=Path, default=ROOT / "out" / "auto_gap")
    parser.add_argument("--no-cache", action="store_true", help="recompute every optimum")
    parser.add_argument(
        "--budget-ms",
        type=float,
        default=None,
        help=f"auto's time budget (default {1e3 * auto.DEFAULT_BUDGET_S:g} ms, the registry's); "
        "a large one shows what the refinement gives unhurried",
    )
    parser.add_argument("--case", default="", help="only the cases whose name contains this")
    args = parser.parse_args(argv)
    side, repeats = (6, 2) if args.quick else (args.side, args.repeats)
    cache_dir = None if args.no_cache else args.cache
    load = os.getloadavg()[0]
    budget_s = None if args.budget_ms is None else args.budget_ms * 1e-3
    flags = (" --quick" if args.quick else "") + (
        f" --budget-ms {args.budget_ms:g}" if args.budget_ms is not None else ""
    )
    lines = [
        f"`python -m bench.auto_gap{flags}`, "
        f"{time.strftime('%Y-%m-%d')}, grids of {side} x {side}, {repeats} timed calls per "
        f"method and position, one BLAS thread; load average {load:.1f} at the start",
        "",
    ]
    with threadpool_limits(1):
        for case in (c for c in cases() if args.case in c.name):
            lines += [*report(measure(case, side, repeats, cache_dir, budget_s)), ""]
    lines.append(f"load average {os.getloadavg()[0]:.1f} at the end")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
