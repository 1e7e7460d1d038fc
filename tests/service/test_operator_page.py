"""The operator's page in a real browser (Debian's Chromium, driven by Playwright).

A live ``python -m service`` on the small scenario, with API keys configured: the
page is loaded, the key typed in, the map clicked at a known place; the position
and the figures the page then shows are checked against the pattern's headers and
against ``POST /precoder``'s answer for that position, and the new map against the
click (its user mark under the pointer). Every request the browser made must go to
the server itself.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import requests
from PIL import Image

from tests.launch import ServerProcess, build_config
from tests.service.browser import RequestLog, chromium, chromium_available

KEY = "operator-key"
#: Where the test clicks, in wavelengths: beside the LER [40, 60] x [0, 20].
CLICK_AT = (30.0, 5.0)

pytestmark = pytest.mark.skipif(
    not chromium_available() and not os.environ.get("CI"),
    reason="needs Debian's chromium (apt-get install chromium; .ci/run installs it)",
)


@pytest.fixture(scope="module")
def server(tiny_config: Path, tiny_store: str) -> Iterator[ServerProcess]:
    with ServerProcess(tiny_config, tiny_store, env={"PRECODER_API_KEYS": KEY}) as live:
        yield live


def _precoder(server: ServerProcess, user: list[float], method: str) -> dict:
    response = requests.post(
        f"{server.url}/precoder",
        json={"ler_id": "box", "user": user, "method": method},
        headers={"X-API-Key": KEY},
        timeout=30,
    )
    assert response.status_code == 200, response.text
    return response.json()


def _shown(page) -> dict:
    """Return the figures the page shows."""
    names = ("k", "rank", "user-power-db", "max-ler-power-db", "threshold-db", "method")
    text = {name: page.inner_text(f"#fig-{name}") for name in names}
    text["warnings"] = page.locator("#fig-warnings li").all_inner_texts()
    user = page.locator("#fig-user")
    text["user"] = [float(user.get_attribute("data-x")), float(user.get_attribute("data-y"))]
    return text


def _assert_figures_are(shown: dict, answer: dict) -> None:
    chosen = answer.get("details", {}).get("chosen")  # auto names what it returned
    assert shown["method"] == answer["method"] + (f" ({chosen})" if chosen else "")
    assert shown["k"] == ("-" if answer["k"] is None else str(answer["k"]))
    assert shown["rank"] == ("-" if answer["rank"] is None else str(answer["rank"]))
    assert shown["user-power-db"] == f"{answer['user_power_db']:.3f}"
    assert shown["max-ler-power-db"] == f"{answer['max_ler_power_db']:.2f}"
    assert float(shown["threshold-db"]) == answer["threshold_db"]
    assert shown["warnings"] == answer["warnings"]


def _wait_answers(page, count: int) -> None:
    page.wait_for_function(f"document.body.dataset.answers === '{count}'", timeout=30_000)


def _open_on_dosp(browser, url: str) -> tuple:
    """Return ``(page, log)`` of the operator's page at ``url``, its first answer, then DoSP's."""
    page = browser.new_page(viewport={"width": 1280, "height": 1000})
    log = RequestLog(page)
    page.goto(f"{url}/")
    _wait_answers(page, 1)
    page.select_option("#method", "dosp")
    return page, log


def _where_drawn(page, axes: tuple[float, ...], extent: tuple[float, ...], at) -> tuple:
    """Return the page's (css_x, css_y) of position ``at``, the map's box, natural size."""
    left, top, width, height = axes
    x0, x1, y0, y1 = extent
    rect = page.locator("#map").bounding_box()
    natural_w, natural_h = page.evaluate(
        "[document.getElementById('map').naturalWidth, "
        "document.getElementById('map').naturalHeight]"
    )
    px = left + (at[0] - x0) / (x1 - x0) * width
    py = top + (y1 - at[1]) / (y1 - y0) * height
    css_x = rect["x"] + px * rect["width"] / natural_w
    css_y = rect["y"] + py * rect["height"] / natural_h
    return css_x, css_y, rect, natural_w, natural_h


def test_the_page_maps_a_click_to_the_precoder_of_that_position(server: ServerProcess):
    with chromium() as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 1000})
        log = RequestLog(page)
        page.goto(f"{server.url}/")
        # Without the key the page says what is missing.
        page.wait_for_function("document.getElementById('status').textContent.includes('401')")
        assert "missing_api_key" in page.inner_text("#status")
        page.fill("#api-key", KEY)
        page.dispatch_event("#api-key", "change")
        _wait_answers(page, 1)
        assert page.locator("#lers tbody tr").count() == 1
        assert page.inner_text("#lers tbody tr td.ready") == "ready"
        assert page.input_value("#method") == "auto"  # the page picks `auto` when it runs
        # auto's refinement stops at a deadline (its answer may move with the load): DoSP's
        # figures are the ones compared with an independent request.
        method = "dosp"
        page.select_option("#method", method)
        _wait_answers(page, 2)
        first = _shown(page)
        assert first["user"] == [50.0, -10.0]  # the server's default user beside the LER
        _assert_figures_are(first, _precoder(server, first["user"], method))

        # The map's geometry, from an independent request of the URL the page loaded.
        pattern_urls = [u for u in log.urls if "/pattern?" in u]
        again = requests.get(pattern_urls[-1], headers={"X-API-Key": KEY}, timeout=30)
        left, top, width, height = map(float, again.headers["X-Pattern-Axes"].split(","))
        x0, x1, y0, y1 = map(float, again.headers["X-Pattern-Extent"].split(","))
        state = page.evaluate("[state.box, state.extent]")
        assert state == [[left, top, width, height], [x0, x1, y0, y1]]

        # Click where CLICK_AT is drawn.
        img = page.locator("#map")
        css_x, css_y, rect, natural_w, natural_h = _where_drawn(
            page, (left, top, width, height), (x0, x1, y0, y1), CLICK_AT
        )
        page.evaluate(
            "document.addEventListener('click', (e) => { window.lastClick = [e.clientX, "
            "e.clientY]; }, true)"
        )
        page.mouse.click(css_x, css_y)
        _wait_answers(page, 3)
        clicked = _shown(page)
        # The position shown is exactly the one under the pointer as the browser reported it
        # (to the page's rounding, 1e-6 of the window), and so within a pixel of CLICK_AT.
        event_x, event_y = page.evaluate("window.lastClick")
        under_x = x0 + ((event_x - rect["x"]) * natural_w / rect["width"] - left) / width * (
            x1 - x0
        )
        under_y = y1 - ((event_y - rect["y"]) * natural_h / rect["height"] - top) / height * (
            y1 - y0
        )
        assert clicked["user"][0] == pytest.approx(under_x, abs=1e-6 * (x1 - x0))
        assert clicked["user"][1] == pytest.approx(under_y, abs=1e-6 * (x1 - x0))
        pixel = (x1 - x0) / width * natural_w / rect["width"]
        assert abs(clicked["user"][0] - CLICK_AT[0]) <= pixel
        assert abs(clicked["user"][1] - CLICK_AT[1]) <= pixel
        _assert_figures_are(clicked, _precoder(server, clicked["user"], method))
        # The new map shows the user's red mark under the pointer.
        shot = Image.open(io.BytesIO(img.screenshot())).convert("RGB")
        red, green, blue = shot.getpixel((int(css_x - rect["x"]), int(css_y - rect["y"])))
        assert red > 200
        assert green < 80
        assert blue < 80

        # Typed coordinates, and another method.
        page.select_option("#method", "rzf")
        _wait_answers(page, 4)
        _assert_figures_are(_shown(page), _precoder(server, clicked["user"], "rzf"))
        page.fill("#user-x", "55")
        page.fill("#user-y", "-4.5")
        page.click("#place button[type=submit]")
        _wait_answers(page, 5)
        typed = _shown(page)
        assert typed["user"] == [55.0, -4.5]
        _assert_figures_are(typed, _precoder(server, [55.0, -4.5], "rzf"))

        assert log.outside(server.url) == []
        assert any(u.endswith("/ui/static/app.js") for u in log.urls)


def test_swagger_ui_renders_offline(server: ServerProcess):
    with chromium() as browser:
        page = browser.new_page()
        log = RequestLog(page)
        page.goto(f"{server.url}/docs")
        page.wait_for_selector(".swagger-ui .info .title", timeout=30_000)
        assert "ler-precoder" in page.inner_text(".swagger-ui .info .title")
        page.get_by_text("/ler/{ler_id}/pattern", exact=True).wait_for()
        assert log.outside(server.url) == []
        assert any(u.endswith("/openapi.json") for u in log.urls)


#: The scenario of the issue that found the page blank: a 28 GHz 16 x 16 panel on a wall at
#: 2.5 m, an 800 MHz band, spherical propagation at 0.5 W with cosine elements, a hospital
#: bed's volume held at 1 mW/m^2.
PANEL_CONFIG = {
    "access_points": {
        "ap-panel": {
            "unit": "m",
            "frequency_hz": 28.0e9,
            "band": {"bandwidth_hz": 0.8e9},
            "propagation": "spherical",
            "tx_power_w": 0.5,
            "element": {"pattern": "cosine", "exponent": 1.0, "normal": [1, 0, 0]},
            "array": {"kind": "upa", "rows": 16, "columns": 16, "spacing": 0.5, "plane": "yz",
                      "center": [0.0, 0.0, 2.5]},
        }
    },
    "lers": {
        "bed": {
            "access_point": "ap-panel",
            "regions": [{"kind": "box", "x": [2.5, 4.5], "y": [0.6, 1.5], "z": [0.5, 1.1]}],
            "sampling_step": 0.05,
            "limit_w_per_m2": 0.001,
        }
    },
}  # fmt: skip


@pytest.fixture(scope="module")
def panel_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    config, store_url, _sites = build_config(tmp_path_factory.mktemp("panel"), PANEL_CONFIG)
    with ServerProcess(config, store_url) as live:
        yield live


def test_the_page_maps_a_banded_planar_ler_in_w_per_m2_and_places_a_clicked_user(
    panel_server: ServerProcess,
):
    url = panel_server.url
    with chromium() as browser:
        page, log = _open_on_dosp(browser, url)
        _wait_answers(page, 2)
        # A map, not a broken image: the PNG decoded, and the page's status is no error.
        assert page.evaluate("document.getElementById('map').naturalWidth") > 0
        assert "error" not in (page.get_attribute("#status", "class") or "")
        # Absolute units where the LER has them.
        assert set(page.locator(".db-unit").all_inner_texts()) == {"dBW/m^2"}
        assert page.inner_text("#fig-linear-unit") == "W/m^2"
        assert float(page.inner_text("#fig-threshold-db")) == -30.0  # 1 mW/m^2

        pattern_urls = [u for u in log.urls if "/pattern?" in u]
        drawn = requests.get(pattern_urls[-1], timeout=60)
        left, top, width, height = map(float, drawn.headers["X-Pattern-Axes"].split(","))
        x0, x1, y0, y1 = map(float, drawn.headers["X-Pattern-Extent"].split(","))
        default_user = [float(v) for v in drawn.headers["X-Pattern-User"].split(",")]
        assert len(default_user) == 3  # a 3-D LER: the slice through its mid-height
        # Click where one of the users stood, (2, 0), inside the default window.
        target = (2.0, 0.0)
        assert x0 < target[0] < x1
        assert y0 < target[1] < y1
        img = page.locator("#map")
        css_x, css_y, rect, natural_w, _natural_h = _where_drawn(
            page, (left, top, width, height), (x0, x1, y0, y1), target
        )
        page.mouse.click(css_x, css_y)
        _wait_answers(page, 3)
        clicked = _shown(page)
        pixel = (x1 - x0) / width * natural_w / rect["width"]
        assert abs(clicked["user"][0] - target[0]) <= pixel
        assert abs(clicked["user"][1] - target[1]) <= pixel
        user = [*clicked["user"], default_user[2]]  # a click stays on the slice
        answer = requests.post(
            f"{url}/precoder", json={"ler_id": "bed", "user": user, "method": "dosp"}, timeout=60
        ).json()
        _assert_figures_are(clicked, answer)
        assert answer["max_ler_power_db"] <= -30.0 + 1e-9
        assert answer["user_power_db"] > -30.0  # served, in dBW/m^2
        # The new map shows the user's red mark under the pointer.
        shot = Image.open(io.BytesIO(img.screenshot())).convert("RGB")
        red, green, blue = shot.getpixel((int(css_x - rect["x"]), int(css_y - rect["y"])))
        assert red > 200
        assert green < 80
        assert blue < 80
        assert log.outside(url) == []


@pytest.fixture(scope="module")
def matrix_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """The test matrix's ten scenarios (tests/service/test_scenarios.py), served live."""
    from tests.service.test_scenarios import _config

    config, store_url, _sites = build_config(tmp_path_factory.mktemp("matrix"), _config())
    with ServerProcess(config, store_url) as live:
        yield live


