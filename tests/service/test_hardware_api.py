"""The HTTP API on a radio with hardware: codes, their certificate, the calibration floor.

A 64-element ULA with 6-bit phase shifters and 0.5 dB attenuator steps serves a
small LER at -40 dB. Every answer is checked from first principles: the weights
recomputed from the codes by the radio's own formula, ``P(r) = |w^H a(r)|^2`` on
every LER sample from an independently built steering matrix, and with a
calibration model the bound against the threshold; the same LER without
``hardware`` answers exactly what the solver gives with ideal weights.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from nearfield.decompose import build_basis
from nearfield.solvers import dosp, solve
from nearfield.solvers.base import finalize
from nearfield.steering import steering_matrix
from precoder.config import ConfigError, load_config, parse_config, resolve_lers
from precoder.store import open_store
from tests.service.test_app import assert_error, client_for

HARDWARE = """\
    hardware:
      phase_bits: 6
      gain: {step_db: 0.5, range_db: 31}
"""
CALIBRATED = """\
    hardware:
      phase_bits: 6
      gain: {step_db: 0.5, range_db: 31}
      calibration: {phase_rms_deg: 1.0, gain_rms_db: 0.2}
      confidence: 0.999
"""
CONFIG = """\
access_points:
  ap-small:
    unit: wavelength
    array: {{kind: ula, elements: 64, spacing: 0.5, axis: y, center: [0, 0]}}
{hardware}lers:
  box:
    access_point: ap-small
    regions:
      - {{kind: rectangle, x: [60, 90], y: [0, 30]}}
    sampling_step: 1.5
    threshold_db: {threshold}
"""
USER = [70.0, -25.0]


def _served(tmp_path: Path, name: str, hardware: str, threshold: float) -> tuple[Path, str]:
    config = tmp_path / f"{name}.yaml"
    config.write_text(CONFIG.format(hardware=hardware, threshold=threshold), encoding="utf-8")
    site = resolve_lers(load_config(config))["box"]
    store = str(tmp_path / f"{name}-store")
    opened = open_store(store)
    opened.put("box", build_basis(site.radio, site.points_wl))
    opened.close()
    return config, store


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, str]]:
    tmp = tmp_path_factory.mktemp("hardware-api")
    return {
        "ideal": _served(tmp, "ideal", "", -40),
        "codes": _served(tmp, "codes", HARDWARE, -40),
        "calibrated": _served(tmp, "calibrated", CALIBRATED, -30),
        "strict": _served(tmp, "strict", CALIBRATED, -80),
    }


@pytest.fixture(scope="module")
def clients(served: dict[str, tuple[Path, str]]) -> Iterator[dict[str, TestClient]]:
    with contextlib.ExitStack() as stack:
        yield {
            name: stack.enter_context(client_for(config, store))
            for name, (config, store) in served.items()
        }


def _site(served: dict[str, tuple[Path, str]], name: str):
    return resolve_lers(load_config(served[name][0]))["box"]


def _from_codes(hardware: dict, codes: dict, scale: float) -> np.ndarray:
    """Return the weights the radio emits for ``codes``: the contract's formula, written here."""
    bits = hardware["phase_bits"]
    step = 0.0 if hardware["gain"] == "fixed" else hardware["gain"]["step_db"]
    phase = np.asarray(codes["phase"], dtype=float)
    gain = 10.0 ** (-step * np.asarray(codes["gain"], dtype=float) / 20.0)
    return scale * gain * np.exp(2j * np.pi * phase / 2**bits)


def _weights(body: dict) -> np.ndarray:
    return np.asarray(body["weights"]["re"]) + 1j * np.asarray(body["weights"]["im"])


