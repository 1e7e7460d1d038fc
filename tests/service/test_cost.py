"""Cost limits: a request that cannot finish within its deadline is refused before any work."""

from __future__ import annotations

import re
from pathlib import Path

from nearfield.solvers import METHODS
from service.cost import CostModel
from tests.service.test_app import USER, assert_error, client_for


def test_a_batch_of_optimal_users_beyond_the_deadline_is_refused_at_once(
    tiny_config: Path, tiny_store: str
):
    with client_for(tiny_config, tiny_store, heavy_timeout_s=5.0) as client:
        # one solve first: it starts the solver process and teaches the model this host
        assert (
            client.post("/precoder/optimal", json={"ler_id": "box", "user": USER}).status_code
            == 200
        )
        body = {"ler_id": "box", "users": [USER] * 1000, "method": "optimal"}
        response = client.post("/precoder/batch", json=body)
        message = assert_error(response, 422, "request_too_costly")["error"]["message"]
        assert "PRECODER_HEAVY_TIMEOUT_S" in message
        most = int(re.search(r"at most (\d+) user", message).group(1))
        assert 1 <= most < 1000
        # what the message says fits, fits
        fitting = client.post("/precoder/batch", json={**body, "users": [USER] * most})
        assert fitting.status_code == 200, fitting.text
        assert len(fitting.json()["results"]) == most


def test_when_not_even_one_user_fits_the_message_says_what_to_do(
    tiny_config: Path, tiny_store: str
):
    limit = METHODS["optimal"].cost.floor_seconds / 2
    with client_for(tiny_config, tiny_store, heavy_timeout_s=limit) as client:
        response = client.post("/precoder/optimal", json={"ler_id": "box", "user": USER})
        message = assert_error(response, 422, "request_too_costly")["error"]["message"]
        assert "not even one user fits" in message
        # the real-time methods are not held to the heavy deadline
        assert client.post("/precoder", json={"ler_id": "box", "user": USER}).status_code == 200


def test_the_compute_budget_holds_the_threaded_methods(tiny_config: Path, tiny_store: str):
    with client_for(tiny_config, tiny_store, compute_budget_s=1e-6, max_batch=1000) as client:
        response = client.post(
            "/precoder/batch", json={"ler_id": "box", "users": [USER] * 1000, "method": "rzf"}
        )
        message = assert_error(response, 422, "request_too_costly")["error"]["message"]
        assert "PRECODER_COMPUTE_BUDGET_S" in message


def test_the_model_learns_a_slower_host(tiny_site):
    from nearfield.decompose import build_basis

    basis = build_basis(tiny_site.radio, tiny_site.points_wl)
    model = CostModel()
    prior = model.predict("rzf", basis, 10, 1.0)
    assert prior.seconds == 10 * prior.per_user_seconds
    for _ in range(30):
        model.observe("rzf", basis, 10, 10 * 100 * prior.per_user_seconds)  # 100x slower
    learnt = model.predict("rzf", basis, 10, 1.0)
    assert learnt.per_user_seconds > 50 * prior.per_user_seconds
    assert learnt.most_users == int(0.5 // learnt.per_user_seconds)
