"""The operator's view on the paper's LER: the pattern endpoint's server time, the page's click.

Run: ``python -m bench.pattern [--repeats 15] [--store DIR] [--screenshot FILE]``

Builds the paper's basis into ``--store`` if needed (``python -m precompute``),
starts ``python -m service`` (one worker) and measures:

1. ``GET /ler/room-a/pattern?user=2200,-200&nx=400&ny=400`` as PNG and as JSON:
   the server's time from its ``Server-Timing`` header (precoder + map +
   render, the part the target bounds: <= 0.5 s for the PNG) and the round trip;
2. in this process, the same 400 x 400 map by the planned FFT rows
   (:func:`nearfield.mapgrid.map_power`) against the direct evaluation of every
   point (:func:`nearfield.pattern.received_power`), the baseline, with their
   largest difference;
3. with Debian's Chromium (if installed; Playwright): the page loaded until it
   shows its first answer, then clicks on the map until each click's figures and
   map are shown (target: both within 1 s);
4. an AP controller's ``POST /precoder`` round trips (one connection, a request
   every 2 ms) while an operator's connection asks for maps back to back, as PNG
   (drawn in the worker's painter process) and, the baseline, as JSON (no drawing),
   in turns of ``--slice`` seconds: p50, p99, p99.9, the maximum and the requests
   over 50 ms (target: the PNG's p99.9 within 2x the JSON's, none over 50 ms).
"""

from __future__ import annotations

import argparse
import http.client
import sys
import threading
import time
from pathlib import Path

import numpy as np
import orjson
import requests

from bench._common import PAPER_CONFIG, PAPER_USER_WL, paper_basis, paper_site, user_positions
from bench.http_latency import ensure_basis
from nearfield.mapgrid import map_power, plan_map
from nearfield.pattern import received_power
from nearfield.solvers import solve
from nearfield.steering import steering_vector
from precoder.store import DEFAULT_STORE_URL
from service.maps import DEFAULT_WINDOW_STEP_GROWTH, default_window
from tests.launch import ServerProcess

TARGET_SERVER_S = 0.5
TARGET_PAGE_S = 1.0
POINTS = 400
#: The real-time path beside maps drawn back to back: p99.9 within this many times the baseline's.
TARGET_BESIDE_RATIO = 2.0
#: ... and no round trip above this, ms.
TARGET_BESIDE_MAX_MS = 50.0


def _server_timing(header: str) -> dict[str, float]:
    """Return ``{name: ms}`` of a Server-Timing header."""
    out = {}
    for part in header.split(","):
        name, _, dur = part.strip().partition(";dur=")
        out[name] = float(dur)
    return out


def measure_endpoint(url: str, repeats: int) -> float:
    """Print the pattern endpoint's server time and round trip; return the PNG's median, s."""
    query = f"user={PAPER_USER_WL[0]:g},{PAPER_USER_WL[1]:g}&nx={POINTS}&ny={POINTS}"
    session = requests.Session()
    png_median = 0.0
    for accept in ("image/png", "application/json"):
        server, trip, parts = [], [], []
        for i in range(repeats + 2):
            start = time.perf_counter()
            response = session.get(f"{url}/ler/room-a/pattern?{query}", headers={"Accept": accept})
            elapsed = time.perf_counter() - start
            if response.status_code != 200:
                raise RuntimeError(f"pattern: {response.status_code} {response.text[:300]}")
            if i < 2:
                continue  # warm-up
            if accept == "image/png":
                timing = _server_timing(response.headers["Server-Timing"])
                parts.append(timing)
                server.append(sum(timing.values()) / 1e3)
            else:
                body = response.json()
                server.append((body["map_ms"] + body["precoder"]["compute_ms"]) / 1e3)
            trip.append(elapsed)
        median = float(np.median(server))
        size = len(response.content) / 1e6
        print(f"pattern {POINTS} x {POINTS}, {accept} ({size:.2f} MB): server median "
              f"{median * 1e3:.0f} ms (min {min(server) * 1e3:.0f}, max {max(server) * 1e3:.0f}), "
              f"round trip median {np.median(trip) * 1e3:.0f} ms, n={len(server)}")  # fmt: skip
        if parts:
            png_median = median
            split = {k: np.median([p[k] for p in parts]) for k in parts[0]}
            print("  of which (medians) " + ", ".join(f"{k} {v:.0f} ms" for k, v in split.items()))
    return png_median


