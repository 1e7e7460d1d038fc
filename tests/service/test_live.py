"""End to end: a real ``python -m service`` (uvicorn) on the paper's scenario, with both stores.

The basis comes from the real ``python -m precompute`` (session fixtures in conftest.py);
the server runs in a subprocess on a free port; requests go over loopback HTTP.
"""

from __future__ import annotations

import concurrent.futures
import http.client

import httpx
import numpy as np
import orjson
import pytest
import yaml

from nearfield.steering import steering_matrix
from precoder.config import LerSite
from tests.conftest import PAPER_USER_WL, ROOT
from tests.launch import ServerProcess

PAPER_BODY = {"ler_id": "room-a", "user": list(PAPER_USER_WL)}


@pytest.fixture(scope="module")
def paper_A(paper_site: LerSite) -> np.ndarray:
    """The paper's steering matrix over the LER samples (N x Q), from first principles."""
    return steering_matrix(paper_site.array.positions_wl, paper_site.points_wl)


@pytest.fixture
def api(paper_server: ServerProcess):
    with httpx.Client(base_url=paper_server.url, timeout=60) as client:
        yield client


def weights_of(body: dict) -> np.ndarray:
    return np.asarray(body["weights"]["re"]) + 1j * np.asarray(body["weights"]["im"])


def check_from_first_principles(
    body: dict, user_wl: list[float], site: LerSite, A: np.ndarray
) -> tuple[float, float]:
    """Return (user power, max LER power in dB) of the answer's w, computed from scratch."""
    w = weights_of(body)
    a_us = steering_matrix(site.array.positions_wl, [user_wl])[:, 0]
    user_power = abs(np.vdot(w, a_us)) ** 2  # |w^H a(r_us)|^2
    ler_power = np.abs(w.conj() @ A) ** 2  # |w^H a(r_q)|^2 for every sample q
    return float(user_power), float(10 * np.log10(ler_power.max()))


def test_paper_user_gets_the_papers_precoder(api, paper_site, paper_A):
    response = api.post("/precoder", json=PAPER_BODY)
    assert response.status_code == 200, response.text
    body = response.json()
    user_power, max_ler_db = check_from_first_principles(
        body, list(PAPER_USER_WL), paper_site, paper_A
    )
    assert user_power == pytest.approx(0.9847, abs=5e-5)  # 98.47 % of MRT
    assert max_ler_db <= -80.0
    assert body["user_power"] == pytest.approx(user_power, rel=1e-9)
    assert body["max_ler_power_db"] == pytest.approx(max_ler_db, abs=0.01)
    assert body["max_ler_power_db"] >= max_ler_db - 1e-9  # a certificate: never below the truth
    assert (body["k"], body["rank"]) == (134, 152)  # regression pins (tests/test_paper_scenario.py)
    assert body["method"] == "dosp"
    assert body["threshold_db"] == -80.0
    assert body["basis_version"]
    assert body["compute_ms"] > 0
    assert np.linalg.norm(weights_of(body)) <= 1 + 1e-12


def test_binary_weights_over_http(paper_server):
    conn = http.client.HTTPConnection("127.0.0.1", paper_server.port, timeout=60)
    conn.request(
        "POST",
        "/precoder",
        body=orjson.dumps(PAPER_BODY),
        headers={"Content-Type": "application/json", "Accept": "application/octet-stream"},
    )
    response = conn.getresponse()
    data = response.read()
    conn.close()
    assert response.status == 200
    w = np.frombuffer(data, dtype="<c16")
    assert w.shape == (1000,)
    assert response.getheader("X-Precoder-K") == "134"
    assert float(response.getheader("X-Precoder-User-Power")) == pytest.approx(0.9847, abs=5e-5)


def test_stricter_threshold_and_batch(api, paper_site, paper_A):
    users = [list(PAPER_USER_WL), [1500.0, 800.0], [3000.0, -500.0]]
    response = api.post(
        "/precoder/batch", json={"ler_id": "room-a", "users": users, "threshold_db": -85}
    )
    assert response.status_code == 200, response.text
    results = response.json()["results"]
    assert len(results) == 3
    for user, result in zip(users, results, strict=True):
        user_power, max_ler_db = check_from_first_principles(result, user, paper_site, paper_A)
        assert max_ler_db <= -85.0
        assert result["user_power"] == pytest.approx(user_power, rel=1e-9)
        assert result["threshold_db"] == -85


