import math

import pytest

from nearfield.units import (
    POWER_FLOOR_DB,
    db_to_linear,
    linear_to_db,
    wavelength_m,
    wavelengths_per_unit,
)


def test_wavelength_at_30_ghz_is_about_1_cm():
    assert wavelength_m(30e9) == pytest.approx(0.00999308, rel=1e-6)


def test_metres_convert_to_wavelengths_with_the_frequency():
    # 20 m at 30 GHz is the paper's 2000-wavelength distance (to 0.1 %).
    assert 20.0 * wavelengths_per_unit("m", 30e9) == pytest.approx(2001.38, rel=1e-5)
    assert wavelengths_per_unit("wavelength") == 1.0


@pytest.mark.parametrize("bad", [0.0, -1.0, math.inf, math.nan])
def test_bad_frequency_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="frequency_hz"):
        wavelength_m(bad)


def test_metres_without_frequency_is_refused():
    with pytest.raises(ValueError, match="frequency_hz"):
        wavelengths_per_unit("m")


def test_db_round_trip_and_floor():
    assert db_to_linear(-80.0) == pytest.approx(1e-8)
    assert linear_to_db(1e-8) == pytest.approx(-80.0)
    assert linear_to_db(0.0) == POWER_FLOOR_DB