@pytest.mark.parametrize("method", ["dosp", "rzf", "auto", "dosp-exhaustive", "optimal"])
def test_every_method_answers_codes_whose_emission_holds_the_limit(clients, served, method):
    site = _site(served, "codes")
    body = (
        clients["codes"]
        .post("/precoder", json={"ler_id": "box", "user": USER, "method": method})
        .json()
    )
    hardware = site.describe_radio()["hardware"]
    w = _from_codes(hardware, body["codes"], body["scale"])
    assert np.max(np.abs(w - _weights(body))) <= 1e-12 * np.max(np.abs(w))
    assert 0 <= min(body["codes"]["phase"]) <= max(body["codes"]["phase"]) < 64
    assert 0 <= min(body["codes"]["gain"]) <= max(body["codes"]["gain"]) <= 62
    assert np.linalg.norm(w) <= 1.0 + 1e-12
    A = steering_matrix(site.array.positions_wl, site.points_wl)
    true_max_db = 10 * np.log10(np.max(np.abs(w.conj() @ A) ** 2))
    assert true_max_db <= -40.0
    # A certificate of the emitted weights: never below the truth, and tight.
    assert true_max_db - 1e-6 <= body["max_ler_power_db"] <= true_max_db + 0.5
    a_us = steering_matrix(site.array.positions_wl, np.array([USER]))[:, 0]
    assert body["user_power"] == pytest.approx(abs(np.vdot(w, a_us)) ** 2, rel=1e-9)


def test_the_designed_codes_beat_rounding_and_keep_the_users_power(clients, served):
    site = _site(served, "codes")
    body = clients["codes"].post("/precoder", json={"ler_id": "box", "user": USER}).json()
    ideal = clients["ideal"].post("/precoder", json={"ler_id": "box", "user": USER}).json()
    assert body["user_power_db"] >= ideal["user_power_db"] - 0.5
    assert "backoff_db" not in body["details"]
    # Rounding the ideal weights to the same radio's codes breaks the limit by far.
    w = _weights(ideal)
    step = 0.5
    top = np.abs(w).max()
    gain = np.clip(np.round(-20 * np.log10(np.abs(w) / top) / step), 0, 62)
    phase = np.round(np.angle(w) / (2 * np.pi) * 64) % 64
    rounded = top * 10 ** (-step * gain / 20) * np.exp(2j * np.pi * phase / 64)
    A = steering_matrix(site.array.positions_wl, site.points_wl)
    rounded_db = 10 * np.log10(np.max(np.abs(rounded.conj() @ A) ** 2))
    assert rounded_db > body["max_ler_power_db"] + 5.0


def test_calibration_bound_holds_the_limit_and_the_floor_is_reported(clients):
    body = clients["calibrated"].post("/precoder", json={"ler_id": "box", "user": USER}).json()
    assert body["max_ler_power_hardware_db"] <= body["threshold_db"] + 1e-9
    assert body["max_ler_power_db"] <= body["max_ler_power_hardware_db"]
    assert body["calibration_floor_db"] < body["threshold_db"]
    (ler,) = clients["calibrated"].get("/lers").json()["lers"]
    assert ler["calibration_floor_db"] == pytest.approx(body["calibration_floor_db"])
    assert not [w for w in ler["warnings"] if "calibration" in w]
    basis = clients["calibrated"].get("/ler/box/basis").json()
    assert basis["calibration_floor_db"] == pytest.approx(body["calibration_floor_db"])
    assert basis["radio"]["hardware"]["calibration"] == {"phase_rms_deg": 1.0, "gain_rms_db": 0.2}


def test_a_floor_above_the_limit_backs_off_and_says_so_everywhere(clients):
    body = clients["strict"].post("/precoder", json={"ler_id": "box", "user": USER}).json()
    floor = body["calibration_floor_db"]
    assert floor > -80.0
    assert body["max_ler_power_hardware_db"] <= -80.0 + 1e-9
    assert body["details"]["backoff_db"] >= floor - (-80.0) - 0.01
    (warning,) = [w for w in body["warnings"] if "calibration" in w]
    assert f"{floor:.2f} dB" in warning
    assert "-80.00 dB" in warning
    (ler,) = clients["strict"].get("/lers").json()["lers"]
    assert any(f"holds at best {floor:.2f} dB" in w for w in ler["warnings"])
    assert clients["strict"].get("/ler/box/basis").json()["warnings"]