def _maps_back_to_back(port: int, accept: str, stop: threading.Event, count: list[int]) -> None:
    """Ask for maps of users beside the paper's one, one after the other, until ``stop``."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    i = 0
    while not stop.is_set():
        user = f"{PAPER_USER_WL[0] - 200 + (i % 40) * 10:g},{PAPER_USER_WL[1]:g}"
        conn.request("GET", f"/ler/room-a/pattern?user={user}", headers={"Accept": accept})
        response = conn.getresponse()
        response.read()
        if response.status != 200:
            raise RuntimeError(f"pattern: {response.status}")
        count[0] += 1
        i += 1


def measure_beside_maps(port: int, slice_s: float, slices: int) -> bool:
    """Print the real-time round trips while maps are drawn, PNG against JSON; return ok."""
    bodies = [
        orjson.dumps({"ler_id": "room-a", "user": u.tolist()})
        for u in user_positions(paper_site(), 500, seed=5)
    ]
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    headers = {"Content-Type": "application/json"}
    times: dict[str, list[float]] = {"image/png": [], "application/json": []}
    maps = {accept: [0] for accept in times}
    i = 0
    for turn in range(2 * slices):
        accept = ("image/png", "application/json")[turn % 2]
        stop = threading.Event()
        operator = threading.Thread(
            target=_maps_back_to_back, args=(port, accept, stop, maps[accept]), daemon=True
        )
        operator.start()
        end = time.perf_counter() + slice_s
        while time.perf_counter() < end:
            start = time.perf_counter()
            conn.request("POST", "/precoder", body=bodies[i % len(bodies)], headers=headers)
            response = conn.getresponse()
            response.read()
            times[accept].append(time.perf_counter() - start)
            i += 1
            time.sleep(0.002)
        stop.set()
        operator.join()
    figures = {}
    for accept, seconds in times.items():
        ms = np.asarray(seconds) * 1e3
        p50, p99, p999 = np.percentile(ms, [50, 99, 99.9])
        figures[accept] = (p999, ms.max())
        over = int((ms > TARGET_BESIDE_MAX_MS).sum())
        print(f"POST /precoder beside maps as {accept} ({maps[accept][0]} maps): n={ms.size}, "
              f"p50 {p50:.2f} ms, p99 {p99:.2f} ms, p99.9 {p999:.2f} ms, max {ms.max():.1f} ms, "
              f"over {TARGET_BESIDE_MAX_MS:g} ms: {over}")  # fmt: skip
    ratio = figures["image/png"][0] / figures["application/json"][0]
    print(f"  p99.9 beside PNG maps / beside JSON maps: {ratio:.2f}x "
          f"(target <= {TARGET_BESIDE_RATIO:g}x, max <= {TARGET_BESIDE_MAX_MS:g} ms)")  # fmt: skip
    return ratio <= TARGET_BESIDE_RATIO and figures["image/png"][1] <= TARGET_BESIDE_MAX_MS


def measure_in_process() -> None:
    """Print the FFT-rows map against the direct evaluation of the same grid."""
    site, basis = paper_basis()
    elements = site.array.positions_wl
    w = solve(
        "dosp", basis, steering_vector(elements, PAPER_USER_WL), site.threshold_linear
    ).weights
    # The server's grid for this user: its default window and step rounding.
    window = tuple(v * site.wavelengths_per_unit for v in default_window(site, PAPER_USER_WL))
    plan = plan_map(elements, window, POINTS, POINTS, max_step_growth=DEFAULT_WINDOW_STEP_GROWTH)
    times = []
    for _ in range(5):
        start = time.perf_counter()
        power = map_power(w, elements, plan)
        times.append(time.perf_counter() - start)
    gx, gy = np.meshgrid(plan.x_wl, plan.y_wl)
    start = time.perf_counter()
    direct = received_power(w, elements, np.column_stack([gx.ravel(), gy.ravel()]))
    direct_s = time.perf_counter() - start
    error = float(np.max(np.abs(power.ravel() - direct)))
    fft_s = float(np.median(times))
    print(f"map of {POINTS} x {POINTS} in this process: FFT rows ({plan.path}, "
          f"{plan.fft_length} taps a row) median {fft_s * 1e3:.0f} ms; direct evaluation "
          f"{direct_s:.2f} s ({direct_s / fft_s:.0f}x); largest difference {error:.1e} "
          f"(powers <= 1)")  # fmt: skip


def measure_page(url: str, clicks: int, screenshot: Path | None) -> float | None:
    """Print the page's load and click times; return the worst of them, s (None: no browser)."""
    from tests.service.browser import RequestLog, chromium, chromium_available

    if not chromium_available():
        print("page: no chromium here (apt-get install chromium): not measured")
        return None
    with chromium() as browser:
        loads: list[float] = []
        page = None
        for _ in range(4):  # the first in a new browser, then in a warm one
            if page is not None:
                page.close()
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            log = RequestLog(page)
            start = time.perf_counter()
            page.goto(f"{url}/")
            page.wait_for_function("document.body.dataset.answers === '1'", timeout=60_000)
            loads.append(time.perf_counter() - start)
        load_s = float(np.median(loads[1:]))
        box, extent = page.evaluate("[state.box, state.extent]")
        rect = page.locator("#map").bounding_box()
        natural_w = page.evaluate("document.getElementById('map').naturalWidth")
        scale = rect["width"] / natural_w
        rng = np.random.default_rng(0)
        times = []
        for i in range(clicks):
            fx, fy = rng.uniform(0.1, 0.9, 2)
            css_x = rect["x"] + (box[0] + fx * box[2]) * scale
            css_y = rect["y"] + (box[1] + fy * box[3]) * scale
            start = time.perf_counter()
            page.mouse.click(css_x, css_y)
            page.wait_for_function(f"document.body.dataset.answers === '{i + 2}'", timeout=60_000)
            times.append(time.perf_counter() - start)
        if screenshot is not None:
            page.screenshot(path=str(screenshot), full_page=True)
            print(f"page screenshot written to {screenshot}")
        outside = log.outside(url)
    print(f"page on {extent[1] - extent[0]:.0f} x {extent[3] - extent[2]:.0f} wavelengths: "
          f"loaded and first answer shown in {load_s * 1e3:.0f} ms (median of 3; the first "
          f"page of the browser {loads[0] * 1e3:.0f} ms); a click answered (figures "
          f"and map) median {np.median(times) * 1e3:.0f} ms, max {max(times) * 1e3:.0f} ms, "
          f"n={clicks}; requests outside the server: {len(outside)}")  # fmt: skip
    return max(load_s, max(times))


def main() -> int:
    """Measure, print, and return 0 if the targets were met."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default=DEFAULT_STORE_URL, help="store for the server")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--clicks", type=int, default=8)
    parser.add_argument("--screenshot", type=Path, default=None, help="PNG of the page")
    parser.add_argument("--slice", type=float, default=5.0, help="seconds of each turn of 4.")
    parser.add_argument("--slices", type=int, default=3, help="turns of 4. for each format")
    args = parser.parse_args()
    ensure_basis(args.store)
    with ServerProcess(PAPER_CONFIG, args.store) as server:
        server_s = measure_endpoint(server.url, args.repeats)
        page_s = measure_page(server.url, args.clicks, args.screenshot)
        beside_ok = measure_beside_maps(server.port, args.slice, args.slices)
    measure_in_process()
    ok = server_s <= TARGET_SERVER_S and (page_s is None or page_s <= TARGET_PAGE_S) and beside_ok
    verdict = "met" if ok else "NOT met"
    print(f"targets: PNG server time <= {TARGET_SERVER_S} s, page load and click <= "
          f"{TARGET_PAGE_S} s, the real-time path beside maps: {verdict}")  # fmt: skip
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
