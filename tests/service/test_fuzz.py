"""Property-based fuzzing of the live server from ``openapi.yaml`` (schemathesis).

Every operation of the document is called with schema-generated requests, valid
(positive) and invalid (negative), against a real ``python -m service`` on a free
port serving a small scenario (N = 32, Q = 121, the LER named ``room-a`` like the
document's examples). Each answer must pass schemathesis' checks (no 5xx; status
code, content type, headers and body as documented; invalid data refused; valid
data accepted; unsupported HTTP methods 405 with ``Allow``) and ours:

- every error has exactly the documented shape ``{"error": {"code", "message"}}``
  as JSON, whatever the ``Accept`` header asked for;
- every 200 precoder answer (JSON or binary, single or batch) carries ``w``s
  with ``||w|| <= 1`` whose power ``|w^H a(r_q)|^2``, computed here from first
  principles, stays at or below the answer's threshold on every LER sample;
  a multi-user answer's streams, with ``sum_k ||w_k||^2 <= 1``, keep their
  summed power ``sum_k |w_k^H a(r_q)|^2`` there.

What the document cannot say: the LER ids and each LER's threshold come from the
server's configuration. The generator is therefore helped, never forced: a
generated string ``ler_id`` is sometimes replaced by the configured one and a
generated in-range ``threshold_db`` sometimes drawn below the LER's, which keeps
every body exactly as valid or invalid for the schema as it was, so the 200 paths
are fuzzed as well as the 404 and 422 ones. The one schema-valid body the
contract refuses, a threshold looser than the LER's (422 ``threshold_too_loose``,
stated in the document's description of ``threshold_db``), passes the acceptance
check only when the threshold sent really is looser than the LER's; so do the
pattern endpoint's empty ``window`` (a minimum not below its maximum), only when
the window sent really is empty, and, for ``POST /precoder/multiuser``, two users
at the same position (``duplicate_users``), more users than ``PRECODER_MAX_USERS``
(``too_many_users``) and ``min_sir_db`` with a method it does not apply to, each only
when the body really is so.

Bounded for CI: deterministic generation (``derandomize``, the same cases every
run), ``MAX_EXAMPLES`` generated cases per operation on top of the schema's
examples and the coverage phase's boundary cases.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import requests
import schemathesis
import yaml
from hypothesis import strategies as st
from schemathesis.checks import CheckContext
from schemathesis.specs.openapi.checks import positive_data_acceptance

from nearfield.decompose import build_basis
from nearfield.steering import steering_matrix
from precoder.config import ConfigError, parse_config, resolve_lers, resolve_runtime_ler
from precoder.store import open_store
from precoder.store.common import is_ler_id
from tests.conftest import ROOT
from tests.launch import ServerProcess
from tests.service.test_batch_binary import decode as decode_batch_binary

#: The fuzzed server's configuration: the document's example LER id, a small array.
FUZZ_CONFIG = """\
access_points:
  ap-wall:
    unit: wavelength
    array: {kind: ula, elements: 32, spacing: 0.5, axis: y, center: [0, 0]}
lers:
  room-a:
    access_point: ap-wall
    regions:
      - {kind: rectangle, x: [40, 60], y: [0, 20]}
    sampling_step: 2
    threshold_db: -80
