"""Fine-grid check of precoders: the max power inside an LER on a grid finer than its samples.

Run: ``python -m bench.verify [--config config/paper.yaml] [--ler room-a] [--user 2200 -200]
[--method dosp rzf ...] [--step 0.25] [--threshold-db -80] [--path auto|fft|direct]``

Builds the LER's basis, solves each method for the user, and evaluates every
``w`` at once on the LER's grid of step ``--step`` (in the AP's unit, like the
config's ``sampling_step``; default lambda/4) with
:func:`nearfield.pattern.max_power_on_grid`. Prints the max power on the
LER's samples (the certificate) and on the fine grid, with where it occurs.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench._common import PAPER_CONFIG, PAPER_USER_WL
from nearfield.basis import build_basis
from nearfield.pattern import max_power_on_grid
from nearfield.solvers import SOLVERS, solve
from nearfield.steering import steering_vector
from nearfield.units import db_to_linear
from precoder.config import load_config, resolve_lers


def main(argv: list[str] | None = None) -> None:
    """Print the fine-grid maxima of the requested methods."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=PAPER_CONFIG)
    parser.add_argument("--ler", default=None, help="LER id (default: the first of the config)")
    parser.add_argument("--user", type=float, nargs=2, default=PAPER_USER_WL, metavar=("X", "Y"))
    parser.add_argument(
        "--method", nargs="+", default=["dosp", "rzf"], help=f"of {sorted(SOLVERS)}"
    )
    parser.add_argument("--step", type=float, default=None, help="grid step (default lambda/4)")
    parser.add_argument("--threshold-db", type=float, default=None)
    parser.add_argument("--path", choices=["auto", "fft", "direct"], default="auto")
    args = parser.parse_args(argv)

    sites = resolve_lers(load_config(args.config))
    site = sites[args.ler] if args.ler else next(iter(sites.values()))
    scale = site.wavelengths_per_unit
    step_wl = args.step * scale if args.step is not None else 0.25
    threshold_db = site.threshold_db if args.threshold_db is None else args.threshold_db
    t = db_to_linear(threshold_db)
    elements = site.array.positions_wl
    start = time.perf_counter()
    basis = build_basis(elements, site.points_wl)
    print(f"{site.ler_id}: basis rank {basis.rank} built in {time.perf_counter() - start:.1f} s")
    a_us = steering_vector(elements, np.asarray(args.user) * scale)
    precoders = [solve(m, basis, a_us, t) for m in args.method]
    weights = np.stack([p.weights for p in precoders])
    start = time.perf_counter()
    with tqdm(desc=f"grid step {step_wl:g} wl", unit="pt", unit_scale=True) as bar:
        result = max_power_on_grid(
            weights, elements, site.region, step_wl, method=args.path, progress=bar.update
        )
    elapsed = time.perf_counter() - start
    print(
        f"{result.n_points:,} grid points, {len(precoders)} w, path {result.method} "
        f"({result.dtype}): {elapsed:.2f} s; threshold {threshold_db:.2f} dB"
    )
    print(f"{'method':<16}{'user %MRT':>10}{'samples dB':>12}{'grid dB':>10}  argmax (wavelengths)")
    for p, peak_db, where in zip(precoders, result.max_power_db, result.argmax_wl, strict=True):
        print(
            f"{p.method:<16}{100 * p.user_power:>10.3f}{p.max_ler_power_db:>12.2f}"
            f"{peak_db:>10.2f}  ({where[0]:.2f}, {where[1]:.2f})"
        )


if __name__ == "__main__":
    main()
