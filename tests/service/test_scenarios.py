"""Every route over every kind of scenario: {ULA 2-D, UPA 3-D} x {carrier, band} x {phase,
spherical}, and hardware on two of them.

One configuration holds ten small access points and LERs (metres, 28 GHz; Q about 120);
their bases are built in-process, and one app serves them all. For each scenario every
single-user method, a batch, multi-user (or its documented refusal with hardware), the
pattern map (PNG and JSON) and the basis inspection are asked for. Every returned ``w`` is
checked from the documented formula in plain numpy (docs/exposure.md, docs/wideband.md):

``[a(r, f)]_n = amp_n(r) exp(-j 2 pi (f/fc) d_n / lambda_c)``, ``amp_n = g_n / sqrt(N)``
(``phase``) or ``sqrt(P_tx) g_n / (sqrt(4 pi) d_n)`` (``spherical``, W/m^2),

on every LER sample and, with a band, on 9 frequencies across it (the nodes and between
them): the limit holds, the reported bound covers it, and the user power is the formula's.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient

from precoder.config import LerSite
from service.app import create_app
from service.settings import Settings
from tests.launch import build_config

FC = 28e9
LAMBDA_M = 299792458.0 / FC
BANDWIDTH = 1.4e9  # 5 %: off-carrier leakage is large on these small arrays
TX_W = 1.0
HARDWARE = {"phase_bits": 6, "gain": {"step_db": 0.5, "range_db": 31.0}}
ARRAYS = {
    "ula": {"kind": "ula", "elements": 24, "spacing": 0.5, "axis": "y", "center": [0, 0]},
    "upa": {"kind": "upa", "rows": 5, "columns": 5, "spacing": 0.5, "plane": "yz",
            "center": [0, 0, 0]},
}  # fmt: skip
REGIONS = {
    "ula": {"kind": "rectangle", "x": [0.25, 0.35], "y": [0.0, 0.1]},
    "upa": {"kind": "box", "x": [0.25, 0.35], "y": [0.0, 0.1], "z": [-0.05, 0.05]},
}
STEPS = {"ula": 0.01, "upa": 0.025}
USERS = {"ula": [[0.3, -0.1], [0.2, 0.25], [0.45, -0.05]],
         "upa": [[0.3, -0.1, 0.0], [0.2, 0.25, 0.05], [0.45, -0.05, -0.02]]}  # fmt: skip


def _scenarios() -> dict[str, tuple[str, bool, str, bool]]:
    out = {}
    for array in ("ula", "upa"):
        for band in (False, True):
            for propagation in ("phase", "spherical"):
                name = f"{array}-{'band' if band else 'carrier'}-{propagation}"
                out[name] = (array, band, propagation, False)
    out["ula-carrier-phase-hw"] = ("ula", False, "phase", True)
    out["upa-band-spherical-hw"] = ("upa", True, "spherical", True)
    return out


SCENARIOS = _scenarios()


def _config() -> dict:
    access_points, lers = {}, {}
    for name, (array, band, propagation, hardware) in SCENARIOS.items():
        ap: dict = {"unit": "m", "frequency_hz": FC, "array": ARRAYS[array]}
        if band:
            ap["band"] = {"bandwidth_hz": BANDWIDTH, "frequencies": 3}
        if propagation == "spherical":
            normal = [1, 0, 0]
            ap |= {"propagation": "spherical", "tx_power_w": TX_W,
                   "element": {"pattern": "cosine", "exponent": 1.0, "normal": normal}}  # fmt: skip
        if hardware:
            ap["hardware"] = HARDWARE
        access_points[f"ap-{name}"] = ap
        ler = {"access_point": f"ap-{name}", "regions": [REGIONS[array]],
               "sampling_step": STEPS[array]}  # fmt: skip
        ler |= {"limit_w_per_m2": 0.01} if propagation == "spherical" else {"threshold_db": -30}
        lers[name] = ler
    return {"access_points": access_points, "lers": lers}


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, dict]]:
    config, store_url, sites = build_config(tmp_path_factory.mktemp("scenarios"), _config())
    app = create_app(Settings(config=config, store=store_url))
    with TestClient(app) as client:
        yield client, sites


def _positions_m(site: LerSite, points_wl: np.ndarray) -> np.ndarray:
    return np.asarray(points_wl) / site.wavelengths_per_unit


def exposure(site: LerSite, weights: np.ndarray, points_m: np.ndarray, ratio: float) -> np.ndarray:
    """Return ``|w^H a(r, f)|^2`` at ``points_m`` (metres), ``f = ratio fc``, by the formula."""
    elements = site.array.positions_wl * LAMBDA_M  # metres
    points = np.atleast_2d(points_m)
    if points.shape[1] == 2:
        points = np.column_stack([points, np.zeros(len(points))])
    offsets = points[None, :, :] - elements[:, None, :]  # (N, P, 3)
    d = np.sqrt((offsets**2).sum(axis=2))
    n = elements.shape[0]
    if site.radio.propagation.kind == "spherical":
        g = np.maximum(0.0, offsets[:, :, 0] / d)  # cosine, exponent 1, normal +x
        amp = math.sqrt(TX_W) * g / (math.sqrt(4 * math.pi) * d)
    else:
        amp = np.full(d.shape, 1.0 / math.sqrt(n))
    A = amp * np.exp(-2j * np.pi * ratio * d / LAMBDA_M)
    return np.abs(np.conj(weights) @ A) ** 2


def ratios(site: LerSite) -> np.ndarray:
    """Return the frequencies checked, as ``f / fc``: the carrier, or 9 across the band."""
    if site.radio.band is None:
        return np.array([1.0])
    half = BANDWIDTH / FC / 2
    return np.linspace(1 - half, 1 + half, 9)


def worst(site: LerSite, weights: np.ndarray) -> float:
    """Return the largest exposure over the LER's samples and the frequencies checked."""
    points = _positions_m(site, site.points_wl)
    return max(float(exposure(site, weights, points, r).max()) for r in ratios(site))


