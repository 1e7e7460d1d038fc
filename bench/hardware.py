"""Real hardware on the paper's scenario: quantisation, calibration, real-time cost.

Run: ``python -m bench.hardware [--users 40] [--draws 10000] [--timing 400]``

On the paper's LER (t = -80 dB), with the basis prebuilt:

1. the paper's user (2200, -200): rounding against the designed quantiser
   (``nearfield.solvers.hardware.emit_with_margin`` on DoSP) for 7, 6, 5 and 4 phase bits
   with 0.5 dB attenuator steps over 31 dB, and phase-only (``gain: fixed``):
   max LER power certified (``emitted_bound``) and true (``w^H A`` over the full
   steering matrix), user power (dB relative to MRT); then the same over
   ``--users`` random users served above -3 dB (median and worst);
2. a Monte Carlo of the calibration model (1 deg / 0.2 dB rms, confidence
   0.999) on the 6-bit answer: ``--draws`` realisations of the errors, the
   measured rate at which some LER sample exceeds the limit the bound was
   backed off to, against ``1 - confidence``, and the bound against the
   measured 99.9th percentile of the maximum;
3. the real-time cost of DoSP with hardware (``solve("dosp", ...)`` on the
   basis with the radio's hardware: steering vector, DoSP, quantiser,
   certificate of the emitted codes, calibration bound, margins) against DoSP
   without (the same call on the basis as built, its own certificate
   included), one BLAS thread, the same users, interleaved call by call in one
   process: medians and their ratio; then the hardware path's stages, and its floor
   (the products and compiled calls no implementation of this design avoids) against
   DoSP in the same loop.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from threadpoolctl import threadpool_limits

from bench._common import PAPER_USER_WL, ROOT, paper_basis, user_positions
from nearfield.basis import LerBasis, with_hardware
from nearfield.solvers import dosp, solve
from nearfield.solvers.hardware import (
    Emission,
    Hardware,
    calibration_bound,
    codes_bound,
    emit_with_margin,
    emitted_bound,
    emitted_weights,
    nearest_codes,
    prepare,
    quantise,
)
from nearfield.steering import steering_matrix
from nearfield.units import linear_to_db

GAIN = {"step_db": 0.5, "range_db": 31.0}
CALIBRATION = {"phase_rms_deg": 1.0, "gain_rms_db": 0.2}
#: The quantiser's first margin: DoSP asked for t - 3 dB (emit_with_margin's default).
MARGIN = 10.0 ** (-3.0 / 10.0)


def radios() -> list[tuple[str, Hardware]]:
    """Return the hardware compared: 7..4 bits with 0.5 dB steps, and 6-bit phase-only."""
    out = [(f"{bits}-bit + 0.5 dB", Hardware.from_dict({"phase_bits": bits, "gain": GAIN}))
           for bits in (7, 6, 5, 4)]  # fmt: skip
    out.append(("6-bit phase-only", Hardware.from_dict({"phase_bits": 6, "gain": "fixed"})))
    return out


def db(value: float) -> float:
    """Return ``value`` (linear) in dB."""
    return linear_to_db(value)


def rounded(basis: LerBasis, hw: Hardware, a_us: np.ndarray, t: float) -> np.ndarray:
    """Return what a radio emits for DoSP's weights at ``t`` by rounding each element, unit norm."""
    w = emitted_weights(hw, nearest_codes(hw, dosp.solve(basis, a_us, t).weights))
    return w / np.linalg.norm(w)


def designed(basis: LerBasis, hw: Hardware, a_us: np.ndarray, t: float) -> Emission:
    """Return the designed emission of DoSP for ``hw`` (margin grown until it fits)."""
    return emit_with_margin(
        basis, hw, lambda t_prime: dosp.solve(basis, a_us, t_prime).weights, t, a_us=a_us
    )


