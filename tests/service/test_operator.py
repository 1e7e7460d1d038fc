"""The operator's view through TestClient: GET /ler/{ler_id}/pattern, GET /methods, /, /docs.

The pattern's JSON grid is checked against ``P(r) = |w^H a(r)|^2`` computed here from
the returned weights with ``nearfield.steering.steering_matrix``; the PNG's headers are
checked by reading the image at the pixels they say the user and the LER lie at.
"""

from __future__ import annotations

import fnmatch
import io
import re
import tomllib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from nearfield.solvers import SOLVERS
from nearfield.steering import steering_matrix
from precoder.config import LerSite
from service.encoding import preferred
from service.maps import default_user
from service.ui import STATIC_DIR
from tests.conftest import ROOT
from tests.service.test_app import USER, assert_error, client_for

JSON_ACCEPT = {"Accept": "application/json"}
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def client(tiny_config: Path, tiny_store: str) -> Iterator[TestClient]:
    with client_for(tiny_config, tiny_store) as c:
        yield c


def _weights(precoder: dict) -> np.ndarray:
    return np.asarray(precoder["weights"]["re"]) + 1j * np.asarray(precoder["weights"]["im"])


def _pattern_json(client: TestClient, query: str, ler_id: str = "box") -> dict:
    response = client.get(f"/ler/{ler_id}/pattern?{query}", headers=JSON_ACCEPT)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/json"
    return response.json()


@pytest.mark.parametrize("method", ["dosp", "rzf", "optimal"])
def test_json_grid_is_the_power_of_the_returned_weights(client, tiny_site: LerSite, method):
    body = _pattern_json(client, f"user=30,-10&method={method}&nx=61&ny=47")
    x, y, power_db = np.asarray(body["x"]), np.asarray(body["y"]), np.asarray(body["power_db"])
    assert (x.size, y.size, power_db.shape) == (61, 47, (47, 61))
    assert body["path"] == "fft"
    assert body["user"] == [30.0, -10.0]
    assert body["unit"] == "wavelength"
    w = _weights(body["precoder"])
    rng = np.random.default_rng(1)
    rows, cols = rng.integers(0, y.size, 12), rng.integers(0, x.size, 12)
    points = np.column_stack([x[cols], y[rows]])
    expected = np.abs(w.conj() @ steering_matrix(tiny_site.array.positions_wl, points)) ** 2
    np.testing.assert_allclose(10 ** (power_db[rows, cols] / 10), expected, rtol=1e-8)
    # The same w as POST /precoder for the same request.
    posted = client.post("/precoder", json={"ler_id": "box", "user": USER, "method": method})
    assert posted.status_code == 200
    np.testing.assert_array_equal(w, _weights(posted.json()))
    for key in ("k", "rank", "user_power_db", "max_ler_power_db", "threshold_db"):
        assert body["precoder"][key] == posted.json()[key]


def test_json_window_extent_and_threshold(client):
    body = _pattern_json(client, "user=30,-10&window=0,80,-30,30&nx=41&ny=31&threshold_db=-50")
    x, y = np.asarray(body["x"]), np.asarray(body["y"])
    # Across the array (x) the window as asked; along it, grown by at most 5 % about its centre.
    np.testing.assert_allclose(x, np.linspace(0, 80, 41))
    assert y[0] <= -30
    assert y[-1] >= 30
    assert y[-1] - y[0] <= 1.05 * 60 + 1e-9
    assert (y[0] + y[-1]) / 2 == pytest.approx(0.0, abs=1e-9)
    assert body["window"] == [x[0], x[-1], y[0], y[-1]]
    dx, dy = x[1] - x[0], y[1] - y[0]
    np.testing.assert_allclose(
        body["extent"], [-dx / 2, 80 + dx / 2, y[0] - dy / 2, y[-1] + dy / 2]
    )
    assert body["threshold_db"] == -50.0
    assert body["precoder"]["max_ler_power_db"] <= -50.0
    # Passing the answer's window back gives the same grid.
    again = _pattern_json(
        client, "user=30,-10&nx=41&ny=31&window=" + ",".join(map(repr, body["window"]))
    )
    np.testing.assert_allclose(again["y"], y, rtol=0, atol=1e-12)


