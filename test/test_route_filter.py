"""Unit tests of dmc_mapping.core.route_filter: the histogram Bayes filter over path position
(motion model, measurement, pose prior, spread, a growing map, re-localization). Pure numpy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dmc_mapping.core.route_filter import HELD_TRACK_SHARPENING, FilterParams, RouteFilter, standardised


def peaked(path: np.ndarray, at: float, params: FilterParams | None = None) -> RouteFilter:
    route = RouteFilter(path, params or FilterParams())
    route.narrow(at, 1.0)
    return route


def test_grid_is_the_median_keyframe_spacing_and_maps_cells_to_nearest_rows():
    route = RouteFilter(np.array([0.0, 2.0, 4.0, 11.0]), FilterParams(off_map_cells=0))
    assert route.resolution == 2.0 and len(route.centres) == 6
    assert route.cell_row.tolist() == [0, 1, 2, 2, 3, 3]
    finer = RouteFilter(np.array([0.0, 2.0, 4.0, 11.0]), FilterParams(resolution_m=1.0, off_map_cells=0))
    assert finer.cell_row.tolist() == [0, 0, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3]
    assert route.belief.sum() == pytest.approx(1.0)


def test_the_grid_goes_past_both_ends_of_the_map_with_cells_that_hold_no_keyframe():
    route = RouteFilter(np.array([0.0, 2.0, 4.0, 11.0]), FilterParams(off_map_cells=2))
    assert route.centres.tolist() == [-4.0, -2.0, 0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0]
    assert route.off_map_share == pytest.approx(0.4 / 6.4)  # a tenth of an on-map cell's prior: 4 x 0.1 of 6 + 0.4
    scores = np.array([0.0, 1.0, 1.0, 1.0])
    route.update(None, scores)  # a measurement favours row 0, and leaves the cells past the ends alone
    assert route.estimate()[0] == 0 and route.off_map_share < 0.4


def test_an_absurd_extent_gets_coarser_cells_instead_of_an_unallocatable_grid():
    route = RouteFilter(np.array([0.0, 1.0, 2.0, 1.0e7]))
    assert len(route.centres) <= 1_000_000 and route.resolution > 1.0


def test_predict_moves_the_belief_by_the_distance_travelled_and_widens_it():
    route = peaked(np.arange(0.0, 200.0), 50.0)
    _, before, spread_before = route.estimate()
    route.predict(12.0)
    row, after, spread_after = route.estimate()
    assert after == pytest.approx(before + 12.0, abs=0.5) and row in (62, 63)
    assert spread_after > spread_before
    route.predict(-30.0)  # driving backwards moves it back
    assert route.estimate()[1] == pytest.approx(32.0, abs=1.0)


def test_driving_past_the_end_of_the_map_moves_the_belief_off_it_not_onto_the_last_keyframe():
    route = peaked(np.arange(0.0, 100.0), 95.0, FilterParams(kidnap_probability=0.0))
    assert route.off_map_share < 0.01
    route.predict(8.0)  # 3 m past the last keyframe (at 99 m)
    assert route.off_map_share > 0.9 and route.estimate()[1] == pytest.approx(103.0, abs=1.0)
    assert route.mass_of_rows(np.array([98, 99])) < 0.1  # the last keyframes do not hold it
    route.predict(500.0)  # far past the grid: it stays at the grid's end, off the map
    assert route.off_map_share == pytest.approx(1.0) and route.peak_cell() == route.belief.size - 1


def test_measurement_pulls_the_belief_to_the_best_scoring_rows():
    route = RouteFilter(np.arange(0.0, 100.0), FilterParams(measurement_gain=1.0))
    scores = np.ones(100)
    scores[40] = 0.0
    route.update(None, scores)
    assert route.estimate()[0] == 40
    # a windowed measurement leaves unmeasured rows at a typical candidate's likelihood
    route.update(np.arange(60, 80), np.r_[np.zeros(1), np.ones(19)])
    assert route.mass_of_rows(np.array([60])) > route.mass_of_rows(np.array([10]))


def test_a_sequence_measurement_enters_with_less_weight():
    strong = RouteFilter(np.arange(0.0, 50.0), FilterParams(measurement_gain=1.0, recovery_fast=0.0))
    weak = RouteFilter(np.arange(0.0, 50.0), FilterParams(measurement_gain=1.0, recovery_fast=0.0))
    scores = np.linspace(0.0, 1.0, 50)
    strong.update(None, scores)
    weak.update(None, scores, weight=0.1)
    assert strong.belief.max() > weak.belief.max()


def test_spread_is_small_for_one_mode_and_covers_a_second_mode():
    path = np.arange(0.0, 1000.0)
    single = peaked(path, 300.0)
    assert single.estimate()[2] <= 2.0
    double = RouteFilter(path, FilterParams(kidnap_probability=0.0))
    double.narrow(300.0, 1.0)
    twin = RouteFilter(path)
    twin.narrow(700.0, 1.0)
    double._set(0.5 * double.belief + 0.5 * twin.belief)
    assert double.estimate()[2] >= 300.0


def test_a_pose_prior_far_off_the_route_changes_nothing():
    route = peaked(np.arange(0.0, 100.0), 20.0)
    before = route.belief.copy()
    route.narrow(1.0e9, 1.0)
    np.testing.assert_array_equal(route.belief, before)
    with pytest.raises(ValueError, match="positive std dev"):
        route.narrow(5.0, 0.0)


def test_a_growing_map_keeps_the_belief_where_it_was():
    route = peaked(np.arange(0.0, 100.0), 40.0)
    route.resize(np.arange(0.0, 150.0), keep_belief=True)
    assert route.estimate()[1] == pytest.approx(40.0, abs=0.5)
    assert route.belief[route.centres > 110.0].sum() < 1e-3


def test_measurements_that_stop_fitting_spread_the_belief_again():
    route = RouteFilter(np.arange(0.0, 500.0), FilterParams(measurement_gain=1.0))
    scores = np.ones(500)
    for step in range(20):  # tracking: the measurement keeps agreeing with the motion
        route.predict(1.0)
        scores[:] = 1.0
        scores[100 + step] = 0.0
        route.update(None, scores)
    assert route.lost_share == 0.0
    lost = []
    for step in range(5):  # kidnapped: what the camera sees is now elsewhere
        route.predict(1.0)
        scores[:] = 1.0
        scores[400 + step] = 0.0
        route.update(None, scores)
        lost.append(route.lost_share)
    assert lost[0] > 0.0  # the first measurement that does not fit
    assert route.estimate()[0] == 404 and lost[-1] == 0.0  # re-localized: it fits again


def test_standardised_is_a_z_score_and_zero_for_constant_scores():
    np.testing.assert_allclose(standardised(np.array([1.0, 2.0, 3.0])), [-1.2247, 0.0, 1.2247], atol=1e-4)
    assert not standardised(np.full(5, 3.0)).any()


@pytest.mark.parametrize(
    "change",
    [{"motion_noise": -1.0}, {"kidnap_probability": 1.0}, {"min_window_mass": 2.0}, {"global_interval": -1},
     {"recovery_slow": 0.5, "recovery_fast": 0.1}, {"measurement_gain": float("nan")}, {"off_map_cells": -1}],
)
def test_invalid_filter_params_are_refused(change):
    with pytest.raises(ValueError):
        RouteFilter(np.arange(10.0), FilterParams(**change))


def test_a_route_without_finite_path_positions_is_refused():
    with pytest.raises(ValueError, match="finite path position"):
        RouteFilter(np.array([0.0, np.nan]))


def test_a_held_track_s_spread_leaves_out_the_uniform_floor_and_counts_a_second_place_nearly_as_likely():
    route = RouteFilter(np.arange(0.0, 500.0), FilterParams(off_map_cells=0))
    route.narrow(250.0, 2.0)
    single = route.belief.copy()
    route._set(0.6 * single + 0.4 / single.size)  # 40 % spread thinly: re-localization's share
    assert route.peak_rms(HELD_TRACK_SHARPENING) < 2.0  # narrower than the mode's own 2 m: sharpened
    assert route.peak_rms() > 50.0  # unconfident: the whole belief, the thin share too
    other = RouteFilter(np.arange(0.0, 500.0), FilterParams(off_map_cells=0))
    other.narrow(350.0, 2.0)
    route._set(0.55 * single + 0.45 * other.belief)  # a second place 100 m on, nearly as likely
    share = 0.45**HELD_TRACK_SHARPENING / (0.55**HELD_TRACK_SHARPENING + 0.45**HELD_TRACK_SHARPENING)
    assert route.peak_rms(HELD_TRACK_SHARPENING) == pytest.approx(100.0 * math.sqrt(share), rel=0.05)
    route._set(0.9 * single + 0.1 * other.belief)  # one far below the peak hardly counts
    assert route.peak_rms(HELD_TRACK_SHARPENING) < 5.0 < 25.0 < route.peak_rms()
    with pytest.raises(ValueError, match="sharpening"):
        route.peak_rms(0.0)


def test_a_grown_map_keeps_what_the_filter_learnt_from_global_measurements():
    route = RouteFilter(np.arange(0.0, 50.0), FilterParams(measurement_gain=1.0))
    scores = np.linspace(1.0, 2.0, 50)
    route.update(None, scores)
    background = route._background
    route.resize(np.arange(0.0, 60.0), keep_belief=True)
    assert route._background == background and route._row_typical.size == 60