def quantisation_table(basis: LerBasis, A: np.ndarray, a_us: np.ndarray, t: float) -> None:
    """Print rounding against the design at the paper's user, certified and true maxima."""
    print(f"\n1. the paper's user {PAPER_USER_WL}, t = {db(t):.0f} dB")
    ideal = dosp.solve(basis, a_us, t).weights
    print(
        f"   ideal DoSP: max LER {db(np.max(np.abs(ideal.conj() @ A) ** 2)):.2f} dB, "
        f"user {db(abs(np.vdot(ideal, a_us)) ** 2):.3f} dB"
    )
    header = "   | hardware | method | max LER certified | max LER true | user power | margin |"
    print(header + "\n   |---|---|---|---|---|---|")
    for name, hw in radios():
        w = rounded(basis, hw, a_us, t)
        bound = emitted_bound(basis, w).power
        true = float(np.max(np.abs(w.conj() @ A) ** 2))
        user = abs(np.vdot(w, a_us)) ** 2
        print(f"   | {name} | rounded | {db(bound):.2f} dB | {db(true):.2f} dB | "
              f"{db(user):.3f} dB | - |")  # fmt: skip
        em = designed(basis, hw, a_us, t)
        true = float(np.max(np.abs(em.weights.conj() @ A) ** 2))
        note = "" if em.backoff == 1.0 else f" (backed off {-db(em.backoff):.2f} dB)"
        print(f"   | {name} | designed | {db(em.max_ler_power):.2f} dB | {db(true):.2f} dB | "
              f"{db(em.user_power):.3f} dB{note} | {em.margin_db:g} dB |")  # fmt: skip


def users_table(
    basis: LerBasis, A: np.ndarray, site_users: np.ndarray, t: float, count: int
) -> None:
    """Print the design's median and worst over random users DoSP serves above -3 dB."""
    chosen = []
    for u in site_users:
        a_us = basis.steering_vector(u)
        if db(abs(np.vdot(dosp.solve(basis, a_us, t).weights, a_us)) ** 2) > -3.0:
            chosen.append(a_us)
        if len(chosen) == count:
            break
    print(f"\n   over {len(chosen)} random users served above -3 dB by ideal DoSP:")
    print("   | hardware | method | max LER median / worst | user power median / worst |"
          " meets t | backed off |\n   |---|---|---|---|---|---|")  # fmt: skip
    for name, hw in radios():
        for method in ("rounded", "designed"):
            ler, user, backed = [], [], 0
            for a_us in chosen:
                if method == "rounded":
                    w = rounded(basis, hw, a_us, t)
                else:
                    em = designed(basis, hw, a_us, t)
                    w, backed = em.weights, backed + (em.backoff < 1.0)
                ler.append(float(np.max(np.abs(w.conj() @ A) ** 2)))
                user.append(abs(np.vdot(w, a_us)) ** 2)
            ler_db, user_db = np.array([db(v) for v in ler]), np.array([db(v) for v in user])
            print(
                f"   | {name} | {method} | {np.median(ler_db):.1f} / {ler_db.max():.1f} dB | "
                f"{np.median(user_db):.3f} / {user_db.min():.2f} dB | "
                f"{int(np.sum(ler_db <= db(t) + 1e-9))}/{len(chosen)} | "
                f"{backed if method == 'designed' else '-'} |"
            )


def calibration_monte_carlo(basis: LerBasis, a_us: np.ndarray, t: float, draws: int) -> None:
    """Print the calibration bound against a Monte Carlo of the error model on one answer."""
    hw = Hardware.from_dict(
        {"phase_bits": 6, "gain": GAIN, "calibration": CALIBRATION, "confidence": 0.999}
    )
    em = designed(basis, hw, a_us, t)
    full = em.weights / np.sqrt(em.backoff)
    bound = calibration_bound(basis, hw, full, emitted_bound(basis, full).node_amplitude)
    print(f"\n2. calibration {CALIBRATION}, confidence {hw.confidence}: {draws} draws")
    print(f"   floor {db(em.floor):.2f} dB; bound at full power {db(bound.power):.2f} dB "
          f"(coherent {20 * np.log10(bound.coherent):.1f}, Gaussian "
          f"{20 * np.log10(bound.gaussian):.1f}, rest {20 * np.log10(bound.remainder):.1f} dB "
          f"amplitudes); backed off by {-db(em.backoff):.2f} dB to {db(t):.0f} dB; "
          f"user power {db(em.user_power):.2f} dB")  # fmt: skip
    rng = np.random.default_rng(2024)
    worst = np.empty(draws)
    chunk = 250
    start = time.perf_counter()
    sd, sf = hw.gain_sigma, hw.phase_sigma_rad
    for first in range(0, draws, chunk):
        count = min(chunk, draws - first)
        d = rng.standard_normal((count, full.size)) * sd
        f = rng.standard_normal((count, full.size)) * sf
        realised = em.weights[None, :] * (1.0 + d) * np.exp(1j * f)
        # Amplitudes through the basis: off by at most ||w|| * residual (1.7e-10 here).
        x = np.conj(realised) @ basis.B
        worst[first : first + count] = np.max(np.abs(x @ basis.S) ** 2, axis=1)
    seconds = time.perf_counter() - start
    rate = float(np.mean(worst > t))
    quantile = float(np.quantile(worst, 0.999)) / em.backoff
    print(
        f"   measured rate of some sample above the limit: {rate:.5f} "
        f"(1 - confidence = {1 - hw.confidence:.3f}; {int(rate * draws)} of {draws})"
    )
    median = db(float(np.median(worst)) / em.backoff)
    print(f"   measured 99.9th percentile of the max at full power: {db(quantile):.2f} dB; "
          f"the bound is {db(bound.power) - db(quantile):.2f} dB above it "
          f"(median {median:.2f} dB) [{seconds:.1f} s]")  # fmt: skip