def test_default_user_and_window(client, tiny_site: LerSite):
    body = _pattern_json(client, "nx=20&ny=20")
    # The LER is [40, 60] x [0, 20], the array along y about 0: one LER side below its centre.
    assert tuple(body["user"]) == default_user(tiny_site) == (50.0, -10.0)
    x0, x1, y0, y1 = body["window"]
    array_y = tiny_site.array.positions_wl[:, 1]
    assert x0 <= 0.0 <= 60.0 <= x1  # the array at x = 0 and the LER
    assert y0 <= min(-10.0, array_y.min())
    assert y1 >= 20.0


def test_the_map_is_the_horizontal_slice_through_the_user(client, tiny_site: LerSite):
    flat = _pattern_json(client, "user=30,-10&nx=10&ny=10")
    with_z = _pattern_json(client, "user=30,-10,0&nx=10&ny=10")
    lifted = _pattern_json(client, "user=30,-10,2.5&nx=10&ny=10")
    assert with_z["power_db"] == flat["power_db"]
    assert with_z["user"] == [30.0, -10.0, 0.0]
    assert with_z["warnings"] == flat["warnings"]
    assert lifted["power_db"] != flat["power_db"]
    # the lifted map is P(r) at z = 2.5 of the precoder for the user at (30, -10, 2.5)
    w = _weights(lifted["precoder"])
    xs, ys = np.asarray(lifted["x"]), np.asarray(lifted["y"])
    probe = np.array([[xs[i], ys[j], 2.5] for i, j in ((0, 0), (3, 7), (9, 9))])
    expected = np.abs(np.conj(w) @ steering_matrix(tiny_site.array.positions_wl, probe)) ** 2
    got = [lifted["power_db"][j][i] for i, j in ((0, 0), (3, 7), (9, 9))]
    np.testing.assert_allclose(got, 10 * np.log10(expected), atol=1e-9)


def test_png_is_of_the_asked_size_and_its_headers_locate_the_map(client):
    response = client.get("/ler/box/pattern?user=30,-10&width=640&height=420&nx=80&ny=60")
    assert response.status_code == 200
    assert response.headers["content-type"] == "image/png"
    assert response.content[:8] == PNG_SIGNATURE
    image = Image.open(io.BytesIO(response.content)).convert("RGB")
    assert image.size == (640, 420)
    left, top, width, height = map(float, response.headers["X-Pattern-Axes"].split(","))
    x0, x1, y0, y1 = map(float, response.headers["X-Pattern-Extent"].split(","))
    assert response.headers["X-Pattern-User"] == "30.0,-10.0"
    assert response.headers["X-Pattern-Path"] == "fft"
    assert re.fullmatch(r"precoder;dur=[\d.]+, map;dur=[\d.]+, render;dur=[\d.]+",
                        response.headers["Server-Timing"])  # fmt: skip
    # Equal scales on x and y.
    assert width / (x1 - x0) == pytest.approx(height / (y1 - y0), rel=1e-9)

    def pixel(x: float, y: float) -> tuple[int, int, int]:
        px = left + (x - x0) / (x1 - x0) * width
        py = top + (y1 - y) / (y1 - y0) * height
        return image.getpixel((int(px), int(py)))

    red, green, blue = pixel(30.0, -10.0)  # the user's red cross
    assert red > 200
    assert green < 80
    assert blue < 80
    for corner in [(40.0, 0.0), (60.0, 0.0), (60.0, 20.0), (40.0, 20.0)]:  # the white outline
        assert min(pixel(*corner)) > 200, corner