def weights_of(answer: dict) -> np.ndarray:
    return np.asarray(answer["weights"]["re"]) + 1j * np.asarray(answer["weights"]["im"])


def limit_of(site: LerSite) -> float:
    return 10 ** (site.threshold_db / 10)


def assert_certified(site: LerSite, answer: dict, user: list[float]) -> None:
    """The answer's ``w`` holds the limit (formula), its bound covers it, its user power is it."""
    w = weights_of(answer)
    assert np.linalg.norm(w) <= 1 + 1e-9
    assert len(set(answer["warnings"])) == len(answer["warnings"]), answer["warnings"]
    truth = worst(site, w)
    assert truth <= limit_of(site) * (1 + 1e-6), (truth, limit_of(site))
    assert truth <= 10 ** (answer["max_ler_power_db"] / 10) * (1 + 1e-6)
    user_m = np.asarray(user, dtype=float)[None, :]
    at_user = float(exposure(site, w, user_m, 1.0)[0])
    assert answer["user_power"] == pytest.approx(at_user, rel=1e-6, abs=1e-12 * TX_W)
    if site.radio.band is None:
        assert answer.get("user_power_band_db") is None
    else:
        low, high = answer["user_power_band_db"]
        at_user_db = max(10 * math.log10(max(at_user, 1e-300)), -300.0)  # the API's floor
        assert low <= at_user_db + 1e-6 <= high + 2e-6


@pytest.mark.parametrize("name", sorted(SCENARIOS))
@pytest.mark.parametrize("method", ["dosp", "rzf", "auto", "optimal"])
def test_every_method_is_certified_on_every_scenario(world, name, method):
    client, sites = world
    site = sites[name]
    user = USERS[SCENARIOS[name][0]][0]
    answer = client.post(f"/precoder/{method}" if method == "optimal" else "/precoder",
                         json={"ler_id": name, "user": user} | (
                             {} if method == "optimal" else {"method": method}))  # fmt: skip
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["method"] == method
    assert_certified(site, body, user)
    hardware = SCENARIOS[name][3]
    assert ("codes" in body and body["codes"] is not None) == hardware, sorted(body)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_batches_are_certified_on_every_scenario(world, name):
    client, sites = world
    site = sites[name]
    users = USERS[SCENARIOS[name][0]]
    answer = client.post("/precoder/batch", json={"ler_id": name, "users": users})
    assert answer.status_code == 200, answer.text
    results = answer.json()["results"]
    assert len(results) == len(users)
    for result, user in zip(results, users, strict=True):
        assert_certified(site, result, user)