def timing(basis: LerBasis, users: np.ndarray, t: float, repeats: int) -> None:
    """Print DoSP's real-time cost with and without hardware, interleaved call by call.

    Both are the service's own call, ``solve("dosp", basis, a_us, t)`` with the
    steering vector: on the basis as built, and on the same basis with the radio's
    hardware attached (``nearfield.basis.with_hardware``), which quantises,
    certifies the codes, bounds the calibration and grows the margin where it
    must. Each user is solved without then with hardware, in turn, ``repeats``
    times over: both see the same load (the machine is shared), and the ratio is
    of the medians. Then the hardware path's stages for the same users (medians).
    """
    print(f"\n3. real-time cost, one BLAS thread, {len(users)} users x {repeats} rounds")
    calibrated = Hardware.from_dict({"phase_bits": 6, "gain": GAIN, "calibration": CALIBRATION})
    for name, hw in [*radios()[1:2], ("6-bit + 0.5 dB + calibration", calibrated)]:
        radio_basis = with_hardware(basis, hw)
        prepare(radio_basis)

        def plain(u: np.ndarray) -> None:
            solve("dosp", basis, basis.steering_vector(u), t)

        def with_hardware_(u: np.ndarray, radio_basis: LerBasis = radio_basis) -> None:
            solve("dosp", radio_basis, radio_basis.steering_vector(u), t)

        for u in users[:10]:
            plain(u)
            with_hardware_(u)
        times = np.empty((2, repeats * len(users)))
        for i, u in enumerate(np.tile(users, (repeats, 1))):
            for row, func in enumerate((plain, with_hardware_)):
                start = time.perf_counter()
                func(u)
                times[row, i] = time.perf_counter() - start
        p, h = np.median(times, axis=1) * 1e3
        p99 = np.percentile(times, 99, axis=1) * 1e3
        print(f"   {name}: DoSP median {p:.3f} ms (p99 {p99[0]:.3f}), with hardware median "
              f"{h:.3f} ms (p99 {p99[1]:.3f}): ratio {h / p:.2f}x")  # fmt: skip
    stages(basis, with_hardware(basis, radios()[1][1]), users, t)