def test_png_height_fits_the_window_by_default(client):
    response = client.get("/ler/box/pattern?user=30,-10&window=0,100,-25,25&width=800")
    image = Image.open(io.BytesIO(response.content))
    _left, _top, width, height = map(float, response.headers["X-Pattern-Axes"].split(","))
    assert image.size[0] == 800
    assert abs(width - 630) < 1.5  # the whole free width: 800 less the margins
    assert height == pytest.approx(width / 2, rel=0.06)  # 100 x 50, the y step grown <= 5 %


@pytest.mark.parametrize(
    ("query", "status", "code", "names"),
    [
        ("user=1,2,3,4", 422, "invalid_request", "user"),
        ("user=a,b", 422, "invalid_request", "user"),
        ("user=1", 422, "invalid_request", "user"),
        ("user=1e400,0", 422, "invalid_request", "user"),
        ("user=nan,0", 422, "invalid_request", "user"),
        ("user=2e9,0", 422, "invalid_request", "user"),
        ("window=10,0,0,1", 422, "invalid_request", "window"),
        ("window=0,1,5,5", 422, "invalid_request", "window"),
        ("window=0,1,2", 422, "invalid_request", "window"),
        ("window=0,inf,0,1", 422, "invalid_request", "window"),
        ("nx=1", 422, "invalid_request", "nx"),
        ("ny=501", 422, "invalid_request", "ny"),
        ("width=10", 422, "invalid_request", "width"),
        ("height=100000", 422, "invalid_request", "height"),
        ("method=simplex", 422, "invalid_request", "method"),
        ("threshold_db=nan", 422, "invalid_request", "threshold_db"),
        ("threshold_db=-10", 422, "threshold_too_loose", "threshold_db"),
        ("users=1,2", 422, "invalid_request", "users"),
    ],
)
def test_bad_queries_are_422_naming_the_parameter(client, query, status, code, names):
    response = client.get(f"/ler/box/pattern?{query}", headers=JSON_ACCEPT)
    body = assert_error(response, status, code)
    assert names in body["error"]["message"]


def test_unknown_ler_is_404(client):
    assert_error(client.get("/ler/nowhere/pattern?user=1,2"), 404, "unknown_ler")


def test_a_direct_map_over_its_limit_is_refused(client, monkeypatch):
    import service.maps as operator

    # An odd window: far too small for the FFT lattice, so the map would be direct.
    query = "user=30,-10&window=30,30.001,-10,-9.999&nx=100&ny=100"
    assert _pattern_json(client, query)["path"] == "direct"
    monkeypatch.setattr(operator, "MAX_DIRECT_EXPONENTIALS", 32 * 100 * 99)
    body = assert_error(client.get(f"/ler/box/pattern?{query}"), 422, "invalid_request")
    assert "nx, ny" in body["error"]["message"]
    assert "at most about 99 x 99" in body["error"]["message"]


def test_methods_lists_the_registered_methods(client):
    body = client.get("/methods").json()
    assert body["default"] == "dosp"
    assert body["methods"] == [m for m in body["methods"] if m in SOLVERS]
    assert {"dosp", "rzf", "optimal"} <= set(body["methods"])
    assert body["heavy"] == ["optimal"]


def test_the_page_and_docs_are_public_and_the_data_needs_a_key(tiny_config, tiny_store):
    with client_for(tiny_config, tiny_store, api_keys="secret") as client:
        for path in ("/methods", "/ler/box/pattern?user=30,-10"):
            assert_error(client.get(path), 401, "missing_api_key")
        ok = client.get("/ler/box/pattern?user=30,-10&nx=8&ny=8", headers={"X-API-Key": "secret"})
        assert ok.status_code == 200
        for path in ("/", "/ui/static/app.js", "/ui/static/style.css", "/docs"):
            assert client.get(path).status_code == 200, path


_URL = re.compile(r"""(?:src|href)\s*=\s*["']([^"']+)["']|url\(\s*["']?([^"')]+)""")


