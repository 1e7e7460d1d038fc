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


def test_costly_requests_share_the_hosts_compute_slots_and_are_refused_at_once_past_them(
    tiny_config: Path, tiny_store: str, tmp_path: Path
):
    import os
    import threading
    import time

    from service.slots import HostSlots

    slots = HostSlots(tmp_path / "compute", 1)
    body = {"ler_id": "box", "user": USER}
    # Every request counts as costly here (min 0): the host's one slot is what they share.
    settings = {"compute_slots": 1, "compute_slots_dir": slots.directory,
                "compute_slot_min_s": 0.0, "compute_budget_s": 2.0}  # fmt: skip
    with client_for(tiny_config, tiny_store, **settings) as client:
        assert client.post("/precoder", json=body).status_code == 200  # a free slot
        # Another process of the host holds it for 100 s more: past the 2 s budget.
        held = slots.try_acquire(time.time() + 100)
        assert held is not None
        start = time.perf_counter()
        busy = client.post("/precoder", json=body)
        elapsed = time.perf_counter() - start
        message = assert_error(busy, 429, "solver_busy")["error"]["message"]
        assert "PRECODER_COMPUTE_SLOTS" in message
        assert int(busy.headers["Retry-After"]) >= 99
        assert elapsed < 0.1, f"refused after {elapsed:.3f} s"
        os.close(held)
        # Held for 0.4 s more: within the budget, so the request waits for it.
        held = slots.try_acquire(time.time() + 0.4)
        assert held is not None
        threading.Timer(0.4, os.close, args=(held,)).start()
        start = time.perf_counter()
        assert client.post("/precoder", json=body).status_code == 200
        assert time.perf_counter() - start >= 0.35
    # With the default threshold the real-time path never waits for a slot.
    held = slots.try_acquire(time.time() + 100)
    try:
        defaults = {"compute_slots": 1, "compute_slots_dir": slots.directory}
        with client_for(tiny_config, tiny_store, **defaults) as client:
            assert client.post("/precoder", json=body).status_code == 200
    finally:
        os.close(held)
