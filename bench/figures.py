"""The paper's Figs. 2-6 as PNG files, measured on this machine.

Run: ``python -m bench.figures --out docs/figures [--fig 2 3 4 5 6] [--users 36000]``

- Fig. 2: singular values of ``A`` (all N, from the full SVD), with ``sigma_th``.
- Fig. 3: max LER power against the number ``k`` of basis vectors kept, with
  ``t`` and ``k_opt``.
- Fig. 4: beam patterns (dB) of DoSP, RZF and the exact optimum around the AP,
  the LER (outline) and the user (dot).
- Fig. 5: achievable user power against the user position for DoSP, RZF and
  ``auto`` (one column each, batched over users), for the paper's 25 m^2 LER
  and a 4 m^2 one (``[900, 1100] x [-100, 100]`` wavelengths, sampled every 2
  wavelengths, same threshold).
- Fig. 6: max power inside the LER on the lambda/4 grid against ``t`` for the
  three methods, with the ``t`` line.

``--fig 7 8 9`` draws :mod:`bench.scenes`' figures (a band, a 3-D room with a planar
array, absolute exposure in W/m^2) into the same directory.

The exact optimum is drawn only when ``"optimal"`` is registered in
:data:`nearfield.solvers.SOLVERS`. Each figure's wall time is printed and
written, with Fig. 6's numbers, to ``DIR/figures.md``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Rectangle as RectanglePatch
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from bench import scenes
from bench._common import PAPER_USER_WL, ROOT, paper_basis
from nearfield.basis import LerBasis
from nearfield.decompose import build_basis
from nearfield.geometry import Rectangle
from nearfield.parallel import default_threads
from nearfield.pattern import max_power_on_grid, power_map
from nearfield.solvers import SOLVERS, prepare, solve, solve_many
from nearfield.solvers.dosp import max_ler_power_by_k
from nearfield.steering import steering_matrix, steering_vector
from precoder.config import LerSite

SMALL_LER = Rectangle(900.0, 1100.0, -100.0, 100.0)
SMALL_LER_STEP_WL = 2.0
FINE_STEP_WL = 0.25
DPI = 130
METHOD_STYLE = {
    "dosp": ("DoSP", "tab:blue", "o"),
    "rzf": ("RZF", "tab:green", "s"),
    "optimal": ("Optimal (P2)", "tab:orange", "^"),
    "auto": ("auto", "tab:purple", "D"),
}


def _methods() -> list[str]:
    return [m for m in ("dosp", "rzf", "optimal") if m in SOLVERS]


def _db(power: np.ndarray, floor_db: float = -300.0) -> np.ndarray:
    return np.maximum(10 * np.log10(np.maximum(power, 1e-300)), floor_db)


def _outline(ax, region: Rectangle, **kwargs) -> None:
    (x0, x1), (y0, y1) = region.bounds[:2]
    ax.add_patch(RectanglePatch((x0, y0), x1 - x0, y1 - y0, fill=False, lw=1.5, **kwargs))


def _array_line(ax, elements: np.ndarray) -> None:
    ax.plot(elements[:, 0], elements[:, 1], color="white", lw=3, solid_capstyle="butt")
    ax.plot(elements[:, 0], elements[:, 1], color="black", lw=1.2, label="AP (ULA)")


def fig2_singular_values(site: LerSite, basis: LerBasis, out: Path) -> str:
    """Fig. 2: every singular value of ``A`` (full SVD), normalised to ``sigma_1``."""
    A = steering_matrix(site.array.positions_wl, site.points_wl)
    sigma = np.linalg.svd(A, compute_uv=False)
    rel = sigma / sigma[0]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.semilogy(np.arange(1, rel.size + 1), rel, color="tab:blue", lw=1.5)
    ax.axhline(
        basis.sigma_rel_threshold,
        color="tab:red",
        ls="--",
        lw=1,
        label=r"$\sigma_{th} = 10^{-10}\sigma_1$",
    )
    ax.axvline(basis.rank, color="gray", ls=":", lw=1, label=f"r = {basis.rank} kept")
    ax.set_xlabel("index j of the singular value")
    ax.set_ylabel(r"$\sigma_j / \sigma_1$")
    ax.set_title(f"Fig. 2: singular values of A (N = {A.shape[0]}, Q = {A.shape[1]})")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "fig2_singular_values.png", dpi=DPI)
    plt.close(fig)
    share = 100 * np.count_nonzero(rel <= basis.sigma_rel_threshold) / rel.size
    return f"{share:.1f} % of the {rel.size} singular values are below sigma_th; r = {basis.rank}"


def fig3_power_vs_k(site: LerSite, basis: LerBasis, out: Path) -> str:
    """Fig. 3: ``max_q |w_k^H a_q|^2`` against ``k``, with ``t`` and ``k_opt``."""
    a_us = steering_vector(site.array.positions_wl, PAPER_USER_WL)
    t = site.threshold_linear
    power = max_ler_power_by_k(basis, a_us)
    k_opt = solve("dosp", basis, a_us, t).k
    ks = np.arange(power.size)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.plot(ks, _db(power), color="tab:blue", lw=1.5, label=r"$\max_q |w_k^H a_q|^2$")
    ax.axhline(
        site.threshold_db, color="tab:red", ls="--", lw=1, label=f"t = {site.threshold_db:g} dB"
    )
    ax.axvline(k_opt, color="black", ls=":", lw=1, label=f"$k_{{opt}}$ = {k_opt}")
    ax.plot([k_opt], [_db(power[k_opt : k_opt + 1])[0]], "ko")
    ax.set_xlabel("k (number of basis vectors in S)")
    ax.set_ylabel("max power on the LER samples (dB rel. MRT)")
    ax.set_title(f"Fig. 3: DoSP, user {PAPER_USER_WL}, $k_{{init}}$ = r = {basis.rank}")
    ax.set_ylim(max(float(_db(power).min()) - 5, -200), 5)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "fig3_power_vs_k.png", dpi=DPI)
    plt.close(fig)
    return f"k_opt = {k_opt}, max LER power there {_db(power[k_opt : k_opt + 1])[0]:.2f} dB"


def fig4_beam_patterns(site: LerSite, basis: LerBasis, out: Path, step_wl: float) -> str:
    """Fig. 4: beam patterns of each method around the AP, the LER and the user."""
    elements = site.array.positions_wl
    a_us = steering_vector(elements, PAPER_USER_WL)
    t = site.threshold_linear
    methods = _methods()
    xs = np.arange(step_wl, 3000.0 + step_wl / 2, step_wl)
    ys = np.arange(-1000.0, 1000.0 + step_wl / 2, step_wl)
    weights = [solve(m, basis, a_us, t).weights for m in tqdm(methods, desc="Fig. 4 solves")]
    maps = [power_map(w, elements, xs, ys) for w in tqdm(weights, desc="Fig. 4 maps")]
    fig, axes = plt.subplots(1, len(methods), figsize=(5.6 * len(methods), 4.4), squeeze=False)
    extent = (xs[0] - step_wl / 2, xs[-1] + step_wl / 2, ys[0] - step_wl / 2, ys[-1] + step_wl / 2)
    image = None
    for ax, method, pattern in zip(axes[0], methods, maps, strict=True):
        image = ax.imshow(
            _db(pattern),
            origin="lower",
            extent=extent,
            cmap="viridis",
            vmin=-100,
            vmax=0,
            aspect="equal",
            interpolation="nearest",
        )
        _outline(ax, site.region.shapes[0], edgecolor="black")
        ax.plot(*PAPER_USER_WL, "ko", ms=5, label="user")
        _array_line(ax, elements)
        ax.set_title(METHOD_STYLE[method][0])
        ax.set_xlabel("x (wavelengths)")
    axes[0, 0].set_ylabel("y (wavelengths)")
    assert image is not None
    fig.colorbar(image, ax=axes[0].tolist(), label="P(r) (dB rel. MRT)", shrink=0.9)
    fig.suptitle("Fig. 4: beam patterns; LER outlined, user as the dot, AP on the y axis")
    fig.savefig(out / "fig4_beam_patterns.png", dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    missing = "" if "optimal" in methods else " (optimal not registered: not drawn)"
    return f"{len(methods)} maps of {xs.size} x {ys.size} points{missing}"


def _achievable_power(
    basis: LerBasis,
    elements: np.ndarray,
    xs: np.ndarray,
    ys: np.ndarray,
    t: float,
    label: str,
    method: str = "dosp",
) -> np.ndarray:
    """Return ``method``'s certified user power on the user grid, shape ``(ny, nx)``.

    Batched through :func:`nearfield.solvers.solve_many` (DoSP vectorised,
    the others one user at a time on each thread).
    """
    grid_x, grid_y = np.meshgrid(xs, ys)
    users = np.column_stack([grid_x.ravel(), grid_y.ravel()])
    power = np.empty(users.shape[0])
    chunk = 2048
    chunks = range(0, users.shape[0], chunk)
    for start in tqdm(chunks, desc=f"Fig. 5 {label} {method}", unit="chunk"):
        a_users = steering_matrix(elements, users[start : start + chunk], order="F")
        for i, p in enumerate(solve_many(method, basis, a_users, t, threads=default_threads())):
            power[start + i] = p.user_power
    return power.reshape(ys.size, xs.size)


#: Fig. 5's columns: DoSP (the paper's), RZF and auto, where registered.
FIG5_METHODS = ("dosp", "rzf", "auto")
#: Fig. 5's colour scale reaches this far below t, so that DoSP's cliff shows.
FIG5_DEPTH_DB = 50.0


def fig5_achievable_power(site: LerSite, basis: LerBasis, out: Path, n_users: int) -> str:
    """Fig. 5: achievable user power against the user position, two LER sizes, per method.

    One row per LER (the paper's 25 m^2 and a 4 m^2 one), one column per
    method of :data:`FIG5_METHODS`: DoSP's wedge of lost users between the
    array and the LER is its projection's, not the geometry's, as the RZF
    and ``auto`` columns show. ``n_users`` positions in all, on the same
    grid for every panel.
    """
    elements = site.array.positions_wl
    t = site.threshold_linear
    methods = [m for m in FIG5_METHODS if m in SOLVERS]
    # 900 wavelengths from the AP the beams are about twice as narrow as at 2000: sample the
    # small LER at 2 wavelengths (Q = 10201, as the paper's), not 5, or it leaks between samples.
    small_points = SMALL_LER.sample(SMALL_LER_STEP_WL)
    small_basis = build_basis(elements, small_points)
    prepare(small_basis)
    prepare(basis)
    side = max(int(np.sqrt(n_users / (2 * len(methods)))), 10)
    cases = [
        ("25 m²", site.region.shapes[0], basis, (10.0, 3500.0), (-1500.0, 2000.0)),
        ("4 m²", SMALL_LER, small_basis, (10.0, 2000.0), (-1000.0, 1000.0)),
    ]
    fig, axes = plt.subplots(
        2, len(methods), figsize=(5.0 * len(methods) + 1.5, 9.4), squeeze=False
    )
    seconds = dict.fromkeys(methods, 0.0)
    image = None
    for row, (label, region, ler_basis, (x0, x1), (y0, y1)) in enumerate(cases):
        xs, ys = np.linspace(x0, x1, side), np.linspace(y0, y1, side)
        for ax, method in zip(axes[row], methods, strict=True):
            start = time.perf_counter()
            power = _achievable_power(ler_basis, elements, xs, ys, t, label, method)
            seconds[method] += time.perf_counter() - start
            image = ax.imshow(
                _db(power),
                origin="lower",
                extent=(x0, x1, y0, y1),
                cmap="viridis",
                vmin=site.threshold_db - FIG5_DEPTH_DB,
                vmax=0,
                aspect="equal",
                interpolation="nearest",
            )
            # Where the user power does not exceed t (the methods' warnings say so).
            ax.contour(
                xs, ys, _db(power), levels=[site.threshold_db], colors="white",
                linewidths=0.8, linestyles="--",
            )  # fmt: skip
            _outline(ax, region, edgecolor="black")
            _array_line(ax, elements)
            ax.set_title(f"{METHOD_STYLE[method][0]}, LER of {label} (r = {ler_basis.rank})")
            ax.set_xlabel("user x (wavelengths)")
        axes[row, 0].set_ylabel("user y (wavelengths)")
    assert image is not None
    bar = fig.colorbar(
        image, ax=axes.ravel().tolist(), label=r"achievable $P_{us}$ (dB rel. MRT)", shrink=0.8
    )
    bar.ax.axhline(site.threshold_db, color="white", lw=1.5, ls="--")
    fig.suptitle(
        f"Fig. 5: achievable user power, t = {site.threshold_db:g} dB (white dashes: "
        f"$P_{{us}}$ = t; darkest: {FIG5_DEPTH_DB:g} dB below t or less); LER outlined, AP on "
        f"the y axis"
    )
    fig.savefig(out / "fig5_achievable_power.png", dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    count = 2 * side * side
    timing = ", ".join(f"{m} {1e3 * seconds[m] / count:.3f}" for m in methods)
    return (
        f"{count} user positions per method (two grids of {side} x {side}), batched, incl. "
        f"steering and certificate, ms per user: {timing}"
    )


def fig6_fine_grid_vs_t(
    site: LerSite, basis: LerBasis, out: Path, thresholds_db: list[float]
) -> tuple[str, str]:
    """Fig. 6: max power on the lambda/4 grid of the LER against ``t``, per method."""
    elements = site.array.positions_wl
    a_us = steering_vector(elements, PAPER_USER_WL)
    methods = _methods()
    peaks = {m: [] for m in methods}
    for threshold_db in tqdm(thresholds_db, desc="Fig. 6 thresholds"):
        t = 10 ** (threshold_db / 10)
        weights = np.stack([solve(m, basis, a_us, t).weights for m in methods])
        grid = max_power_on_grid(weights, elements, site.region, FINE_STEP_WL)
        for m, p in zip(methods, grid.max_power_db, strict=True):
            peaks[m].append(float(p))
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    ts = np.asarray(thresholds_db)
    ax.plot(ts, ts, color="tab:red", lw=2.5, ls="--", zorder=5, label="t (threshold)")
    ax.plot(ts, ts + 10, color="tab:red", lw=0.8, ls=":", label=r"$\alpha$ = 10 t")
    for m in methods:
        name, color, marker = METHOD_STYLE[m]
        ax.plot(ts, peaks[m], color=color, marker=marker, lw=1.2, label=name)
    ax.set_xlabel("threshold t (dB rel. MRT)")
    ax.set_ylabel("max power in the LER on the λ/4 grid (dB)")
    ax.set_title(f"Fig. 6: {2001 * 2001:,} points at Δc = λ/4, user {PAPER_USER_WL}")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "fig6_fine_grid_vs_t.png", dpi=DPI)
    plt.close(fig)
    header = "| t (dB) | " + " | ".join(METHOD_STYLE[m][0] for m in methods) + " |"
    rule = "|---|" + "---|" * len(methods)
    rows = [
        f"| {t:g} | " + " | ".join(f"{peaks[m][i]:.2f}" for m in methods) + " |"
        for i, t in enumerate(thresholds_db)
    ]
    at80 = ", ".join(
        f"{METHOD_STYLE[m][0]} {peaks[m][thresholds_db.index(-80.0)]:.2f} dB"
        for m in methods
        if -80.0 in thresholds_db
    )
    return f"at t = -80 dB: {at80}", "\n".join([header, rule, *rows])


def main(argv: list[str] | None = None) -> None:
    """Draw the requested figures and report their timings."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "figures")
    parser.add_argument(
        "--fig",
        type=int,
        nargs="+",
        default=[2, 3, 4, 5, 6],
        choices=[2, 3, 4, 5, 6, *scenes.FIGURES],
        help="the paper's Figs. 2-6; 7-9 are bench.scenes' (band, 3-D room, absolute exposure)",
    )
    parser.add_argument(
        "--users", type=int, default=36_000, help="Fig. 5 user positions in all (all panels)"
    )
    parser.add_argument("--map-step", type=float, default=2.5, help="Fig. 4 map step (wavelengths)")
    parser.add_argument(
        "--thresholds",
        type=float,
        nargs="+",
        default=[-100, -95, -90, -85, -80, -75, -70, -65, -60],
        help="Fig. 6 thresholds (dB)",
    )
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    extra = [n for n in args.fig if n in scenes.FIGURES]
    if extra:
        scenes.main(["--out", str(args.out), "--fig", *map(str, extra)])
    args.fig = [n for n in args.fig if n not in scenes.FIGURES]
    if not args.fig:
        return
    site, basis = paper_basis()
    thresholds = [float(t) for t in args.thresholds]
    jobs: dict[int, Callable[[], str | tuple[str, str]]] = {
        2: lambda: fig2_singular_values(site, basis, args.out),
        3: lambda: fig3_power_vs_k(site, basis, args.out),
        4: lambda: fig4_beam_patterns(site, basis, args.out, args.map_step),
        5: lambda: fig5_achievable_power(site, basis, args.out, args.users),
        6: lambda: fig6_fine_grid_vs_t(site, basis, args.out, thresholds),
    }
    lines = ["# Figures: timings and numbers", "", f"Methods drawn: {', '.join(_methods())}.", ""]
    tables = []
    for number in args.fig:
        start = time.perf_counter()
        # One BLAS thread: threaded OpenBLAS is many times slower on shared cores.
        with threadpool_limits(1):
            result = jobs[number]()
        elapsed = time.perf_counter() - start
        summary, table = result if isinstance(result, tuple) else (result, None)
        line = f"Fig. {number}: {elapsed:.1f} s; {summary}"
        print(line)
        lines.append(f"- {line}")
        if table:
            tables.append(f"\n## Fig. 6: max power on the λ/4 grid (dB)\n\n{table}\n")
    note = "\nTimings on a 2-core machine shared with other jobs (noisy).\n"
    (args.out / "figures.md").write_text(
        "\n".join(lines) + "\n" + "".join(tables) + note, encoding="utf-8"
    )
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
