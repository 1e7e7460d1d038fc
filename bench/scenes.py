"""Figures of the scenarios beyond the paper's: a band, a 3-D room, absolute exposure.

Run: ``python -m bench.scenes --out docs/figures [--fig 7 8 9]`` (or ``python -m
bench.figures --fig 7 8 9``).

- Fig. 7 (``config/paper-wideband.yaml``): the paper's scenario over a 400 MHz band at
  30 GHz. Max power over the LER's samples against frequency for the narrowband DoSP
  ``w`` (today's, certified at the carrier only) and the wideband one (certified over
  the band), with ``t``; and the user's power against frequency for both.
- Fig. 8 (``config/office-3d.yaml``): a 32 x 32 planar array on a wall at 28 GHz and a
  desk volume: the DoSP beam's power on a horizontal slice through the user and on a
  vertical one through the LER, LER outlined, array and user marked.
- Fig. 9 (``config/ward-28ghz.yaml``): power density (dBW/m^2) in a ward, 1 W radiated,
  the bed held below 10 mW/m^2: a horizontal slice through the bed and a vertical one
  through the user, with the limit's contour.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Rectangle as RectanglePatch
from threadpoolctl import threadpool_limits

from bench._common import ROOT
from nearfield.basis import LerBasis
from nearfield.decompose import build_basis
from nearfield.pattern import max_power_on_grid, power_map, received_power
from nearfield.solvers import solve
from precoder.config import LerSite, load_config, resolve_lers

DPI = 110
WIDEBAND_CONFIG = ROOT / "config" / "paper-wideband.yaml"
NARROWBAND_CONFIG = ROOT / "config" / "paper.yaml"
OFFICE_CONFIG = ROOT / "config" / "office-3d.yaml"
WARD_CONFIG = ROOT / "config" / "ward-28ghz.yaml"
PAPER_USER_WL = (2200.0, -200.0)
OFFICE_USER_M = (3.2, 1.3, 1.2)
WARD_USER_M = (3.0, -1.5, 1.0)


def _db(power: np.ndarray) -> np.ndarray:
    return 10 * np.log10(np.maximum(power, 1e-300))


def _site_and_basis(config: Path) -> tuple[LerSite, LerBasis]:
    site = next(iter(resolve_lers(load_config(config)).values()))
    start = time.perf_counter()
    basis = build_basis(site.radio, site.points_wl)
    print(
        f"{site.ler_id}: N={basis.n_elements} Q={basis.n_samples} x {basis.n_frequencies} "
        f"frequencies, rank {basis.rank}, built in {time.perf_counter() - start:.1f} s"
    )
    return site, basis


def fig7_wideband(out: Path, frequencies: int = 161) -> str:
    """Fig. 7: max LER power and user power against frequency, narrowband vs wideband w."""
    wide_site, wide = _site_and_basis(WIDEBAND_CONFIG)
    _, narrow = _site_and_basis(NARROWBAND_CONFIG)
    t = wide_site.threshold_linear
    band = wide.radio.band
    assert band is not None
    assert wide_site.frequency_hz is not None
    ratios = band.dense_ratios(frequencies)
    curves = {}
    for name, basis in (("narrowband w (certified at fc)", narrow), ("wideband w", wide)):
        p = solve("dosp", basis, basis.steering_vector(PAPER_USER_WL), t)
        ler = np.array(
            [
                max_power_on_grid(
                    p.weights, wide.radio, wide_site.region, wide_site.sampling_step_wl,
                    frequency_ratio=float(f),
                ).max_power[0]
                for f in ratios
            ]
        )  # fmt: skip
        user = np.array(
            [
                received_power(p.weights, wide.radio, [[*PAPER_USER_WL, 0.0]], frequency_ratio=f)[0]
                for f in ratios
            ]
        )
        curves[name] = (ler, user, p)
    ghz = ratios * wide_site.frequency_hz / 1e9
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7.5, 6.5), sharex=True)
    for (name, (ler, user, p)), colour in zip(curves.items(), ("tab:red", "tab:blue"), strict=True):
        top.plot(ghz, _db(ler), color=colour, label=f"{name}, k = {p.k}")
        bottom.plot(ghz, 100 * user, color=colour, label=name)
    top.axhline(10 * np.log10(t), color="black", ls="--", label=f"t = {10 * np.log10(t):g} dB")
    nodes = band.node_ratios() * wide_site.frequency_hz / 1e9
    top.plot(nodes, np.full(nodes.size, 10 * np.log10(t) - 25), "|", color="tab:blue", ms=8,
             label=f"the {nodes.size} frequencies of the wideband basis")  # fmt: skip
    top.set_ylabel("max power on the LER samples (dB)")
    top.set_title("Fig. 7: paper's scenario over 400 MHz at 30 GHz, user (2200, -200) λ")
    top.legend(fontsize=8, loc="upper center")
    top.grid(True, alpha=0.3)
    bottom.set_ylabel("user power (% of MRT at fc)")
    bottom.set_xlabel("frequency (GHz)")
    bottom.grid(True, alpha=0.3)
    bottom.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "fig7_wideband.png", dpi=DPI)
    plt.close(fig)
    (narrow_ler, _, _), (wide_ler, wide_user, wide_p) = curves.values()
    return (
        f"{frequencies} frequencies; max LER power over the band: narrowband w "
        f"{_db(narrow_ler.max()):.1f} dB, wideband w {_db(wide_ler.max()):.2f} dB (certified "
        f"{10 * np.log10(wide_p.max_ler_power):.2f} dB, t = {10 * np.log10(t):g} dB); wideband "
        f"user power {100 * wide_p.user_power:.2f} % at fc, {100 * wide_user.min():.1f}-"
        f"{100 * wide_user.max():.1f} % over the band"
    )


def _outline(ax, bounds: np.ndarray, axes: tuple[int, int], scale: float, **kwargs) -> None:
    (u0, u1), (v0, v1) = bounds[axes[0]] / scale, bounds[axes[1]] / scale
    ax.add_patch(RectanglePatch((u0, v0), u1 - u0, v1 - v0, fill=False, lw=1.5, **kwargs))


def _slice_pair(
    site: LerSite,
    basis: LerBasis,
    weights: np.ndarray,
    user_wl: np.ndarray,
    out_file: Path,
    title: str,
    unit_label: str,
    limit_db: float | None,
    vmin: float,
) -> tuple[float, float]:
    """Draw a horizontal slice through the user and a vertical one (y = const) through the LER."""
    scale = site.wavelengths_per_unit
    elements_wl = site.array.positions_wl
    margin = 0.1 * float(
        np.ptp(np.vstack([site.region.bounds.T, user_wl, elements_wl]), axis=0).max()
    )
    lo = np.minimum(np.minimum(site.region.bounds[:, 0], user_wl), elements_wl.min(axis=0)) - margin
    hi = np.maximum(np.maximum(site.region.bounds[:, 1], user_wl), elements_wl.max(axis=0)) + margin
    nu, nv = 260, 200
    xs = np.linspace(elements_wl[:, 0].max() + 2.0, hi[0], nu)  # in front of the wall
    ys = np.linspace(lo[1], hi[1], nv)
    zs = np.linspace(min(lo[2], 0.0), hi[2], nv)
    ler_y = float(np.mean(site.region.bounds[1]))
    horizontal = power_map(weights, site.radio, xs, ys, plane="xy", offset_wl=float(user_wl[2]))
    vertical = power_map(weights, site.radio, xs, zs, plane="xz", offset_wl=ler_y)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    elements = site.array.positions_wl / scale
    peak = max(_db(horizontal).max(), _db(vertical).max())
    for ax, grid, (u, v), (ia, ib), label in (
        (axes[0], horizontal, (xs, ys), (0, 1), f"z = {user_wl[2] / scale:.2f} (through the user)"),
        (axes[1], vertical, (xs, zs), (0, 2), f"y = {ler_y / scale:.2f} (through the LER)"),
    ):
        image = ax.imshow(
            _db(grid), origin="lower", aspect="auto", cmap="viridis", vmin=max(vmin, peak - 100),
            vmax=peak, extent=(u[0] / scale, u[-1] / scale, v[0] / scale, v[-1] / scale),
        )  # fmt: skip
        if limit_db is not None:
            ax.contour(u / scale, v / scale, _db(grid), levels=[limit_db], colors="white",
                       linewidths=0.8)  # fmt: skip
        _outline(ax, site.region.bounds, (ia, ib), scale, edgecolor="red")
        ax.plot(elements[:, ia], elements[:, ib], "s", color="white", ms=1.5)
        on_slice = (ia, ib) == (0, 1) or abs(float(user_wl[1]) - ler_y) < 1.0
        ax.plot(
            user_wl[ia] / scale, user_wl[ib] / scale, "o", ms=6, mec="red",
            color="red" if on_slice else "none", label="user" if on_slice else "user (projected)",
        )  # fmt: skip
        ax.legend(loc="upper right", fontsize=8)
        ax.set_title(label)
        ax.set_xlabel(f"{'xyz'[ia]} ({site.unit})")
        ax.set_ylabel(f"{'xyz'[ib]} ({site.unit})")
        fig.colorbar(image, ax=ax, label=unit_label)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_file, dpi=DPI)
    plt.close(fig)
    return float(_db(horizontal).max()), float(_db(vertical).max())


def fig8_room_3d(out: Path) -> str:
    """Fig. 8: a planar array's DoSP beam on two slices of a 3-D room."""
    site, basis = _site_and_basis(OFFICE_CONFIG)
    user_wl = np.asarray(OFFICE_USER_M) * site.wavelengths_per_unit
    p = solve("dosp", basis, basis.steering_vector(user_wl), site.threshold_linear)
    _slice_pair(
        site, basis, p.weights, user_wl, out / "fig8_room_3d.png",
        f"Fig. 8: 32 x 32 panel at 28 GHz, desk volume (red), user {OFFICE_USER_M} m: DoSP "
        f"k = {p.k} of {basis.rank}, {100 * p.user_power:.1f} % of MRT",
        "power (dB rel. MRT at the user)", None, -150,
    )  # fmt: skip
    return (
        f"N={basis.n_elements}, Q={basis.n_samples}, rank {basis.rank}; DoSP user power "
        f"{100 * p.user_power:.1f} % of MRT, certified max on the desk "
        f"{10 * np.log10(p.max_ler_power):.1f} dB (t = {site.threshold_db:g} dB)"
    )


