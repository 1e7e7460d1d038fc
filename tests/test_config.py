"""The configuration loader: the paper's file, and every refusal with an actionable message."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import yaml

from precoder.config import (
    ConfigError,
    check_runtime_ler,
    load_config,
    parse_config,
    resolve_lers,
    resolve_runtime_ler,
)
from tests.conftest import PAPER_CONFIG

PAPER = yaml.safe_load(PAPER_CONFIG.read_text())


def test_paper_config_resolves_to_the_paper_scenario():
    site = resolve_lers(load_config(PAPER_CONFIG))["room-a"]
    assert (site.n_elements, site.n_samples) == (1000, 10201)
    assert site.threshold_db == -80
    assert site.access_point_id == "ap-wall"


def test_metres_are_converted_with_the_frequency(tmp_path):
    data = copy.deepcopy(PAPER)
    ap = data["access_points"]["ap-wall"]
    ap["unit"] = "m"
    lam = 299792458 / 30e9
    ler = data["lers"]["room-a"]
    ler["regions"] = [{"kind": "rectangle", "x": [2000 * lam, 2500 * lam], "y": [0, 500 * lam]}]
    ler["sampling_step"] = 5 * lam
    site = resolve_lers(parse_config(data))["room-a"]
    assert site.n_samples == 10201
    assert site.points_wl[:, 0].max() == pytest.approx(2500.0, rel=1e-12)
    assert site.sampling_step_wl == pytest.approx(5.0, rel=1e-12)


def mutate(path, value):
    data = copy.deepcopy(PAPER)
    node = data
    for key in path[:-1]:
        node = node[key]
    if value is DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


DELETE = object()
LER = ("lers", "room-a")
AP = ("access_points", "ap-wall")


@pytest.mark.parametrize(
    ("path", "value", "expected"),
    [
        (
            (*LER, "access_point"),
            "ap-roof",
            ["lers.room-a.access_point", "unknown access point 'ap-roof'", "ap-wall"],
        ),
        ((*LER, "regions"), [], ["lers.room-a.regions", "at least 1"]),
        (
            (*LER, "sampling_step"),
            0,
            ["lers.room-a.sampling_step", "greater than or equal to 0.000001"],
        ),
        (
            (*LER, "sampling_step"),
            -5,
            ["lers.room-a.sampling_step", "greater than or equal to 0.000001"],
        ),
        (
            (*LER, "regions"),
            [{"kind": "rectangle", "x": [2500, 2000], "y": [0, 500]}],
            ["lers.room-a.regions.0.x", "lower bound must be < upper bound", "2500"],
        ),
        (
            (*LER, "regions"),
            [{"kind": "rectangle", "x": [2000, 2000], "y": [0, 500]}],
            ["lers.room-a.regions.0.x", "lower bound must be < upper bound"],
        ),
        (
            (*LER, "regions"),
            [{"kind": "polygon", "points": [[0, 0], [1, 1]]}],
            ["lers.room-a.regions.0.points", "at least 3"],
        ),
        (
            (*LER, "regions"),
            [{"kind": "polygon", "points": [[0, 0], [1, 1], [2, 2]]}],
            ["lers.room-a.regions.0.points", "zero area"],
        ),
        ((*LER, "regions"), [{"kind": "circle", "r": 3}], ["lers.room-a.regions.0", "circle"]),
        ((*LER, "threshold_db"), 3, ["lers.room-a.threshold_db", "above MRT's power"]),
        ((*LER, "threshold_db"), math.nan, ["lers.room-a.threshold_db", "finite"]),
        ((*LER, "threshold_db"), math.inf, ["lers.room-a.threshold_db", "finite"]),
        ((*LER, "threshold_db"), "-80 dB", ["lers.room-a.threshold_db", "number"]),
        ((*LER, "extra_key"), 1, ["lers.room-a.extra_key", "not permitted"]),
        ((*AP, "unit"), "m", ["access_points.ap-wall", "frequency_hz"]),
        ((*AP, "unit"), "feet", ["access_points.ap-wall.unit", "wavelength"]),
        ((*AP, "array", "elements"), 0, ["access_points.ap-wall.array.elements", "greater than 0"]),
        ((*AP, "array", "kind"), "circular", ["access_points.ap-wall.array", "ula"]),
        (
            (*AP, "array", "spacing"),
            -0.5,
            ["access_points.ap-wall.array.spacing", "greater than 0"],
        ),
        (("lers",), {}, ["lers", "at least 1"]),
        (("lers", "bad id/../x"), PAPER["lers"]["room-a"], ["lers.bad id/../x", "pattern"]),
    ],
)
def test_invalid_files_are_refused_naming_key_and_reason(tmp_path, path, value, expected):
    data = mutate(path, value)
    if path[-1] == "unit" and value == "m":
        data["access_points"]["ap-wall"].pop("frequency_hz")
    file = tmp_path / "bad.yaml"
    file.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as info:
        load_config(file)
    message = str(info.value)
    assert str(file) in message
    for fragment in expected:
        assert fragment in message, message


def test_region_without_sample_points_is_refused(tmp_path):
    data = mutate((*LER, "regions"), [{"kind": "polygon", "points": [[0, 1], [1, 0], [1, 1]]}])
    data["lers"]["room-a"]["sampling_step"] = 10
    with pytest.raises(ConfigError, match=r"lers.room-a.regions: the region holds no sample point"):
        resolve_lers(parse_config(data))


def test_oversized_build_is_refused_with_the_memory_it_needs():
    data = mutate((*LER, "sampling_step"), 0.5)  # Q = 1001^2: 48 N Q bytes = 44.8 GiB
    with pytest.raises(ConfigError) as info:
        resolve_lers(parse_config(data))
    message = str(info.value)
    assert "Q=1002001" in message
    assert "44.8 GiB" in message
    assert "PRECODER_MAX_STEERING_BYTES" in message


def test_the_memory_limit_is_configurable(monkeypatch):
    monkeypatch.setenv("PRECODER_MAX_STEERING_BYTES", str(100 * 1024**2))
    with pytest.raises(ConfigError, match=r"467\.0 MiB"):
        resolve_lers(parse_config(PAPER))


def test_huge_grids_are_refused_before_sampling():
    data = mutate((*LER, "sampling_step"), 1e-3)
    with pytest.raises(ConfigError, match=r"up to \d+ points"):
        resolve_lers(parse_config(data))


@pytest.mark.parametrize(
    ("text", "expected"),
    [("access_points: [\n", "not valid YAML"), ("- 1\n- 2\n", "expected a mapping")],
)
def test_unparsable_files_are_refused(tmp_path, text, expected):
    file = tmp_path / "c.yaml"
    file.write_text(text)
    with pytest.raises(ConfigError, match=expected):
        load_config(file)


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.yaml")


def test_a_rectangle_over_the_sample_limit_is_refused_before_sampling():
    import time

    # 4401 x 4401 points: under the 20 M grid-point cap, over the 2 M sample limit. Sampled,
    # this took 6 s and 2.5 GB; counted from the geometry, it is refused at once.
    data = mutate((*LER, "regions"), [{"kind": "rectangle", "x": [0, 4400], "y": [0, 4400]}])
    data["lers"]["room-a"]["sampling_step"] = 1.0
    start = time.perf_counter()
    with pytest.raises(ConfigError, match=r"has 19368801 sample points \(more than 2000000\)"):
        resolve_lers(parse_config(data))
    assert time.perf_counter() - start < 0.5


_ROOM = {"access_point": "ap-wall", "sampling_step": 5, "threshold_db": -80,
         "regions": [{"kind": "rectangle", "x": [2000, 2500], "y": [0, 500]}]}  # fmt: skip


@pytest.mark.parametrize(
    "changes",
    [
        {"sampling_step": 5e-324},
        {"regions": [{"kind": "rectangle", "x": [2000, 2706.3], "y": [0, 706.3]}],
         "sampling_step": 0.1},
        {"regions": [{"kind": "polygon", "points": [[2000 + 250 * np.cos(a), 250 * np.sin(a)]
                                                    for a in np.linspace(0, 6.28, 1000)]}],
         "sampling_step": 0.5},
        {"regions": [{"kind": "rectangle", "x": [2000, 2300], "y": [0, 300]}],
         "sampling_step": 0.5},
        {"access_point": "ap-moon"},
    ],
    ids=["tiny-step", "49.9M-points", "costly-polygon", "over-memory", "unknown-ap"],
)  # fmt: skip
def test_checking_a_runtime_ler_refuses_what_resolving_it_refuses_with_the_same_words(changes):
    access_points = load_config(PAPER_CONFIG).access_points
    body = {**_ROOM, **changes}
    with pytest.raises(ConfigError) as resolved:
        resolve_runtime_ler(access_points, "x", body)
    with pytest.raises(ConfigError) as checked:
        check_runtime_ler(access_points, "x", body)
    assert str(checked.value) == str(resolved.value)


def test_checking_a_runtime_ler_passes_what_resolves():
    access_points = load_config(PAPER_CONFIG).access_points
    assert check_runtime_ler(access_points, "x", _ROOM) is None
    assert resolve_runtime_ler(access_points, "x", _ROOM).n_samples == 10201
