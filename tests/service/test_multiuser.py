"""POST /precoder/multiuser through TestClient (real app, lifespan, store, solvers), small scene."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import orjson
import pytest
from fastapi.testclient import TestClient

from nearfield.steering import steering_matrix
from precoder.config import LerSite
from tests.service.test_app import METRE_WAVELENGTH_M, assert_error, client_for, metre_scene

#: Users of the small scene (wavelengths), outside its LER [40, 60] x [0, 20].
USERS = [[30.0, -10.0], [10.0, 30.0], [20.0, -25.0]]
MAX_USERS = 4


@pytest.fixture(scope="module")
def client(tiny_config: Path, tiny_store: str) -> Iterator[TestClient]:
    with client_for(tiny_config, tiny_store, max_users=MAX_USERS) as c:
        yield c


def streams(body: dict) -> np.ndarray:
    """Return the K x N weights of a JSON answer."""
    return np.array([np.asarray(w["re"]) + 1j * np.asarray(w["im"]) for w in body["weights"]])


def check_from_first_principles(site: LerSite, users, body: dict, t_db: float) -> np.ndarray:
    """Check an answer's streams against the steering vectors themselves; return the weights."""
    W = streams(body)
    assert W.shape == (len(users), site.n_elements)
    A = steering_matrix(site.array.positions_wl, site.points_wl)
    summed = np.sum(np.abs(np.conj(W) @ A) ** 2, axis=0)
    assert 10 * np.log10(max(summed.max(), 1e-300)) <= t_db
    assert body["max_ler_power_db"] >= 10 * np.log10(max(summed.max(), 1e-300)) - 1e-6
    assert np.sum(np.abs(W) ** 2) <= 1 + 1e-12
    assert body["total_power"] == pytest.approx(np.sum(np.abs(W) ** 2), rel=1e-12)
    H = steering_matrix(site.array.positions_wl, np.asarray(users, dtype=float))
    received = np.abs(np.conj(W) @ H) ** 2  # [j, k]: stream j at user k
    np.testing.assert_allclose(body["user_power"], np.diag(received), rtol=1e-9, atol=1e-300)
    interference = received.sum(axis=0) - np.diag(received)
    floor = 10 ** (-300 / 10)
    np.testing.assert_allclose(
        10 ** (np.asarray(body["interference_db"]) / 10),
        np.maximum(interference, floor),
        rtol=1e-6,
        atol=1e-15,
    )
    return W


def test_streams_are_certified_from_first_principles(client, tiny_site):
    response = client.post("/precoder/multiuser", json={"ler_id": "box", "users": USERS})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["method"] == "dosp-zf"
    assert body["threshold_db"] == -40.0
    assert body["served"] == [True, True, True]
    assert body["warnings"] == []
    assert body["users"] == 3
    assert body["elements"] == tiny_site.n_elements
    assert 0 < body["k"] <= body["rank"]
    check_from_first_principles(tiny_site, USERS, body, -40.0)
    power_db = np.asarray(body["user_power_db"])
    np.testing.assert_allclose(power_db, power_db[0], atol=1e-9)  # max-min: all equal
    assert power_db[0] > -6.0  # a third of MRT's power each, less what the LER costs
    assert np.all(np.asarray(body["interference_db"]) <= power_db - 60.0)


def test_stricter_threshold_and_dosp_rzf_with_its_sir_floor(client, tiny_site):
    zf = client.post(
        "/precoder/multiuser", json={"ler_id": "box", "users": USERS, "threshold_db": -70}
    ).json()
    check_from_first_principles(tiny_site, USERS, zf, -70.0)
    body = {"ler_id": "box", "users": USERS, "threshold_db": -70, "method": "dosp-rzf",
            "min_sir_db": 25}  # fmt: skip
    response = client.post("/precoder/multiuser", json=body)
    assert response.status_code == 200, response.text
    rzf = response.json()
    assert rzf["method"] == "dosp-rzf"
    check_from_first_principles(tiny_site, USERS, rzf, -70.0)
    sir = np.asarray(rzf["user_power_db"]) - np.asarray(rzf["interference_db"])
    assert np.all(sir >= 25.0 - 1e-6)
    assert min(rzf["user_power"]) >= min(zf["user_power"])


def test_binary_answer_holds_the_json_streams(client):
    body = {"ler_id": "box", "users": USERS}
    as_json = client.post("/precoder/multiuser", json=body).json()
    binary = client.post(
        "/precoder/multiuser", json=body, headers={"Accept": "application/octet-stream"}
    )
    assert binary.status_code == 200
    assert binary.headers["content-type"] == "application/octet-stream"
    k, n = int(binary.headers["x-precoder-users"]), int(binary.headers["x-precoder-elements"])
    W = np.frombuffer(binary.content, dtype="<c16").reshape(k, n)
    np.testing.assert_array_equal(W, streams(as_json))
    assert orjson.loads(binary.headers["x-precoder-user-power"]) == as_json["user_power"]
    assert orjson.loads(binary.headers["x-precoder-interference-db"]) == as_json["interference_db"]
    assert orjson.loads(binary.headers["x-precoder-served"]) == as_json["served"]
    assert float(binary.headers["x-precoder-max-ler-power-db"]) == as_json["max_ler_power_db"]
    assert int(binary.headers["x-precoder-k"]) == as_json["k"]
    assert binary.headers["x-precoder-basis-version"] == as_json["basis_version"]
    assert orjson.loads(binary.headers["x-precoder-warnings"]) == []


