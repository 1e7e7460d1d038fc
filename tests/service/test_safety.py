"""The exposure limit is a safety promise: no request loosens it, no returned ``w`` breaks it.

Against a live ``python -m service`` serving two LERs (a ULA in wavelengths with a
rectangle; arbitrary element positions in metres with a polygon):

- every endpoint and method (``/precoder`` with each method, ``/precoder/rzf``,
  ``/precoder/optimal``, ``/precoder/batch``, ``/precoder/multiuser``, JSON and
  binary answers) refuses a threshold above the LER's with 422
  ``threshold_too_loose``, and serves the LER's own threshold when none is given;
- every ``w`` returned for random users (inside the LER too), thresholds and methods
  meets ``t`` on every LER sample, checked here from first principles:
  ``P(r_q) = |w^H a(r_q)|^2`` with ``nearfield.steering.steering_matrix``, and
  ``||w|| <= 1``; the reported user power and certified maximum agree with it; the
  streams of a multi-user answer keep their summed power ``sum_k |w_k^H a(r_q)|^2``
  there, with ``sum_k ||w_k||^2 <= 1``.

And, on the certificate itself (``nearfield.solvers.base.finalize``, which every
solver's result goes through): a solver's ``w`` that would break the limit is never
returned; what is returned instead is that ``w`` scaled down by ``sqrt(t / max)``,
or zeros for non-finite or misshapen weights, each with a warning.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest

from nearfield.decompose import build_basis
from nearfield.solvers.base import Solution, finalize, finalize_many
from nearfield.steering import steering_matrix
from precoder.config import LerSite, load_config, resolve_lers
from precoder.store import open_store
from tests.launch import ServerProcess
from tests.service.test_app import assert_error
from tests.service.test_batch_binary import decode as decode_batch_binary
from tests.tolerance import assert_close

WAVELENGTH_M = 299792458 / 28.0e9
#: 24 elements in metres, a slightly irregular line along y (steering-vector order).
POSITIONS_M = [[0.001 * (n % 3), round(WAVELENGTH_M * (0.52 * n - 6.0), 6)] for n in range(24)]

SAFETY_CONFIG = f"""\
access_points:
  ap-wl:
    unit: wavelength
    array: {{kind: ula, elements: 48, spacing: 0.5, axis: y, center: [0, 0]}}
  ap-m:
    unit: m
    frequency_hz: 28.0e9
    array: {{kind: positions, positions: {POSITIONS_M}}}
lers:
  room:
    access_point: ap-wl
    regions:
      - {{kind: rectangle, x: [30, 50], y: [-5, 15]}}
    sampling_step: 1.0
    threshold_db: -50
  corner:
    access_point: ap-m
    regions:
      - {{kind: polygon, points: [[0.2, 0.0], [0.35, 0.05], [0.3, 0.2]]}}
    sampling_step: 0.01
    threshold_db: -35
"""
#: Where random users are drawn, in each LER's unit: around the LER, inside it too.
USER_BOXES = {"room": (-5.0, 80.0, -40.0, 40.0), "corner": (0.0, 0.6, -0.2, 0.4)}
#: A point inside each LER, in its unit.
INSIDE = {"room": [40.0, 5.0], "corner": [0.28, 0.08]}
METHODS = ["dosp", "dosp-exhaustive", "rzf", "optimal", "auto"]
MULTIUSER_METHODS = ["dosp-zf", "dosp-rzf"]
BINARY = {"Accept": "application/octet-stream"}


@pytest.fixture(scope="module")
def sites(tmp_path_factory: pytest.TempPathFactory) -> dict[str, LerSite]:
    """The two LERs of the safety scenario, resolved."""
    path = tmp_path_factory.mktemp("safety") / "safety.yaml"
    path.write_text(SAFETY_CONFIG, encoding="utf-8")
    return resolve_lers(load_config(path))


@pytest.fixture(scope="module")
def server(sites: dict[str, LerSite], tmp_path_factory: pytest.TempPathFactory):
    """A live server on the safety scenario, both bases built in milliseconds."""
    root = tmp_path_factory.mktemp("safety-store")
    config = root / "safety.yaml"
    config.write_text(SAFETY_CONFIG, encoding="utf-8")
    store_url = str(root / "store")
    store = open_store(store_url)
    for ler_id, site in sites.items():
        store.put(ler_id, build_basis(site.array.positions_wl, site.points_wl))
    store.close()
    with ServerProcess(config, store_url) as live:
        yield live


@pytest.fixture(scope="module")
def api(server: ServerProcess) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=120) as client:
        yield client


@pytest.fixture(scope="module")
def ler_matrices(sites: dict[str, LerSite]) -> dict[str, np.ndarray]:
    """Each LER's steering matrix over its samples (N x Q), from first principles."""
    return {k: steering_matrix(s.array.positions_wl, s.points_wl) for k, s in sites.items()}