def test_the_page_maps_every_scenario_of_the_matrix(matrix_server: ServerProcess):
    from tests.service.test_scenarios import SCENARIOS

    url = matrix_server.url
    with chromium() as browser:
        page, log = _open_on_dosp(browser, url)
        answers = 2
        _wait_answers(page, answers)
        assert page.locator("#lers tbody tr").count() == len(SCENARIOS)
        for name, (_array, _band, propagation, hardware) in sorted(SCENARIOS.items()):
            if page.evaluate("state.ler") != name:
                page.check(f'input[name="ler"][value="{name}"]')
                answers += 1
                _wait_answers(page, answers)
            assert page.evaluate("state.ler") == name
            assert page.evaluate("document.getElementById('map').naturalWidth") > 0, name
            assert "error" not in (page.get_attribute("#status", "class") or ""), name
            unit = "dBW/m^2" if propagation == "spherical" else "dB"
            assert set(page.locator(".db-unit").all_inner_texts()) == {unit}, name
            emitted = page.inner_text("#fig-hardware")
            assert emitted.startswith("6-bit phases") == hardware, (name, emitted)
            shown = _shown(page)
            answer = requests.post(
                f"{url}/precoder",
                json={"ler_id": name, "user": page.evaluate("state.user"), "method": "dosp"},
                timeout=60,
            ).json()
            _assert_figures_are(shown, answer)
        assert log.outside(url) == []