def test_users_that_cannot_be_served_get_zero_streams_and_the_others_are_served(client, tiny_site):
    users = [USERS[0], [50.0, 10.0], USERS[1], [30.0, -10.000001]]  # inside the LER; user 0's twin
    response = client.post("/precoder/multiuser", json={"ler_id": "box", "users": users})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["served"] == [True, False, True, False]
    W = check_from_first_principles(tiny_site, users, body, -40.0)
    assert np.all(W[[1, 3]] == 0)
    assert body["user_power"][1] == body["user_power"][3] == 0.0
    assert min(body["user_power"][0], body["user_power"][2]) > 0.3
    warnings = " | ".join(body["warnings"])
    assert "user 1: the user is inside LER 'box'" in warnings
    assert "user 1 is not served" in warnings
    assert "user 3 is not served" in warnings
    assert "user 0" in warnings


@pytest.mark.parametrize(
    ("body", "status", "code"),
    [
        ({"ler_id": "box", "users": [USERS[0], USERS[0]]}, 422, "duplicate_users"),
        ({"ler_id": "box", "users": [USERS[0], [10.0, 30.0], [30, -10]]}, 422, "duplicate_users"),
        ({"ler_id": "box", "users": [[0.0, float(i)] for i in range(MAX_USERS + 1)]}, 422,
         "too_many_users"),
        ({"ler_id": "box", "users": [USERS[0]]}, 422, "invalid_request"),
        ({"ler_id": "box", "users": []}, 422, "invalid_request"),
        ({"ler_id": "box", "users": USERS, "threshold_db": -30}, 422, "threshold_too_loose"),
        ({"ler_id": "box", "users": USERS, "method": "dosp"}, 422, "invalid_request"),
        ({"ler_id": "box", "users": USERS, "min_sir_db": 20}, 422, "invalid_request"),
        ({"ler_id": "box", "users": USERS, "method": "dosp-rzf", "min_sir_db": -1}, 422,
         "invalid_request"),
        ({"ler_id": "box", "users": [[1, 2, 3, 4], [4, 5, 6, 7]]}, 422, "invalid_request"),
        ({"ler_id": "box", "users": USERS, "extra": 1}, 422, "invalid_request"),
        ({"ler_id": "nowhere", "users": USERS}, 404, "unknown_ler"),
    ],
)  # fmt: skip
def test_bad_requests_get_clear_errors(client, body, status, code):
    assert_error(client.post("/precoder/multiuser", json=body), status, code)


@pytest.mark.parametrize(
    "raw",
    [
        '{"ler_id": "box", "users": [[NaN, 1], [2, 3]]}',
        '{"ler_id": "box", "users": [[1, 2], [Infinity, 3]]}',
        '{"ler_id": "box", "users": [[1, 2], [1e309, 3]]}',
        '{"ler_id": "box", "users": [[1, 2], [3, 4]], "threshold_db": NaN}',
    ],
)
def test_non_finite_numbers_are_refused(client, raw):
    response = client.post(
        "/precoder/multiuser", content=raw.encode(), headers={"Content-Type": "application/json"}
    )
    assert_error(response, 422, "invalid_request")


def test_duplicate_message_names_the_two_users(client):
    body = {"ler_id": "box", "users": [USERS[0], USERS[1], USERS[0]]}
    message = assert_error(client.post("/precoder/multiuser", json=body), 422, "duplicate_users")
    assert "users 0 and 2" in message["error"]["message"]


def test_not_built_is_409(tiny_config, tmp_path):
    with client_for(tiny_config, str(tmp_path / "empty")) as client:
        response = client.post("/precoder/multiuser", json={"ler_id": "box", "users": USERS})
    assert_error(response, 409, "basis_not_built")
    assert response.headers["retry-after"]


def test_metrics_time_the_solver_by_method_and_count_unserved_users(client):
    client.post("/precoder/multiuser", json={"ler_id": "box", "users": USERS, "method": "dosp-rzf"})
    client.post("/precoder/multiuser", json={"ler_id": "box", "users": [USERS[0], [50.0, 10.0]]})
    text = client.get("/metrics").text
    assert 'precoder_solver_compute_seconds_count{method="dosp-zf"}' in text
    assert 'precoder_solver_compute_seconds_count{method="dosp-rzf"}' in text
    assert 'precoder_multiuser_unserved_users_total{ler_id="box"}' in text
    assert 'route="/precoder/multiuser",status="200"' in text


def test_inline_setting_runs_dosp_zf_on_the_event_loop_with_the_same_answer(
    client, tiny_config, tiny_store
):
    body = {"ler_id": "box", "users": USERS}
    pooled = client.post("/precoder/multiuser", json=body).json()
    with client_for(tiny_config, tiny_store, inline_methods="dosp,dosp-zf") as inline:
        on_loop = inline.post("/precoder/multiuser", json=body).json()
    np.testing.assert_array_equal(streams(on_loop), streams(pooled))


def test_coordinates_in_metres_are_converted_with_the_wavelength(tmp_path):
    config, site, store_url = metre_scene(tmp_path)
    users_m = [[0.3, -0.1], [0.1, 0.3]]
    with client_for(config, store_url) as client:
        body = client.post("/precoder/multiuser", json={"ler_id": "box", "users": users_m}).json()
    assert body["served"] == [True, True]
    check_from_first_principles(site, np.asarray(users_m) / METRE_WAVELENGTH_M, body, -40.0)
    assert min(body["user_power"]) > 0.2
