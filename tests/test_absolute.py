"""Absolute exposure: W/m^2 with spherical spreading and element patterns, end to end."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import yaml
from fastapi.testclient import TestClient

from nearfield.decompose import build_basis
from nearfield.solvers import solve
from precoder.config import ConfigError, parse_config, resolve_lers
from precoder.store import open_store
from service.app import create_app
from service.settings import Settings

FREQUENCY_HZ = 28e9
LAMBDA_M = 299792458 / FREQUENCY_HZ
TX_W = 2.0
LIMIT = 0.01  # W/m^2

CONFIG = {
    "access_points": {
        "panel": {
            "unit": "m",
            "frequency_hz": FREQUENCY_HZ,
            "propagation": "spherical",
            "tx_power_w": TX_W,
            "element": {"pattern": "cosine", "exponent": 1.0, "normal": [1, 0, 0]},
            "array": {"kind": "upa", "rows": 6, "columns": 6, "spacing": 0.5, "plane": "yz"},
        }
    },
    "lers": {
        "bed": {
            "access_point": "panel",
            "regions": [{"kind": "box", "x": [0.8, 1.0], "y": [0.1, 0.3], "z": [-0.1, 0.1]}],
            "sampling_step": 0.02,
            "limit_w_per_m2": LIMIT,
        }
    },
}
USER_M = [0.9, -0.25, 0.05]


def density(weights, elements_wl, points_m):
    """|w^H a(r)|^2 in W/m^2 from the documented formula, one element at a time."""
    out = []
    for r in np.atleast_2d(points_m):
        total = 0j
        for w_n, x_wl in zip(weights, elements_wl, strict=True):
            x = x_wl * LAMBDA_M
            d = float(np.linalg.norm(r - x))
            cos = max(0.0, float((r - x)[0]) / d)
            a = (
                math.sqrt(TX_W)
                * cos
                * np.exp(-2j * np.pi * d / LAMBDA_M)
                / (math.sqrt(4 * math.pi) * d)
            )
            total += np.conj(w_n) * a
        out.append(abs(total) ** 2)
    return np.array(out)


@pytest.fixture(scope="module")
def ward():
    site = resolve_lers(parse_config(CONFIG))["bed"]
    return site, build_basis(site.radio, site.points_wl)


@pytest.mark.parametrize("method", ["dosp", "rzf", "optimal"])
def test_the_density_on_every_sample_stays_below_the_limit_in_w_per_m2(ward, method):
    site, basis = ward
    user_wl = np.asarray(USER_M) / LAMBDA_M
    p = solve(method, basis, basis.steering_vector(user_wl), LIMIT / basis.power_scale)
    points_m = site.points_wl * LAMBDA_M
    truth = density(p.weights, site.array.positions_wl, points_m)
    assert truth.max() <= p.max_ler_power * basis.power_scale * (1 + 1e-9)
    assert p.max_ler_power * basis.power_scale <= LIMIT * (1 + 1e-9)
    user = density(p.weights, site.array.positions_wl, np.asarray(USER_M))[0]
    assert user == pytest.approx(p.user_power * basis.power_scale, rel=1e-9)
    assert user > 0.1  # W/m^2: a usable beam at under a metre from a 2 W panel


def test_an_ler_behind_the_array_needs_no_protection():
    data = copy.deepcopy(CONFIG)
    data["lers"]["bed"]["regions"] = [
        {"kind": "box", "x": [-1.0, -0.8], "y": [0.1, 0.3], "z": [-0.1, 0.1]}
    ]
    site = resolve_lers(parse_config(data))["bed"]
    assert any("needs no protection" in w for w in site.warnings)
    basis = build_basis(site.radio, site.points_wl)
    assert basis.rank == 0
    user_wl = np.asarray(USER_M) / LAMBDA_M
    a = basis.steering_vector(user_wl)
    p = solve("dosp", basis, a, LIMIT / basis.power_scale)
    assert p.user_power == pytest.approx(float(np.vdot(a, a).real), rel=1e-12)  # MRT
    assert p.max_ler_power == 0.0


def test_the_phase_model_written_out_is_the_default_bit_for_bit():
    plain = {
        "access_points": {"ap": {"unit": "wavelength", "array": {"kind": "ula", "elements": 24}}},
        "lers": {
            "ler": {
                "access_point": "ap",
                "regions": [{"kind": "rectangle", "x": [40, 50], "y": [0, 10]}],
                "sampling_step": 1,
                "threshold_db": -60,
            }
        },
    }
    explicit = copy.deepcopy(plain)
    explicit["access_points"]["ap"]["propagation"] = "phase"
    explicit["access_points"]["ap"]["element"] = {"pattern": "isotropic"}
    a, b = (resolve_lers(parse_config(c))["ler"] for c in (plain, explicit))
    assert a.fingerprint == b.fingerprint
    wa = solve("dosp", build_basis(a.radio, a.points_wl), a.radio.steering_vector([45, 20]), 1e-6)
    wb = solve("dosp", build_basis(b.radio, b.points_wl), b.radio.steering_vector([45, 20]), 1e-6)
    np.testing.assert_array_equal(wa.weights, wb.weights)


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        (lambda c: c["lers"]["bed"].update(threshold_db=-20), "not both"),
        (lambda c: c["access_points"]["panel"].pop("tx_power_w"), "tx_power_w"),
        (lambda c: c["access_points"]["panel"].update(tx_power_w=0), "tx_power_w"),
        (lambda c: c["access_points"]["panel"]["element"].update(normal=[0, 0, 0]), "normal"),
        (lambda c: c["access_points"]["panel"]["element"].update(exponent=0), "exponent"),
        (
            lambda c: c["access_points"]["panel"]["element"].update(normal=[1, float("nan"), 0]),
            "normal",
        ),
        (lambda c: c["access_points"]["panel"].update(propagation="phase"), "tx_power_w"),
        (lambda c: c["lers"]["bed"].update(limit_w_per_m2=-1), "limit_w_per_m2"),
    ],
)
def test_bad_absolute_settings_are_refused_naming_the_key(change, expected):
    data = copy.deepcopy(CONFIG)
    change(data)
    with pytest.raises(ConfigError, match=expected):
        resolve_lers(parse_config(data))


def test_limit_in_w_per_m2_with_the_phase_model_is_refused():
    data = copy.deepcopy(CONFIG)
    ap = data["access_points"]["panel"]
    ap["propagation"] = "phase"
    ap.pop("tx_power_w")
    with pytest.raises(ConfigError, match=r"lers.bed.limit_w_per_m2: .*phase model"):
        resolve_lers(parse_config(data))


def test_the_service_answers_in_w_per_m2(ward, tmp_path):
    site, basis = ward
    config = tmp_path / "ward.yaml"
    config.write_text(yaml.safe_dump(CONFIG))
    store = str(tmp_path / "store")
    open_store(store).put("bed", basis)
    with TestClient(create_app(Settings(config=config, store=store))) as client:
        lers = client.get("/lers").json()["lers"][0]
        assert lers["limit_w_per_m2"] == pytest.approx(LIMIT)
        assert lers["threshold_db"] == pytest.approx(-20.0)
        assert lers["radio"]["power_unit"] == "W/m^2"
        assert lers["radio"]["tx_power_w"] == TX_W
        answer = client.post("/precoder", json={"ler_id": "bed", "user": USER_M}).json()
        w = np.asarray(answer["weights"]["re"]) + 1j * np.asarray(answer["weights"]["im"])
        user = density(w, site.array.positions_wl, np.asarray(USER_M))[0]
        assert answer["user_power"] == pytest.approx(user, rel=1e-9)
        assert answer["user_power_db"] == pytest.approx(10 * math.log10(user), abs=1e-9)
        truth = density(w, site.array.positions_wl, site.points_wl * LAMBDA_M).max()
        assert 10 * math.log10(truth) <= answer["max_ler_power_db"] + 1e-9
        assert answer["max_ler_power_db"] <= -20.0 + 1e-9
        # a stricter absolute limit is honoured; a looser one refused
        strict = client.post(
            "/precoder", json={"ler_id": "bed", "user": USER_M, "threshold_db": -30}
        ).json()
        assert strict["max_ler_power_db"] <= -30.0 + 1e-9
        loose = client.post(
            "/precoder", json={"ler_id": "bed", "user": USER_M, "threshold_db": -10}
        )
        assert loose.status_code == 422
        behind = client.post("/precoder", json={"ler_id": "bed", "user": [-0.5, 0.0, 0.0]})
        assert any("behind the array" in w for w in behind.json()["warnings"])
        basis_info = client.get("/ler/bed/basis").json()
        assert basis_info["radio"]["propagation"] == "spherical"
        assert basis_info["power_scale"] == pytest.approx(basis.power_scale)