"""
LER_ID = "room-a"
CONFIG = parse_config(yaml.safe_load(FUZZ_CONFIG))
SITE = resolve_lers(CONFIG)[LER_ID]
#: The LER's steering matrix (N x Q), from first principles.
A_LER = steering_matrix(SITE.array.positions_wl, SITE.points_wl)
#: Generated cases per operation (the examples and coverage phases come on top).
MAX_EXAMPLES = 100
#: Relative slack of the first-principles power check (the certificate keeps 1e-9).
POWER_RTOL = 1e-7

BINARY_OPERATIONS = [
    "post_precoder",
    "post_precoder_optimal",
    "post_precoder_rzf",
    "post_precoder_batch",
    "post_precoder_multiuser",
    "get_ler_basis",
]
#: The fuzzed server's PRECODER_MAX_STEERING_BYTES: runtime LERs of at most ~20k samples.
MAX_STEERING_BYTES = 32 * 20_000 * 48
#: The fuzzed server's PRECODER_MAX_USERS (the default).
MAX_USERS = 16

schema = schemathesis.openapi.from_path(ROOT / "openapi.yaml")
schema.config.generation.update(max_examples=MAX_EXAMPLES, deterministic=True)
# schemathesis' default request timeout: with the server's deadlines below it, a request
# that could not finish in time is refused at once (422 request_too_costly), never slow.
schema.config.update(request_timeout=10)
DEADLINE_S = "8"


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """A live server on the fuzz scenario (its basis builds in milliseconds)."""
    root = tmp_path_factory.mktemp("fuzz")
    config = root / "fuzz.yaml"
    config.write_text(FUZZ_CONFIG, encoding="utf-8")
    store_url = str(root / "store")
    store = open_store(store_url)
    store.put(LER_ID, build_basis(SITE.array.positions_wl, SITE.points_wl))
    store.close()
    env = {
        "PRECODER_HEAVY_TIMEOUT_S": DEADLINE_S,
        "PRECODER_COMPUTE_BUDGET_S": DEADLINE_S,
        # A generated runtime LER that resolves builds in well under a second, or is refused.
        "PRECODER_MAX_STEERING_BYTES": str(MAX_STEERING_BYTES),
    }
    with ServerProcess(config, store_url, env=env) as server:
        yield server


@pytest.fixture(scope="module")
def session() -> Iterator[requests.Session]:
    """One keep-alive HTTP session for every fuzzed request."""
    with requests.Session() as s:
        yield s


@schema.hook
def flatmap_body(_context: schemathesis.HookContext, body: Any) -> st.SearchStrategy[Any]:
    """Return a strategy that sometimes aims a generated body at the configured LER.

    A string ``ler_id`` replaced by another string, or a threshold in the
    schema's range by another one in it, leaves the body exactly as valid (or
    invalid) for the schema as it was: only the server's verdict can change.
    """
    if not isinstance(body, dict) or not isinstance(body.get("ler_id"), str):
        return st.just(body)
    aimed = {**body, "ler_id": LER_ID}
    variants = [st.just(body), st.just(aimed)]
    threshold = aimed.get("threshold_db")
    in_range = isinstance(threshold, int | float) and not isinstance(threshold, bool)
    if in_range and -300.0 <= threshold <= 0.0:
        stricter = st.floats(-300.0, SITE.threshold_db).map(lambda t: {**aimed, "threshold_db": t})
        variants.append(stricter)
    return st.one_of(variants)


@schema.hook
def flatmap_path_parameters(
    _context: schemathesis.HookContext, path_parameters: dict[str, Any] | None
) -> st.SearchStrategy[dict[str, Any] | None]:
    """Return a strategy that sometimes aims ``/ler/{ler_id}/basis`` at the configured LER."""
    if not isinstance(path_parameters, dict) or not isinstance(path_parameters.get("ler_id"), str):
        return st.just(path_parameters)
    return st.sampled_from([path_parameters, {**path_parameters, "ler_id": LER_ID}])


def _json(response: schemathesis.Response) -> Any:
    try:
        return response.json()
    except ValueError:
        return None


def _header(response: schemathesis.Response, name: str) -> str:
    values = response.headers.get(name.lower()) or [""]
    return values[0]


def contract_error_shape(
    _ctx: CheckContext, response: schemathesis.Response, _case: schemathesis.Case
) -> bool | None:
    """Check that an error answer is exactly ``{"error": {"code", "message"}}`` as JSON."""
    if response.status_code < 400:
        return None
    content_type = _header(response, "content-type")
    assert content_type.startswith("application/json"), (
        f"error {response.status_code} has content type {content_type!r}"
    )
    body = _json(response)
    assert isinstance(body, dict), f"not the error shape: {body!r}"
    assert set(body) == {"error"}, f"not the error shape: {body!r}"
    error = body["error"]
    assert isinstance(error, dict), f"not the error shape: {body!r}"
    assert set(error) == {"code", "message"}, f"not the error shape: {body!r}"
    for key in ("code", "message"):
        assert isinstance(error[key], str), f"error {key} is not a string: {body!r}"
        assert error[key], f"empty error {key}: {body!r}"
    return True


def _assert_meets_threshold(w: np.ndarray, threshold_db: float, reported_db: float) -> None:
    """Check one ``w`` (N,) or the K streams of a multi-user answer (K, N), summed."""
    assert w.shape[-1] == SITE.n_elements, f"{w.shape[-1]} weights"
    assert np.linalg.norm(w) <= 1.0 + 1e-12, f"||w|| = {np.linalg.norm(w)}"
    worst = float(np.max(np.sum(np.abs(np.atleast_2d(w).conj() @ A_LER) ** 2, axis=0)))
    t_linear = 10.0 ** (threshold_db / 10.0)
    assert worst <= t_linear * (1 + POWER_RTOL), f"max LER power {worst:.3e} > t = {t_linear:.3e}"
    assert threshold_db <= SITE.threshold_db, f"served threshold {threshold_db} dB"
    assert 10.0 ** (reported_db / 10.0) >= worst * (1 - POWER_RTOL), "certificate below the truth"


def _weights(result: dict[str, Any]) -> np.ndarray:
    return np.asarray(result["weights"]["re"]) + 1j * np.asarray(result["weights"]["im"])


def weights_meet_the_threshold(
    _ctx: CheckContext, response: schemathesis.Response, case: schemathesis.Case
) -> bool | None:
    """Check from first principles every ``w`` of a 200 precoder answer against ``t``."""
    if response.status_code != 200 or not case.path.startswith("/precoder"):
        return None
    binary = _header(response, "content-type").startswith("application/octet-stream")
    if case.path == "/precoder/multiuser":
        if binary:
            k, n = (int(_header(response, f"x-precoder-{h}")) for h in ("users", "elements"))
            W = np.frombuffer(response.content, dtype="<c16").reshape(k, n)
            threshold_db = float(_header(response, "x-precoder-threshold-db"))
            reported_db = float(_header(response, "x-precoder-max-ler-power-db"))
        else:
            body = _json(response)
            W = np.array([np.asarray(w["re"]) + 1j * np.asarray(w["im"]) for w in body["weights"]])
            threshold_db, reported_db = body["threshold_db"], body["max_ler_power_db"]
        _assert_meets_threshold(W, threshold_db, reported_db)
        return True
    if binary and case.path == "/precoder/batch":
        meta, weights = decode_batch_binary(response.content)
        for result, w in zip(meta["results"], weights, strict=True):
            _assert_meets_threshold(w, result["threshold_db"], result["max_ler_power_db"])
        return True
    if binary:
        w = np.frombuffer(response.content, dtype="<c16")
        assert w.shape[0] == int(_header(response, "x-precoder-elements"))
        threshold_db = float(_header(response, "x-precoder-threshold-db"))
        _assert_meets_threshold(
            w, threshold_db, float(_header(response, "x-precoder-max-ler-power-db"))
        )
        return True
    body = _json(response)
    results = body.get("results", [body])
    for result in results:
        _assert_meets_threshold(
            _weights(result), result["threshold_db"], result["max_ler_power_db"]
        )
    return True


def accepted_unless_threshold_too_loose(
    ctx: CheckContext, response: schemathesis.Response, case: schemathesis.Case
) -> bool | None:
    """Run schemathesis' valid-data-is-accepted check, except on a truly looser threshold.

    The contract refuses a schema-valid ``threshold_db`` above the LER's configured
    one with 422 ``threshold_too_loose``; such a refusal is accepted only when the
    request named the configured LER with a threshold above its own.
    """
    body = _json(response)
    code = body.get("error", {}).get("code") if isinstance(body, dict) else None
    too_loose = code == "threshold_too_loose"
    if response.status_code == 422 and too_loose:
        # A body's threshold, or the pattern endpoint's query parameter.
        sent = case.body if isinstance(case.body, dict) else dict(case.query or {})
        ler_id = sent.get("ler_id", (case.path_parameters or {}).get("ler_id"))
        assert ler_id == LER_ID, f"threshold_too_loose for {sent!r}"
        assert float(sent["threshold_db"]) > SITE.threshold_db, f"stricter one refused: {sent!r}"
        return True
    if response.status_code == 422 and case.path == "/ler/{ler_id}/pattern":
        # The document's other refusal: a window whose minimum is not below its maximum.
        try:
            window = [float(v) for v in str((case.query or {}).get("window", "")).split(",")]
        except ValueError:
            window = []  # not the schema's form: a negative case, judged as such below
        if len(window) == 4 and not (window[0] < window[1] and window[2] < window[3]):
            return True
    sent = case.body if isinstance(case.body, dict) else {}
    if case.path == "/lers/{ler_id}" and case.method.upper() == "PUT":
        # The document says "one LER as in the configuration file": the server's verdict is
        # the configuration's own check, against its access points.
        ler_id = (case.path_parameters or {}).get("ler_id")
        if response.status_code == 409:
            assert ler_id == LER_ID, f"409 for {ler_id!r}"
            return True
        media = (case.headers or {}).get("Content-Type", "application/json")
        as_json = media.startswith("application/json") and isinstance(case.body, dict)
        if response.status_code == 422 and is_ler_id(ler_id) and as_json:
            with pytest.raises(ConfigError):
                resolve_runtime_ler(
                    CONFIG.access_points, str(ler_id), case.body, MAX_STEERING_BYTES
                )
            return True
    if case.path == "/lers/{ler_id}" and response.status_code in (404, 409):
        return True  # GET/DELETE of an LER that does not exist, or of the configuration's
    if response.status_code == 422 and case.path == "/precoder/multiuser":
        if code == "duplicate_users":  # the body was valid: users is a list of pairs
            users = [tuple(float(v) for v in u) for u in sent["users"]]
            assert len(set(users)) < len(users), f"duplicate_users for {users!r}"
            return True
        if code == "too_many_users":
            assert len(sent["users"]) > MAX_USERS, f"too_many_users for {sent!r}"
            return True
        message = body["error"]["message"]
        if code == "invalid_request" and message.startswith("min_sir_db applies"):
            assert sent.get("min_sir_db") is not None, f"{message!r} for {sent!r}"
            assert sent.get("method") != "dosp-rzf", f"{message!r} for {sent!r}"
            return True
    return positive_data_acceptance(ctx, response, case)


CHECKS: dict[str, Any] = {
    "excluded_checks": [positive_data_acceptance],
    "additional_checks": [
        accepted_unless_threshold_too_loose,
        contract_error_shape,
        weights_meet_the_threshold,
    ],
}


@schema.parametrize()
def test_every_operation_conforms_to_the_document(
    case: schemathesis.Case, fuzz_server: ServerProcess, session: requests.Session
) -> None:
    """Every generated request gets a documented answer and never a 5xx."""
    case.call_and_validate(base_url=fuzz_server.url, session=session, **CHECKS)


@schema.include(operation_id=BINARY_OPERATIONS).parametrize()
def test_binary_answers_conform_to_the_document(
    case: schemathesis.Case, fuzz_server: ServerProcess, session: requests.Session
) -> None:
    """The same with the documented binary ``Accept`` (errors stay JSON)."""
    accept = "application/x-npy" if case.path.startswith("/ler/") else "application/octet-stream"
    case.call_and_validate(
        base_url=fuzz_server.url, session=session, headers={"Accept": accept}, **CHECKS
    )