@pytest.mark.parametrize("method", ["rzf", "dosp-exhaustive"])
def test_other_inline_methods_are_certified(api, paper_site, paper_A, method):
    path = "/precoder/rzf" if method == "rzf" else "/precoder"
    body = dict(PAPER_BODY) if method == "rzf" else {**PAPER_BODY, "method": method}
    response = api.post(path, json=body)
    assert response.status_code == 200, response.text
    result = response.json()
    user_power, max_ler_db = check_from_first_principles(
        result, list(PAPER_USER_WL), paper_site, paper_A
    )
    assert max_ler_db <= -80.0 + 1e-9
    assert result["user_power"] == pytest.approx(user_power, rel=1e-9)
    assert user_power >= 0.9847 - 5e-5  # both do at least as well as DoSP here


HOSTILE = [
    (b'{"ler_id": "room-a", "user": [NaN, 0]}', 422),
    (b'{"ler_id": "room-a", "user": [1e309, 0]}', 422),
    (b'{"ler_id": "room-a", "user": [0, 0], "threshold_db": Infinity}', 422),
    (b'{"ler_id": "room-a", "user": [0, 0], "threshold_db": -70}', 422),
    (b'{"ler_id": "room-a", "user": [0, 0], "method": "best"}', 422),
    (b'{"ler_id": "room-a", "user": "here"}', 422),
    (b"[" * 100_000, 422),
    (b"\xff\xfe not even utf-8", 422),
    (b'{"ler_id": "room-z", "user": [0, 0]}', 404),
    (b'{"ler_id": "room-a", "users": [[0, 0]]}' + b" " * 2_000_000, 413),
]


@pytest.mark.parametrize(("raw", "status"), HOSTILE, ids=range(len(HOSTILE)))
def test_hostile_bodies_get_their_4xx(api, raw, status):
    response = api.post("/precoder", content=raw, headers={"Content-Type": "application/json"})
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert set(error) == {"code", "message"}
    assert api.get("/healthz").status_code == 200


def test_basis_lers_readiness_metrics_and_openapi(api):
    info = api.get("/ler/room-a/basis").json()
    assert info["rank"] == 152  # regression pin
    assert info["elements"] == 1000
    assert info["samples"] == 10201
    assert info["access_point"] == "ap-wall"
    lers = api.get("/lers").json()["lers"]
    assert lers[0]["status"] == "ready"
    assert lers[0]["basis_version"] == info["version"]
    assert api.get("/readyz").json()["status"] == "ready"
    api.post("/precoder", json=PAPER_BODY)
    metrics = api.get("/metrics").text
    assert 'route="/precoder",status="200"' in metrics
    assert f'precoder_basis_loaded{{ler_id="room-a",version="{info["version"]}"}} 1.0' in metrics
    served = api.get("/openapi.json").json()
    assert served == yaml.safe_load((ROOT / "openapi.yaml").read_text(encoding="utf-8"))


def test_optimal_runs_aside_while_the_real_time_path_answers(
    api, paper_server, paper_site, paper_A
):
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        optimal = pool.submit(
            httpx.post, f"{paper_server.url}/precoder/optimal", json=PAPER_BODY, timeout=300
        )
        answered_meanwhile = 0
        while not optimal.done():
            assert api.post("/precoder", json=PAPER_BODY).status_code == 200
            answered_meanwhile += 1
        response = optimal.result()
    assert response.status_code == 200, response.text
    assert answered_meanwhile > 0
    body = response.json()
    assert body["method"] == "optimal"
    user_power, max_ler_db = check_from_first_principles(
        body, list(PAPER_USER_WL), paper_site, paper_A
    )
    assert max_ler_db <= -80.0 + 1e-9
    assert body["user_power"] == pytest.approx(user_power, rel=1e-9)
    assert user_power == pytest.approx(0.9930, abs=5e-4)  # the exact optimum, 99.30 % of MRT


@pytest.mark.parametrize(
    ("user", "cause"),
    [
        ([3000, 250], "shadow: the LER lies between the array and the user"),
        ([1500, 250], "in front of LER 'room-a' as the array sees it"),
    ],
)
def test_a_weak_user_is_told_the_actual_cause_once(api, user, cause):
    body = api.post("/precoder", json={"ler_id": "room-a", "user": user}).json()
    assert body["user_power_db"] <= body["threshold_db"]
    causes = [w for w in body["warnings"] if w.startswith("the user is")]
    assert len(causes) == 1, body["warnings"]
    assert cause in causes[0]
    assert not any("inside the LER or in its shadow" in w for w in body["warnings"])
