"""GPS to local ENU, path length and headings (pure numpy; no ROS)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dmc_mapping.core.geodesy import (
    Datum,
    geodetic_to_enu,
    headings_from_track,
    path_length,
    valid_fix_mask,
    yaw_to_quaternion,
)


def test_first_fix_is_the_origin_and_axes_are_east_north() -> None:
    lat = np.array([-27.5, -27.5, -27.49])
    lon = np.array([153.0, 153.001, 153.0])
    enu, datum = geodetic_to_enu(lat, lon)
    assert datum == Datum(-27.5, 153.0, 0.0)
    assert np.allclose(enu[0], 0.0)
    # 0.001 degree of longitude at 27.5 S is ~98.8 m east; 0.01 degree of latitude ~1108 m north
    assert enu[1, 0] == pytest.approx(98.8, abs=0.5) and abs(enu[1, 1]) < 0.1
    assert enu[2, 1] == pytest.approx(1108.0, abs=3.0) and abs(enu[2, 0]) < 0.1


def test_explicit_datum_and_parse() -> None:
    datum = Datum.parse("-27.49, 153.0")
    enu, used = geodetic_to_enu([-27.5], [153.0], datum=datum)
    assert used is datum
    assert enu[0, 1] == pytest.approx(-1108.0, abs=3.0)
    for bad in ("1", "a,b", "91,0", "0,181", "1,2,3,4"):
        with pytest.raises(ValueError):
            Datum.parse(bad)


def test_invalid_fixes_are_refused_not_placed_near_the_origin() -> None:
    lat = np.array([10.0, np.nan, 95.0, 0.0, 10.0])
    lon = np.array([10.0, 10.0, 10.0, 0.0, 200.0])
    assert valid_fix_mask(lat, lon).tolist() == [True, False, False, False, False]
    with pytest.raises(ValueError, match="invalid fixes"):
        geodetic_to_enu(lat, lon)
    with pytest.raises(ValueError, match="no GPS fixes"):
        geodetic_to_enu([], [])


def test_path_length_and_headings() -> None:
    square = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], dtype=float)
    assert path_length(square) == pytest.approx(30.0)
    assert path_length(square[:1]) == 0.0
    yaw = headings_from_track(square)
    assert yaw[0] == pytest.approx(0.0)
    assert yaw[1] == pytest.approx(math.pi / 2)
    assert abs(yaw[2]) == pytest.approx(math.pi)
    assert yaw[3] == pytest.approx(yaw[2])   # the last point keeps the previous heading


def test_stationary_stretch_keeps_its_heading() -> None:
    track = np.array([[0, 0, 0], [0, 5, 0], [0, 5, 0], [0, 5, 0]], dtype=float)
    assert headings_from_track(track) == pytest.approx([math.pi / 2] * 4)
    assert headings_from_track(np.zeros((3, 3))) == pytest.approx([0.0] * 3)


def test_quaternion_of_a_yaw() -> None:
    x, y, z, w = yaw_to_quaternion(math.pi / 2)
    assert (x, y) == (0.0, 0.0) and z == pytest.approx(math.sqrt(0.5)) and w == pytest.approx(math.sqrt(0.5))


def test_track_interpolates_bridges_short_gaps_and_refuses_long_ones() -> None:
    from dmc_mapping.core.geodesy import Track

    stamps = np.array([0, 1, 2, 10, 11]) * 1_000_000_000
    points = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [2, 8, 0], [2, 9, 0]], dtype=float)
    track = Track(stamps, points, max_gap_ns=5_000_000_000)
    position, yaw = track.pose(1_500_000_000)
    assert position == pytest.approx((1.5, 0.0, 0.0)) and yaw == pytest.approx(0.0)
    assert track.pose(5_000_000_000) == "gps_gap"
    assert track.pose(-1) == "outside_gps" and track.pose(12_000_000_000) == "outside_gps"
    position, yaw = track.pose(11_000_000_000)
    assert position == pytest.approx((2.0, 9.0, 0.0)) and yaw == pytest.approx(math.pi / 2)
    assert track.gaps(5_000_000_000) == [(2_000_000_000, 8_000_000_000)]
    with pytest.raises(ValueError):
        Track(np.array([0, 0]), np.zeros((2, 3)))
