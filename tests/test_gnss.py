"""GNSS to local ENU: round trips, a known offset, and NavSatFix covariances kept in ENU."""

from __future__ import annotations

import numpy as np
import pytest

from slam_pr.io.gnss import (
    COVARIANCE_TYPE_APPROXIMATED,
    COVARIANCE_TYPE_DIAGONAL_KNOWN,
    COVARIANCE_TYPE_UNKNOWN,
    GeodeticDatum,
    enu_to_geodetic,
    geodetic_to_enu,
    navsatfix_covariance_enu,
)

# Near Riseholme, Lincoln (UK sites of HORTO-3DLM are around 53 N; any mid latitude will do).
DATUM = GeodeticDatum(51.3, -0.6, 60.0)


def test_enu_round_trips_to_the_millimetre() -> None:
    enu = np.random.default_rng(2).uniform(-1000, 1000, size=(50, 3)) * [1, 1, 0.05]
    lat, lon, alt = enu_to_geodetic(enu, DATUM)
    assert lat.shape == (50,)
    np.testing.assert_allclose(geodetic_to_enu(lat, lon, alt, DATUM), enu, atol=1e-6)


def test_a_thousandth_of_a_degree_north_is_about_111_m_north() -> None:
    enu = geodetic_to_enu(DATUM.lat + 0.001, DATUM.lon, DATUM.alt, DATUM)
    assert enu.shape == (1, 3)
    east, north, up = enu[0]
    assert north == pytest.approx(111.25, abs=0.05)  # meridian arc at 51.3 N: 111.25 m per 0.001 deg
    assert abs(east) < 1e-6 and abs(up) < 0.01
    east_step = geodetic_to_enu(DATUM.lat, DATUM.lon + 0.001, DATUM.alt, DATUM)[0, 0]
    assert east_step == pytest.approx(111.25 * np.cos(np.radians(51.3)), rel=0.01)


def test_the_datum_is_the_origin() -> None:
    np.testing.assert_allclose(geodetic_to_enu([DATUM.lat], [DATUM.lon], [DATUM.alt], DATUM), [[0, 0, 0]], atol=1e-9)


def test_navsatfix_covariance_is_already_enu_and_passes_through() -> None:
    cov = np.array([0.04, 0.01, 0.0, 0.01, 0.09, 0.0, 0.0, 0.0, 0.25])
    np.testing.assert_array_equal(navsatfix_covariance_enu(cov, COVARIANCE_TYPE_APPROXIMATED), cov.reshape(3, 3))
    np.testing.assert_array_equal(
        navsatfix_covariance_enu(cov, COVARIANCE_TYPE_DIAGONAL_KNOWN), np.diag([0.04, 0.09, 0.25])
    )
    assert navsatfix_covariance_enu(np.zeros(9), COVARIANCE_TYPE_UNKNOWN) is None
    with pytest.raises(ValueError, match="negative variance"):
        navsatfix_covariance_enu(-cov, COVARIANCE_TYPE_APPROXIMATED)
