"""3-D geometry end to end: configuration -> basis -> precoder, checked from first principles."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from nearfield.decompose import build_basis
from nearfield.solvers import solve
from precoder.config import ConfigError, parse_config, resolve_lers
from tests.tolerance import assert_close

LAMBDA_M = 299792458 / 28e9

ARRAYS = {
    "ula-z": {"kind": "ula", "elements": 24, "spacing": 0.5, "axis": "z", "center": [0, 0, 2]},
    "upa": {"kind": "upa", "rows": 6, "columns": 8, "spacing": [0.5, 0.6], "plane": "yz"},
    "positions": {
        "kind": "positions",
        "positions": [[0, y, z] for y in (-3, -1, 1, 3) for z in (-2.5, 0, 2.5)],
    },
}
REGIONS = {
    "box": [{"kind": "box", "x": [40, 46], "y": [-3, 3], "z": [-2, 2]}],
    "prism": [{"kind": "prism", "points": [[40, -3], [47, 0], [40, 3]], "z": [-1, 2]}],
    "rectangle-z": [{"kind": "rectangle", "x": [40, 46], "y": [-3, 3], "z": 1.5}],
    "polygon-z": [{"kind": "polygon", "points": [[40, -3], [46, -3], [43, 4]], "z": -1}],
    "union": [
        {"kind": "box", "x": [40, 43], "y": [-3, 0], "z": [0, 2]},
        {"kind": "rectangle", "x": [42, 46], "y": [-1, 3], "z": 1},
    ],
}
USER = [45.0, 14.0, 1.0]
T_DB = -50.0


def config(array: dict, regions: list, unit: str = "wavelength") -> dict:
    """Return a configuration; with ``unit: m`` every coordinate is converted to metres."""
    scale = LAMBDA_M if unit == "m" else 1.0
    array = copy.deepcopy(array)
    regions = copy.deepcopy(regions)
    if "center" in array:
        array["center"] = [c * scale for c in array["center"]]
    if "positions" in array:
        array["positions"] = [[c * scale for c in p] for p in array["positions"]]
    for region in regions:
        for key in ("x", "y", "z"):
            if isinstance(region.get(key), list):
                region[key] = [v * scale for v in region[key]]
            elif key in region:
                region[key] = region[key] * scale
        if "points" in region:
            region["points"] = [[v * scale for v in p] for p in region["points"]]
    return {
        "access_points": {"ap": {"unit": unit, "frequency_hz": 28e9, "array": array}},
        "lers": {
            "ler": {
                "access_point": "ap",
                "regions": regions,
                "sampling_step": 1.0 * scale,
                "threshold_db": T_DB,
            }
        },
    }


def first_principles_power(w, elements, points):
    """|w^H a(r)|^2 with a_n = exp(-j 2 pi ||r - x_n||) / sqrt(N), per point in plain numpy."""
    out = []
    for r in points:
        d = np.sqrt(((np.asarray(r) - elements) ** 2).sum(axis=1))
        a = np.exp(-2j * np.pi * d) / math.sqrt(len(elements))
        out.append(abs(np.vdot(w, a)) ** 2)
    return np.array(out)


@pytest.mark.parametrize("unit", ["wavelength", "m"])
@pytest.mark.parametrize("region", sorted(REGIONS))
@pytest.mark.parametrize("array", sorted(ARRAYS))
def test_precoders_of_every_array_and_region_kind_meet_the_limit(array, region, unit):
    site = resolve_lers(parse_config(config(ARRAYS[array], REGIONS[region], unit)))["ler"]
    assert site.points_wl.shape[1] == 3
    basis = build_basis(site.radio, site.points_wl)
    user_wl = np.asarray(USER)  # wavelengths, whatever the config's unit
    a_us = basis.steering_vector(user_wl)
    t = 10 ** (T_DB / 10)
    for method in ("dosp", "rzf"):
        p = solve(method, basis, a_us, t)
        truth = first_principles_power(p.weights, site.array.positions_wl, site.points_wl)
        assert truth.max() <= p.max_ler_power * (1 + 1e-9)
        assert p.max_ler_power <= t * (1 + 1e-9)
        user = first_principles_power(p.weights, site.array.positions_wl, [user_wl])[0]
        assert user == pytest.approx(p.user_power, rel=1e-9)


def test_metres_and_wavelengths_give_the_same_samples():
    wl = resolve_lers(parse_config(config(ARRAYS["upa"], REGIONS["prism"])))["ler"]
    m = resolve_lers(parse_config(config(ARRAYS["upa"], REGIONS["prism"], "m")))["ler"]
    assert wl.n_samples == m.n_samples
    assert_close(m.points_wl, wl.points_wl, rel=1e-12)
    np.testing.assert_allclose(m.array.positions_wl, wl.array.positions_wl, atol=1e-12)


def test_a_2d_config_gives_the_weights_of_the_same_config_with_explicit_z_zero():
    flat = {
        "access_points": {
            "ap": {
                "unit": "wavelength",
                "array": {"kind": "ula", "elements": 32, "spacing": 0.5, "center": [0, 0]},
            }
        },
        "lers": {
            "ler": {
                "access_point": "ap",
                "regions": [
                    {"kind": "rectangle", "x": [60, 70], "y": [0, 10]},
                    {"kind": "polygon", "points": [[60, -5], [70, -5], [65, -12]]},
                ],
                "sampling_step": 1,
                "threshold_db": -60,
            }
        },
    }
    explicit = copy.deepcopy(flat)
    explicit["access_points"]["ap"]["array"]["center"] = [0, 0, 0]
    explicit["lers"]["ler"]["regions"][0]["z"] = 0
    explicit["lers"]["ler"]["regions"][1]["z"] = 0.0
    a = resolve_lers(parse_config(flat))["ler"]
    b = resolve_lers(parse_config(explicit))["ler"]
    assert a.fingerprint == b.fingerprint
    basis_a = build_basis(a.radio, a.points_wl)
    basis_b = build_basis(b.radio, b.points_wl)
    for user in ([65.0, 20.0], [65.0, 20.0, 0.0]):
        for method in ("dosp", "rzf"):
            wa = solve(method, basis_a, basis_a.steering_vector(user[:2]), 1e-6).weights
            wb = solve(method, basis_b, basis_b.steering_vector(user), 1e-6).weights
            np.testing.assert_array_equal(wa, wb)


@pytest.mark.parametrize(
    ("array", "region", "expected"),
    [
        ({"kind": "upa", "rows": 0, "columns": 4}, None, "array.rows"),
        ({"kind": "upa", "rows": 4, "columns": 4, "plane": "xq"}, None, "array.plane"),
        ({"kind": "upa", "rows": 4, "columns": 4, "spacing": [0.5]}, None, "array.spacing"),
        ({"kind": "ula", "elements": 4, "axis": "w"}, None, "array.axis"),
        ({"kind": "ula", "elements": 4, "center": [0, 0, 0, 0]}, None, "array.center"),
        ({"kind": "positions", "positions": [[0, 0, 0, 1]]}, None, "array.positions.0"),
        (None, {"kind": "box", "x": [5, 4], "y": [0, 1], "z": [0, 1]}, "regions.0.x"),
        (None, {"kind": "box", "x": [4, 5], "y": [0, 1], "z": [1, 1]}, "regions.0.z"),
        (None, {"kind": "box", "x": [4, 5], "y": [0, 1]}, "regions.0.z"),
        (None, {"kind": "prism", "points": [[0, 0], [1, 1]], "z": [0, 1]}, "regions.0.points"),
        (
            None,
            {"kind": "prism", "points": [[0, 0], [1, 0], [0, 1]], "z": [2, 1]},
            "regions.0.z",
        ),
        (
            None,
            {"kind": "polygon", "points": [[0, 0], [4, 0], [0, 3], [3, 3]]},
            "self-intersecting",
        ),
    ],
)
def test_bad_3d_keys_are_refused_by_name(array, region, expected):
    data = config(ARRAYS["upa"], REGIONS["box"])
    if array is not None:
        data["access_points"]["ap"]["array"] = array
    if region is not None:
        data["lers"]["ler"]["regions"] = [region]
    with pytest.raises(ConfigError, match=expected):
        parse_config(data)