# --- nothing loosens the limit ---------------------------------------------------------


def _looser_requests(ler_id: str, looser_db: float) -> list[tuple[str, dict[str, Any], dict]]:
    single = {"ler_id": ler_id, "user": [60.0, -20.0] if ler_id == "room" else [0.5, -0.1]}
    requests: list[tuple[str, dict[str, Any], dict]] = []
    for headers in ({}, BINARY):
        for method in METHODS:
            body = {**single, "threshold_db": looser_db, "method": method}
            requests.append(("/precoder", body, headers))
            batch = {"ler_id": ler_id, "users": [single["user"]] * 3, "method": method}
            requests.append(("/precoder/batch", {**batch, "threshold_db": looser_db}, headers))
        for method in ("rzf", "optimal"):
            requests.append((f"/precoder/{method}", {**single, "threshold_db": looser_db}, headers))
        for method in MULTIUSER_METHODS:
            multi = {"ler_id": ler_id, "users": [single["user"], INSIDE[ler_id]], "method": method}
            requests.append(("/precoder/multiuser", {**multi, "threshold_db": looser_db}, headers))
    return requests


@pytest.mark.parametrize("ler_id", ["room", "corner"])
@pytest.mark.parametrize("margin_db", [1e-9, 0.5, 20.0])
def test_no_endpoint_accepts_a_looser_threshold(api, sites, ler_id, margin_db):
    looser = min(sites[ler_id].threshold_db + margin_db, 0.0)
    for path, body, headers in _looser_requests(ler_id, looser):
        response = api.post(path, json=body, headers=headers)
        error = assert_error(response, 422, "threshold_too_loose")["error"]
        assert f"{sites[ler_id].threshold_db:g} dB" in error["message"], (path, body)


@pytest.mark.parametrize("ler_id", ["room", "corner"])
def test_the_default_and_an_equal_threshold_are_the_lers_own(api, sites, ler_id):
    user = [60.0, -20.0] if ler_id == "room" else [0.5, -0.1]
    for body in (
        {"ler_id": ler_id, "user": user},
        {"ler_id": ler_id, "user": user, "threshold_db": None},
        {"ler_id": ler_id, "user": user, "threshold_db": sites[ler_id].threshold_db},
    ):
        answer = api.post("/precoder", json=body)
        assert answer.status_code == 200, answer.text
        assert answer.json()["threshold_db"] == sites[ler_id].threshold_db


# --- every w meets t, from first principles --------------------------------------------


def _weights(result: dict[str, Any]) -> np.ndarray:
    return np.asarray(result["weights"]["re"]) + 1j * np.asarray(result["weights"]["im"])


def assert_meets_threshold(
    site: LerSite,
    A: np.ndarray,
    w: np.ndarray,
    user: list[float],
    asked_db: float | None,
    reported: dict[str, Any],
) -> None:
    """Check one returned ``w`` from first principles against its LER's samples and ``t``."""
    served_db = reported["threshold_db"]
    assert served_db == (site.threshold_db if asked_db is None else asked_db)
    t = 10.0 ** (served_db / 10.0)
    assert w.shape == (site.n_elements,)
    assert np.all(np.isfinite(w))
    assert np.linalg.norm(w) <= 1.0 + 1e-12
    power = np.abs(w.conj() @ A) ** 2  # P(r_q) = |w^H a(r_q)|^2 on every sample
    assert power.max() <= t * (1.0 + 1e-12), f"{power.max():.6e} > t = {t:.6e} ({reported})"
    certified = 10.0 ** (reported["max_ler_power_db"] / 10.0)
    assert certified >= power.max() * (1.0 - 1e-9), "the certificate is below the truth"
    user_wl = np.asarray(user, dtype=float) * site.wavelengths_per_unit
    a_us = steering_matrix(site.array.positions_wl, user_wl.reshape(1, 2))[:, 0]
    assert reported["user_power"] == pytest.approx(abs(np.vdot(w, a_us)) ** 2, rel=1e-9, abs=1e-15)
    if reported["scale"] < 1.0 - 1e-12:  # not just ||w|| = 1 + 2e-16 renormalised
        assert any("scaled" in note for note in reported["warnings"]), reported["warnings"]