def fig9_absolute(out: Path) -> str:
    """Fig. 9: power density in W/m^2 around a ward's bed, with the limit contour."""
    site, basis = _site_and_basis(WARD_CONFIG)
    user_wl = np.asarray(WARD_USER_M) * site.wavelengths_per_unit
    t = site.threshold_linear / basis.power_scale
    p = solve("dosp", basis, basis.steering_vector(user_wl), t)
    limit_db = site.threshold_db
    _slice_pair(
        site, basis, p.weights, user_wl, out / "fig9_ward_density.png",
        f"Fig. 9: 28 GHz panel, 1 W; bed (red) held below {site.threshold_linear * 1e3:g} "
        f"mW/m^2 (white contour: the limit); user {WARD_USER_M} m gets "
        f"{10 * np.log10(p.user_power * basis.power_scale):.1f} dBW/m^2",
        "power density (dBW/m^2)", limit_db, -90,
    )  # fmt: skip
    density = p.user_power * basis.power_scale
    return (
        f"user {density:.3g} W/m^2 ({10 * np.log10(density):.1f} dBW/m^2); certified max over "
        f"the bed {10 * np.log10(p.max_ler_power * basis.power_scale):.2f} dBW/m^2 (limit "
        f"{limit_db:g} dBW/m^2)"
    )


FIGURES = {7: fig7_wideband, 8: fig8_room_3d, 9: fig9_absolute}


def main(argv: list[str] | None = None) -> None:
    """Draw the requested figures and print their timings."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "figures")
    parser.add_argument("--fig", type=int, nargs="+", default=sorted(FIGURES), choices=FIGURES)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for number in args.fig:
        start = time.perf_counter()
        with threadpool_limits(1):
            summary = FIGURES[number](args.out)
        print(f"Fig. {number}: {time.perf_counter() - start:.1f} s; {summary}")


if __name__ == "__main__":
    main()