POSITION_NOTES = ("inside LER", "from an element", "behind the array", "from the array's centre")


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_a_batch_warns_about_positions_as_single_answers_do(world, name):
    """One user's position tests (plain floats) and a batch's (arrays) say the same things."""
    client, sites = world
    site = sites[name]
    planar = SCENARIOS[name][0] != "ula"
    element = site.array.positions_wl[0] / site.wavelengths_per_unit
    inside = site.points_wl[len(site.points_wl) // 2] / site.wavelengths_per_unit
    places = [element + np.array([0.002, 0.0, 0.0]), inside, [-0.3, 0.05, 0.0], [350.0, 0.0, 0.0]]
    users = [[float(v) for v in (p if planar else p[:2])] for p in places] + USERS[
        SCENARIOS[name][0]
    ]
    batch = client.post("/precoder/batch", json={"ler_id": name, "users": users})
    assert batch.status_code == 200, batch.text
    said = set()
    for result, user in zip(batch.json()["results"], users, strict=True):
        single = client.post("/precoder", json={"ler_id": name, "user": user})
        assert single.status_code == 200, single.text

        def notes(warnings: list[str]) -> list[str]:
            return [w for w in warnings if any(key in w for key in POSITION_NOTES)]

        assert notes(result["warnings"]) == notes(single.json()["warnings"]), user
        said.update(key for key in POSITION_NOTES for w in notes(result["warnings"]) if key in w)
    assert {"inside LER", "from an element", "from the array's centre"} <= said
    assert ("behind the array" in said) == (SCENARIOS[name][2] == "spherical")  # cosine elements


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_multiuser_is_certified_or_refused_with_hardware(world, name):
    client, sites = world
    site = sites[name]
    users = USERS[SCENARIOS[name][0]][:2]
    answer = client.post("/precoder/multiuser", json={"ler_id": name, "users": users})
    if SCENARIOS[name][3]:
        assert answer.status_code == 422, answer.text
        assert "hardware" in answer.json()["error"]["message"]
        return
    assert answer.status_code == 200, answer.text
    body = answer.json()
    streams = [weights_of({"weights": w}) for w in body["weights"]]
    points = _positions_m(site, site.points_wl)
    total = max(
        float(sum(exposure(site, w, points, r) for w in streams).max()) for r in ratios(site)
    )
    assert total <= limit_of(site) * (1 + 1e-6)
    assert total <= 10 ** (body["max_ler_power_db"] / 10) * (1 + 1e-6)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_the_pattern_map_and_the_basis_answer_on_every_scenario(world, name):
    client, sites = world
    site = sites[name]
    png = client.get(f"/ler/{name}/pattern")
    assert png.status_code == 200, png.text
    assert png.headers["content-type"] == "image/png"
    assert png.content.startswith(b"\x89PNG")
    as_json = client.get(f"/ler/{name}/pattern", headers={"Accept": "application/json"})
    assert as_json.status_code == 200, as_json.text
    drawn = as_json.json()
    # The map is the carrier's, on the slice through the user: recomputed by the formula.
    assert drawn["frequency_hz"] == FC
    assert drawn["z"] == (drawn["user"][2] if len(drawn["user"]) == 3 else 0.0)
    xs, ys = np.asarray(drawn["x"]), np.asarray(drawn["y"])
    rows = np.linspace(0, ys.size - 1, 7).astype(int)
    cols = np.linspace(0, xs.size - 1, 7).astype(int)
    gy, gx = np.meshgrid(ys[rows], xs[cols], indexing="ij")
    points = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, drawn["z"])])
    expected = exposure(site, weights_of(drawn["precoder"]), points, 1.0).reshape(gx.shape)
    got = 10 ** (np.asarray(drawn["power_db"])[np.ix_(rows, cols)] / 10)
    assert np.abs(got - expected).max() <= 1e-9 * expected.max()
    basis = client.get(f"/ler/{name}/basis")
    assert basis.status_code == 200, basis.text
    described = basis.json()
    spherical = SCENARIOS[name][2] == "spherical"
    text = str(described)
    assert ("W/m^2" in text) == spherical
    assert described["n_elements" if "n_elements" in described else "elements"] == (site.n_elements)
    lers = {ler["ler_id"]: ler for ler in client.get("/lers").json()["lers"]}
    assert lers[name]["status"] == "ready"
    assert ("W/m^2" in str(lers[name])) == spherical


