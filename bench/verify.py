"""Fine-grid check of precoders: the max power inside an LER on a grid finer than its samples.

Run: ``python -m bench.verify [--config config/paper.yaml] [--ler room-a] [--user 2200 -200 [Z]]
[--method dosp rzf ...] [--step 0.25] [--threshold-db -80] [--path auto|fft|direct]
[--frequencies 129] [--slices 3]``

Builds the LER's basis, solves each method for the user, and evaluates every
``w`` at once on the LER's grid of step ``--step`` (in the AP's unit, like the
config's ``sampling_step``; default lambda/4) with
:func:`nearfield.pattern.max_power_on_grid`. For an access point with a band,
the grid is evaluated at ``--frequencies`` evenly spaced frequencies over the
whole band (default the larger of 129 and four per interval between the
basis' nodes), so the guarantee is checked between the frequencies the basis
was built from too. A volume (box, prism) is checked on ``--slices``
horizontal slices (default 3: its bottom, middle and top). Powers are in the
LER's unit: dB relative to MRT, or dBW/m^2 with spherical propagation.

Prints, per method, the certified maximum on the LER's samples (and band) and
the maximum found on the fine grid, with where and at which frequency.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench._common import PAPER_CONFIG, PAPER_USER_WL
from nearfield.decompose import build_basis
from nearfield.geometry import Box, Prism, RegionUnion
from nearfield.pattern import max_power_on_grid
from nearfield.solvers import SOLVERS, solve
from nearfield.units import db_to_linear, linear_to_db
from precoder.config import LerSite, load_config, resolve_lers

MIN_BAND_FREQUENCIES = 129


def slice_heights(site: LerSite, count: int) -> list[float] | None:
    """Return the heights (wavelengths) the LER's volumes are checked on, or None if flat."""
    shapes = site.region.shapes if isinstance(site.region, RegionUnion) else (site.region,)
    volumes = [s for s in shapes if isinstance(s, Box | Prism)]
    if not volumes:
        return None
    heights: set[float] = set()
    for shape in volumes:
        z0, z1 = (float(v) for v in shape.bounds[2])
        heights.update(
            np.linspace(z0, z1, max(count, 1)).tolist() if count > 1 else [0.5 * (z0 + z1)]
        )
    return sorted(heights)


def band_frequencies(site: LerSite, count: int | None) -> np.ndarray:
    """Return the ``f / fc`` checked: the carrier, or an even grid over the band."""
    band = site.radio.band
    if band is None:
        return np.ones(1)
    if count is None:
        count = max(MIN_BAND_FREQUENCIES, 4 * (int(band.nodes) - 1) + 1)
    return band.dense_ratios(count)


def main(argv: list[str] | None = None) -> None:
    """Print the fine-grid maxima of the requested methods."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=PAPER_CONFIG)
    parser.add_argument("--ler", default=None, help="LER id (default: the first of the config)")
    parser.add_argument(
        "--user", type=float, nargs="+", default=list(PAPER_USER_WL), help="x y [z], AP unit"
    )
    parser.add_argument(
        "--method", nargs="+", default=["dosp", "rzf"], help=f"of {sorted(SOLVERS)}"
    )
    parser.add_argument("--step", type=float, default=None, help="grid step (default lambda/4)")
    parser.add_argument("--threshold-db", type=float, default=None)
    parser.add_argument("--path", choices=["auto", "fft", "direct"], default="auto")
    parser.add_argument(
        "--frequencies", type=int, default=None, help="frequencies checked over a band"
    )
    parser.add_argument("--slices", type=int, default=3, help="horizontal slices of a volume")
    args = parser.parse_args(argv)

    sites = resolve_lers(load_config(args.config))
    site = sites[args.ler] if args.ler else next(iter(sites.values()))
    scale = site.wavelengths_per_unit
    step_wl = args.step * scale if args.step is not None else 0.25
    threshold_db = site.threshold_db if args.threshold_db is None else args.threshold_db
    unit = "dBW/m^2" if site.absolute else "dB"
    start = time.perf_counter()
    basis = build_basis(site.radio, site.points_wl)
    print(
        f"{site.ler_id}: basis rank {basis.rank} over {basis.n_frequencies} frequencies built "
        f"in {time.perf_counter() - start:.1f} s"
    )
    user_wl = np.asarray(args.user + [0.0] * (3 - len(args.user))) * scale
    a_us = basis.steering_vector(user_wl)
    t = db_to_linear(threshold_db) / basis.power_scale
    precoders = [solve(m, basis, a_us, t) for m in args.method]
    weights = np.stack([p.weights for p in precoders])
    ratios = band_frequencies(site, args.frequencies)
    heights = slice_heights(site, args.slices)
    best = np.full(len(precoders), -np.inf)
    where = np.zeros((len(precoders), 3))
    at = np.ones(len(precoders))
    points = 0
    start = time.perf_counter()
    with tqdm(desc=f"grid step {step_wl:g} wl", unit="pt", unit_scale=True) as bar:
        for ratio in ratios:
            result = max_power_on_grid(
                weights,
                site.radio,
                site.region,
                step_wl,
                method=args.path,
                progress=bar.update,
                frequency_ratio=float(ratio),
                z_levels=heights,
            )
            better = result.max_power > best
            best[better] = result.max_power[better]
            where[better] = result.argmax_wl[better]
            at[better] = ratio
            points += result.n_points
    elapsed = time.perf_counter() - start
    span = "" if ratios.size == 1 else f" x {ratios.size} frequencies over the band"
    slices = "" if heights is None else f" ({len(heights)} slices of its volumes)"
    print(
        f"{points // ratios.size:,} grid points{slices}{span}, {len(precoders)} w, path "
        f"{result.method}: {elapsed:.2f} s; threshold {threshold_db:.2f} {unit}"
    )
    print(
        f"{'method':<16}{'user':>12}{'samples':>12}{'grid':>10}  argmax (wavelengths), f/fc"
        f"   [{unit}]"
    )
    for p, peak, point, ratio in zip(precoders, best, where, at, strict=True):
        print(
            f"{p.method:<16}{linear_to_db(p.user_power * basis.power_scale):>12.2f}"
            f"{linear_to_db(p.max_ler_power * basis.power_scale):>12.2f}"
            f"{linear_to_db(float(peak)):>10.2f}  ({point[0]:.2f}, {point[1]:.2f}, "
            f"{point[2]:.2f}), {ratio:.5f}"
        )


if __name__ == "__main__":
    main()