def _referenced(text: str) -> list[str]:
    return [a or b for a, b in _URL.findall(text)]


def test_docs_and_the_page_reference_nothing_outside(client):
    docs = client.get("/docs").text
    assert "SwaggerUIBundle" in docs
    for text in (docs, client.get("/").text, client.get("/ui/static/style.css").text):
        for url in _referenced(text):
            assert not re.match(r"(?i)^([a-z]+:)?//", url), url
            if not url.startswith("data:"):
                path = url if url.startswith("/") else "/" + url
                assert client.get(path).status_code == 200, path
    assert "http" not in client.get("/ui/static/app.js").text
    assert '"validatorUrl": null' in docs  # no validator badge fetched from outside


@pytest.mark.parametrize(
    ("accept", "chosen"),
    [
        (None, "image/png"),
        ("*/*", "image/png"),
        ("application/json", "application/json"),
        ("image/png", "image/png"),
        ("image/png, application/json", "image/png"),
        ("application/json, */*;q=0.1", "application/json"),
        ("image/*;q=0.5, application/json", "application/json"),
        ("text/html", "image/png"),
        ("application/json;q=0", "image/png"),
    ],
)
def test_preferred_media_type(accept, chosen):
    assert preferred(accept, ("image/png", "application/json")) == chosen


def test_the_wheel_carries_the_page():
    """Every file of the page matches a package-data pattern of pyproject.toml."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    patterns = project["tool"]["setuptools"]["package-data"]["service.ui"]
    files = [p.relative_to(STATIC_DIR.parent).as_posix() for p in STATIC_DIR.iterdir()]
    assert {"static/index.html", "static/app.js", "static/style.css"} <= set(files)
    for name in files:
        assert any(fnmatch.fnmatch(name, pattern) for pattern in patterns), name


UPA_CONFIG = """\
access_points:
  ap-panel:
    unit: m
    frequency_hz: 28.0e9
    array: {kind: upa, rows: 16, columns: 16, spacing: 0.5, plane: yz, center: [0, 0, 2.5]}
    band: {bandwidth_hz: 800.0e6}
    propagation: spherical
    tx_power_w: 0.5
    element: {pattern: cosine, exponent: 1.0, normal: [1, 0, 0]}
lers:
  bed:
    access_point: ap-panel
    regions:
      - {kind: box, x: [3.0, 4.0], y: [-0.5, 0.5], z: [0.5, 1.0]}
    sampling_step: 0.1
    limit_w_per_m2: 0.001
"""


def test_the_default_map_of_a_planar_array_fits_the_direct_limit(tmp_path):
    from nearfield.decompose import build_basis
    from precoder.config import load_config, resolve_lers
    from precoder.store import open_store
    from service.maps import DEFAULT_POINTS, MAX_DIRECT_EXPONENTIALS

    config = tmp_path / "upa.yaml"
    config.write_text(UPA_CONFIG, encoding="utf-8")
    site = resolve_lers(load_config(config))["bed"]
    store = open_store(str(tmp_path / "store"))
    store.put("bed", build_basis(site.radio, site.points_wl))
    with client_for(config, str(tmp_path / "store")) as client:
        body = _pattern_json(client, "user=3.0,-2.0,1.2", "bed")
        assert body["path"] == "direct"
        nx, ny = len(body["x"]), len(body["y"])
        assert site.n_elements * nx * ny <= MAX_DIRECT_EXPONENTIALS
        assert nx == ny < DEFAULT_POINTS
        png = client.get("/ler/bed/pattern", params={"user": "3.0,-2.0,1.2"})
        assert png.status_code == 200, png.text
        assert png.headers["content-type"] == "image/png"
        # An asked side is kept; the other one shrinks to fit.
        body = _pattern_json(client, "user=3.0,-2.0,1.2&nx=300", "bed")
        assert len(body["x"]) == 300
        assert site.n_elements * 300 * len(body["y"]) <= MAX_DIRECT_EXPONENTIALS