def test_the_scenarios_cover_every_combination():
    kinds = {(a, b, p) for a, b, p, _ in SCENARIOS.values()}
    assert len(kinds) == 8
    assert sum(hw for *_, hw in SCENARIOS.values()) == 2


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_autos_figures_are_in_the_answers_unit_and_its_bound_is_above_it(world, name):
    client, _sites = world
    for user in USERS[SCENARIOS[name][0]]:
        body = client.post("/precoder", json={"ler_id": name, "user": user, "method": "auto"})
        assert body.status_code == 200, body.text
        answer = body.json()
        details = answer["details"]
        chosen = details[f"{details['chosen']}_power_db"]
        _array, band, _propagation, hardware = SCENARIOS[name]
        if not hardware:  # with hardware the answer is the candidate's emitted codes
            # The certificate may only scale the chosen candidate down (a band's, on the band).
            assert answer["user_power_db"] <= chosen + 1e-6
            if not band:
                assert answer["user_power_db"] == pytest.approx(chosen, abs=0.01)
        assert details["upper_bound_db"] >= chosen - 1e-6
        assert details["gap_db_bound"] == pytest.approx(
            max(details["upper_bound_db"] - chosen, 0.0), abs=1e-6
        )


@pytest.mark.parametrize("name", sorted(n for n, s in SCENARIOS.items() if s[2] == "spherical"))
@pytest.mark.parametrize("method", ["dosp", "rzf", "auto", "optimal"])
def test_a_user_behind_cosine_elements_gets_nothing_and_is_told_why(world, name, method):
    client, sites = world
    user = [-0.3, 0.05] if SCENARIOS[name][0] == "ula" else [-0.3, 0.05, 0.0]
    answer = client.post(f"/precoder/{method}" if method == "optimal" else "/precoder",
                         json={"ler_id": name, "user": user} | (
                             {} if method == "optimal" else {"method": method}))  # fmt: skip
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert_certified(sites[name], body, user)
    assert body["user_power"] == 0.0  # the formula's g_n = max(0, cos) is 0 for every element
    (note,) = [w for w in body["warnings"] if "behind the array" in w]
    assert "the elements send it nothing" in note


def test_a_position_out_of_range_is_refused_naming_the_unit(world):
    client, _sites = world
    answer = client.post("/precoder", json={"ler_id": "ula-carrier-phase", "user": [1e9, 0.0]})
    assert answer.status_code == 422
    message = answer.json()["error"]["message"]
    assert message.startswith("user.0: Input should be less than or equal to 10000000")
    assert "the LER's unit, wavelengths or m" in message


def test_a_user_hundreds_of_metres_away_is_warned_about_naming_the_units(world):
    client, _sites = world
    far = client.post("/precoder", json={"ler_id": "ula-carrier-phase", "user": [350.0, 0.0]})
    assert far.status_code == 200, far.text
    notes = [w for w in far.json()["warnings"] if "from the array's centre" in w]
    assert len(notes) == 1, far.json()["warnings"]
    # 350 m, about 32,700 wavelengths at 28 GHz
    assert notes[0].startswith("the user is 350 m (3.269e+04 wavelengths)")
    near = client.post("/precoder", json={"ler_id": "ula-carrier-phase", "user": [0.3, -0.1]})
    assert not [w for w in near.json()["warnings"] if "from the array's centre" in w]


def test_an_ler_given_in_millimetres_in_a_metre_configuration_is_warned_about():
    config = _config()
    ap = config["access_points"]["ap-ula-carrier-phase"]
    from precoder.config import parse_config, resolve_runtime_ler

    access_points = parse_config(config).access_points
    body = {"access_point": "ap-ula-carrier-phase", "sampling_step": 20, "threshold_db": -30,
            "regions": [{"kind": "rectangle", "x": [250, 350], "y": [0, 100]}]}  # fmt: skip
    site = resolve_runtime_ler(access_points, "in-mm", body)
    (note,) = [w for w in site.warnings if "from the array's centre" in w]
    assert note.startswith("the LER's nearest sample is 250 m")
    assert note.endswith("check the coordinates' unit (m here)")
    assert ap["unit"] == "m"