def test_batch_and_binary_answers_carry_the_codes(clients):
    users = [USER, [75.0, -20.0], [40.0, 10.0]]
    batch = clients["codes"].post("/precoder/batch", json={"ler_id": "box", "users": users})
    results = batch.json()["results"]
    for user, result in zip(users, results, strict=True):
        one = clients["codes"].post("/precoder", json={"ler_id": "box", "user": user}).json()
        assert result["codes"] == one["codes"]
        assert result["max_ler_power_db"] <= -40.0
    binary = clients["codes"].post(
        "/precoder",
        json={"ler_id": "box", "user": USER},
        headers={"Accept": "application/octet-stream"},
    )
    assert binary.headers["X-Precoder-Codes"] == "uint32"
    n = int(binary.headers["X-Precoder-Elements"])
    w = np.frombuffer(binary.content, "<c16", count=n)
    phase = np.frombuffer(binary.content, "<u4", count=n, offset=16 * n)
    gain = np.frombuffer(binary.content, "<u4", count=n, offset=20 * n)
    scale = float(binary.headers["X-Precoder-Scale"])
    hardware = {"phase_bits": 6, "gain": {"step_db": 0.5}}
    expected = _from_codes(hardware, {"phase": phase, "gain": gain}, scale)
    assert np.max(np.abs(w - expected)) <= 1e-12 * np.max(np.abs(w))


def test_multiuser_on_phase_shifters_is_refused_saying_why(clients):
    response = clients["codes"].post(
        "/precoder/multiuser", json={"ler_id": "box", "users": [USER, [75.0, -20.0]]}
    )
    body = assert_error(response, 422, "invalid_request")
    assert "one stream" in body["error"]["message"]


def test_without_hardware_the_answer_is_the_ideal_solvers_bit_for_bit(clients, served):
    site = _site(served, "ideal")
    body = clients["ideal"].post("/precoder", json={"ler_id": "box", "user": USER}).json()
    assert not {"codes", "max_ler_power_hardware_db", "calibration_floor_db"} & set(body)
    basis = open_store(served["ideal"][1]).get("box").basis
    a_us = basis.steering_vector(USER)
    direct = finalize(basis, a_us, dosp.solve(basis, a_us, 1e-4), 1e-4, "dosp")
    assert np.array_equal(_weights(body), direct.weights)
    assert np.array_equal(solve("dosp", basis, a_us, 1e-4).weights, direct.weights)
    assert site.radio.hardware is None


@pytest.mark.parametrize(
    ("block", "key"),
    [
        ("{phase_bits: 0}", "phase_bits"),
        ("{phase_bits: 6, gain: {step_db: -0.5, range_db: 31}}", "gain.step_db"),
        ("{phase_bits: 6, gain: {step_db: 0.5, range_db: 0.2}}", "gain"),
        ("{phase_bits: 6, gain: {step_db: .nan, range_db: 31}}", "gain.step_db"),
        ("{phase_bits: 6, calibration: {phase_rms_deg: 90}}", "calibration.phase_rms_deg"),
        ("{phase_bits: 6, calibration: {gain_rms_db: -1}}", "calibration.gain_rms_db"),
        ("{phase_bits: 6, confidence: 1.0}", "confidence"),
        ("{phase_bits: 6, gain: loud}", "gain"),
        ("{phase_bits: 6, colour: red}", "colour"),
    ],
)
def test_bad_hardware_is_refused_naming_the_key(block, key):
    import yaml

    text = CONFIG.format(hardware=f"    hardware: {block}\n", threshold=-40)
    with pytest.raises(ConfigError) as error:
        parse_config(yaml.safe_load(text))
    assert f"access_points.ap-small.hardware.{key}" in str(error.value)


@pytest.mark.parametrize("bad", [0.0, np.nan], ids=["zero", "nan"])
def test_a_method_without_weights_still_gets_emitted_codes_that_hold_the_limit(served, bad):
    from nearfield.solvers.emitted import solve_emitted
    from nearfield.solvers.results import Solution

    site = _site(served, "codes")
    basis = open_store(served["codes"][1]).get("box").basis
    from nearfield.basis import with_hardware

    basis = with_hardware(basis, site.radio.hardware)
    a_us = basis.steering_vector(USER)

    def nothing(b, a, t):
        return Solution(weights=np.full(b.n_elements, bad, dtype=complex))

    p = solve_emitted(nothing, basis, a_us, 1e-4, "test")
    A = steering_matrix(site.array.positions_wl, site.points_wl)
    assert np.max(np.abs(p.weights.conj() @ A) ** 2) <= 1e-4
    assert p.user_power > 1e-4  # MRT's codes, backed off: the user still served
    assert any("zero weights" in w for w in p.warnings)