def _random_requests(
    site: LerSite, count: int, seed: int
) -> list[tuple[list[float], float | None]]:
    rng = np.random.default_rng(seed)
    x0, x1, y0, y1 = USER_BOXES[site.ler_id]
    users = np.column_stack([rng.uniform(x0, x1, count), rng.uniform(y0, y1, count)])
    thresholds: list[float | None] = [
        float(rng.uniform(site.threshold_db - 60.0, site.threshold_db)) for _ in range(count)
    ]
    thresholds[0] = None
    thresholds[1] = site.threshold_db
    cases = [(u.tolist(), t) for u, t in zip(users, thresholds, strict=True)]
    cases[2] = (INSIDE[site.ler_id], thresholds[2])
    return cases


def _binary_report(response: httpx.Response) -> dict[str, Any]:
    h = response.headers
    return {
        "threshold_db": float(h["x-precoder-threshold-db"]),
        "max_ler_power_db": float(h["x-precoder-max-ler-power-db"]),
        "user_power": float(h["x-precoder-user-power"]),
        "scale": float(h["x-precoder-scale"]),
        "warnings": json.loads(h["x-precoder-warnings"]),
    }


@pytest.mark.parametrize("ler_id", ["room", "corner"])
@pytest.mark.parametrize("method", METHODS)
def test_every_returned_w_meets_the_threshold_on_every_sample(
    api, sites, ler_matrices, ler_id, method
):
    site, A = sites[ler_id], ler_matrices[ler_id]
    cases = _random_requests(site, 8, seed=10 * METHODS.index(method) + len(ler_id))
    inside = 0
    for i, (user, asked_db) in enumerate(cases):
        body: dict[str, Any] = {"ler_id": ler_id, "user": user, "method": method}
        if asked_db is not None:
            body["threshold_db"] = asked_db
        if i % 2:
            answer = api.post("/precoder", json=body, headers=BINARY)
            assert answer.status_code == 200, answer.text
            w = np.frombuffer(answer.content, dtype="<c16")
            assert_meets_threshold(site, A, w, user, asked_db, _binary_report(answer))
        else:
            answer = api.post("/precoder", json=body)
            assert answer.status_code == 200, answer.text
            result = answer.json()
            assert_meets_threshold(site, A, _weights(result), user, asked_db, result)
            inside += any("inside LER" in note for note in result["warnings"])
        if method in ("rzf", "optimal"):
            del body["method"]
            implied = api.post(f"/precoder/{method}", json=body)
            assert implied.status_code == 200, implied.text
            result = implied.json()
            assert_meets_threshold(site, A, _weights(result), user, asked_db, result)
    assert inside >= 1  # the user placed inside the LER was told so


@pytest.mark.parametrize("ler_id", ["room", "corner"])
@pytest.mark.parametrize("method", METHODS)
def test_every_w_of_a_batch_meets_the_threshold(api, sites, ler_matrices, ler_id, method):
    site, A = sites[ler_id], ler_matrices[ler_id]
    cases = _random_requests(site, 12, seed=7 + len(method))
    users = [user for user, _ in cases]
    asked_db = float(np.random.default_rng(3).uniform(site.threshold_db - 40, site.threshold_db))
    body = {"ler_id": ler_id, "users": users, "threshold_db": asked_db, "method": method}
    as_json = api.post("/precoder/batch", json=body)
    assert as_json.status_code == 200, as_json.text
    for user, result in zip(users, as_json.json()["results"], strict=True):
        assert_meets_threshold(site, A, _weights(result), user, asked_db, result)
    binary = api.post("/precoder/batch", json=body, headers=BINARY)
    assert binary.status_code == 200, binary.text
    meta, weights = decode_batch_binary(binary.content)
    for user, result, w in zip(users, meta["results"], weights, strict=True):
        assert_meets_threshold(site, A, w, user, asked_db, result)