def stages(plain: LerBasis, basis: LerBasis, users: np.ndarray, t: float) -> None:
    """Print the hardware path's stages (medians), and its floor against DoSP in the same run.

    The stages run one after another as a request does, after DoSP without hardware on
    ``plain`` for the same user (so its median is of the same moments). The floor is what
    no implementation of this design avoids: the steering vector, the design's two
    single-precision products (``B^H a``, ``B_k c_k``), the quantiser's compiled call and
    the certificate's (``B^H q`` and the tiles' two products); what 1.5x DoSP leaves
    beyond them is for the design's search, the margins, the back-off and the answer.
    """
    hw = basis.radio.hardware
    assert hw is not None
    columns = basis.complex64_columns()
    names = ("steering vector", "DoSP at t - 3 dB", "quantiser", "certificate of the codes")
    spent = np.empty((len(names), len(users)))
    products = np.empty(len(users))
    baseline = np.empty(len(users))
    for i, u in enumerate(users):
        start = time.perf_counter()
        solve("dosp", plain, plain.steering_vector(u), t)
        baseline[i] = time.perf_counter() - start
        marks = [time.perf_counter()]
        a_us = basis.steering_vector(u)
        marks.append(time.perf_counter())
        design = dosp.design(basis, a_us, t * MARGIN)
        marks.append(time.perf_counter())
        codes = quantise(basis, hw, design.weights)
        marks.append(time.perf_counter())
        codes_bound(basis, hw, codes)
        marks.append(time.perf_counter())
        spent[:, i] = np.diff(marks)
        k = design.k if design.k is not None else basis.rank
        start = time.perf_counter()
        np.dot(np.conj(a_us).astype(np.complex64), columns)
        np.dot(columns[:, :k], np.ones(k, dtype=np.complex64))
        products[i] = time.perf_counter() - start
    medians = np.median(spent, axis=1) * 1e3
    print("   stages (6-bit + 0.5 dB): " + ", ".join(
        f"{name} {value:.3f} ms" for name, value in zip(names, medians, strict=True)
    ))  # fmt: skip
    dosp_ms = float(np.median(baseline)) * 1e3
    floor_ms = float(np.median(spent[0] + products + spent[2] + spent[3])) * 1e3
    print(f"   floor: steering vector + the design's two products {np.median(products) * 1e3:.3f}"
          f" ms + quantiser + certificate = {floor_ms:.3f} ms, {floor_ms / dosp_ms:.2f}x DoSP's"
          f" median {dosp_ms:.3f} ms in the same loop; 1.5x leaves"
          f" {1.5 * dosp_ms - floor_ms:.3f} ms for the rest")  # fmt: skip


FIGURE = ROOT / "docs" / "figures" / "hardware_pattern.png"


def figure() -> None:
    """Draw the emitted pattern of config/paper-hardware.yaml's room-a-45 by the pattern route."""
    import tempfile

    from fastapi.testclient import TestClient

    from precoder.build import BuildTask, build_one
    from precoder.config import load_config, resolve_lers
    from precoder.store import open_store
    from service.app import create_app
    from service.settings import Settings

    config = ROOT / "config" / "paper-hardware.yaml"
    with tempfile.TemporaryDirectory() as store_dir:
        store = open_store(store_dir)
        site = resolve_lers(load_config(config))["room-a-45"]
        build_one(store, BuildTask.from_site(site))
        store.close()
        app = create_app(Settings(config=config, store=store_dir))
        with TestClient(app) as client:
            query = {"user": "2200,-200", "width": 900}
            answer = client.get("/ler/room-a-45/pattern", params=query)
            answer.raise_for_status()
    FIGURE.write_bytes(answer.content)
    print(f"wrote {FIGURE.relative_to(ROOT)} ({len(answer.content)} bytes)")


def main() -> None:
    """Print the benchmark's figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--users", type=int, default=40, help="random users for the table")
    parser.add_argument("--draws", type=int, default=10_000, help="Monte Carlo draws")
    parser.add_argument("--timing", type=int, default=400, help="users timed")
    parser.add_argument("--rounds", type=int, default=5, help="timing rounds (interleaved)")
    parser.add_argument(
        "--figure",
        action="store_true",
        help="only draw docs/figures/hardware_pattern.png (config/paper-hardware.yaml)",
    )
    args = parser.parse_args()
    if args.figure:
        figure()
        return

    site, basis = paper_basis()
    t = site.threshold_linear
    start = time.perf_counter()
    prepare(basis)
    print(
        f"hardware precompute (taps, tiles, amplitude limits): {time.perf_counter() - start:.2f} s"
    )
    A = steering_matrix(site.array.positions_wl, site.points_wl)
    a_us = basis.steering_vector(PAPER_USER_WL)
    with threadpool_limits(1):
        quantisation_table(basis, A, a_us, t)
        users_table(basis, A, user_positions(site, 4 * args.users, seed=3), t, args.users)
        timing(basis, user_positions(site, args.timing, seed=11), t, args.rounds)
    del A
    calibration_monte_carlo(basis, a_us, t, args.draws)


if __name__ == "__main__":
    main()