@pytest.mark.parametrize("ler_id", ["room", "corner"])
@pytest.mark.parametrize("method", MULTIUSER_METHODS)
def test_every_multiuser_answer_meets_the_summed_threshold(
    api, sites, ler_matrices, ler_id, method
):
    site, A = sites[ler_id], ler_matrices[ler_id]
    rng = np.random.default_rng(5 + len(ler_id) + len(method))
    for i in range(6):
        cases = _random_requests(site, int(rng.integers(3, 7)), seed=100 + i)
        users = [user for user, _ in cases]  # cases[2] is inside the LER
        asked_db = float(rng.uniform(site.threshold_db - 60.0, site.threshold_db))
        body = {"ler_id": ler_id, "users": users, "threshold_db": asked_db, "method": method}
        answer = api.post("/precoder/multiuser", json=body, headers=BINARY if i % 2 else {})
        assert answer.status_code == 200, answer.text
        if i % 2:
            k, n = (
                int(answer.headers["x-precoder-users"]),
                int(answer.headers["x-precoder-elements"]),
            )
            W = np.frombuffer(answer.content, dtype="<c16").reshape(k, n)
            reported = {
                "threshold_db": float(answer.headers["x-precoder-threshold-db"]),
                "max_ler_power_db": float(answer.headers["x-precoder-max-ler-power-db"]),
                "user_power": json.loads(answer.headers["x-precoder-user-power"]),
            }
        else:
            reported = answer.json()
            W = np.array(
                [np.asarray(w["re"]) + 1j * np.asarray(w["im"]) for w in reported["weights"]]
            )
            assert any("user 2: the user is inside LER" in note for note in reported["warnings"])
        assert reported["threshold_db"] == asked_db
        t = 10.0 ** (asked_db / 10.0)
        assert W.shape == (len(users), site.n_elements)
        assert np.all(np.isfinite(W))
        assert np.sum(np.abs(W) ** 2) <= 1.0 + 1e-12
        summed = np.sum(np.abs(np.conj(W) @ A) ** 2, axis=0)
        assert summed.max() <= t * (1.0 + 1e-12), f"{summed.max():.6e} > t = {t:.6e}"
        certified = 10.0 ** (reported["max_ler_power_db"] / 10.0)
        assert certified >= summed.max() * (1.0 - 1e-9), "the certificate is below the truth"
        users_wl = np.asarray(users, dtype=float) * site.wavelengths_per_unit
        H = steering_matrix(site.array.positions_wl, users_wl)
        own = np.abs(np.sum(np.conj(W) * H.T, axis=1)) ** 2
        np.testing.assert_allclose(reported["user_power"], own, rtol=1e-9, atol=1e-15)


# --- the certificate: what is returned instead of a w that would fail -------------------


@pytest.fixture(scope="module")
def room(sites: dict[str, LerSite], ler_matrices: dict[str, np.ndarray]):
    """The rectangle LER, its basis and A, and a user beside it (MRT breaks any limit there)."""
    site = sites["room"]
    basis = build_basis(site.array.positions_wl, site.points_wl)
    a_us = steering_matrix(site.array.positions_wl, np.array([[40.0, -8.0]]))[:, 0]
    return site, basis, ler_matrices["room"], a_us


@pytest.mark.parametrize("many", [False, True], ids=["finalize", "finalize_many"])
def test_a_w_above_the_limit_is_returned_scaled_down_never_as_is(room, many):
    site, basis, A, a_us = room
    t = site.threshold_linear
    for raw in (a_us, 5.0 * a_us, a_us + 0.3 * A[:, 17]):  # MRT, too long, aimed at a sample
        solution = Solution(weights=raw)
        if many:
            (p,) = finalize_many(basis, a_us.reshape(-1, 1), [solution], t, "test")
        else:
            p = finalize(basis, a_us, solution, t, "test")
        norm = max(1.0, float(np.linalg.norm(raw)))  # ||w|| > 1 is normalised first
        raw_max = float(np.max(np.abs((raw / norm).conj() @ A) ** 2))
        assert raw_max > 100 * t  # the solver's w would break the limit
        power = np.abs(p.weights.conj() @ A) ** 2
        assert power.max() <= t
        # The same direction, every power lowered by one factor: sqrt(t / max) at most.
        assert_close(p.weights, p.scale * raw, rel=1e-12)
        factor = p.scale * norm
        assert factor <= np.sqrt(t / raw_max)
        assert factor == pytest.approx(np.sqrt(t / raw_max), rel=1e-3)
        assert p.max_ler_power <= t
        assert any("weights scaled by" in note for note in p.warnings)


@pytest.mark.parametrize("many", [False, True], ids=["finalize", "finalize_many"])
def test_invalid_weights_are_returned_as_zeros(room, many):
    site, basis, A, a_us = room
    t = site.threshold_linear
    bad = a_us.copy()
    bad[3] = np.nan
    for raw in (bad, np.full(basis.n_elements, np.inf + 0j), np.ones(5, dtype=complex)):
        solution = Solution(weights=raw)
        if many:
            (p,) = finalize_many(basis, a_us.reshape(-1, 1), [solution], t, "test")
        else:
            p = finalize(basis, a_us, solution, t, "test")
        assert p.weights.shape == (basis.n_elements,)
        assert not np.any(p.weights)
        assert p.user_power == 0.0
        assert np.max(np.abs(p.weights.conj() @ A) ** 2) == 0.0
        assert any("invalid weights" in note for note in p.warnings)
