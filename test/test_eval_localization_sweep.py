"""The localization sweep on a synthetic cache whose answer is known.

With a perfect classifier, the context map at 100 % share holds every scene frame of the route
that was not drawn as a reference example, so
scene-class queries of another traversal find a keyframe at their own position while the
distance-interval map of the same size (about every second frame) often has none within a tight
tolerance (1 m, frames are 1.5 m apart): recall on scene frames must rise and recall on
undefined frames (fewer keyframes left for plain road) must fall.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from test_eval_mapping import synthetic_cache

from dmc_mapping.cli import main
from dmc_mapping.core.localization import Prior, SearchParams
from dmc_mapping.core.sampling import Strategy
from dmc_mapping.evaluation.localization_sweep import LocalizationSweep, SweepSettings, localize_queries
from dmc_mapping.evaluation.mapping import MappingSettings


@pytest.fixture(scope="module")
def cache():
    return synthetic_cache(traversals=3)


def sweep(cache, **settings) -> LocalizationSweep:
    return LocalizationSweep(cache, "t0", ["t1", "t2"], MappingSettings(seeds=2),
                             SweepSettings(tolerance_m=1.0, search=SearchParams(prior=Prior.KNOWN, window=30), **settings))


def test_a_map_of_every_frame_localizes_every_query(cache):
    s = sweep(cache)
    everything = s.experiment.select(Strategy.DISTANCE, 0.0, None, target=200)
    assert everything.size == 200
    outcome = localize_queries(s.map_frames, everything, s.queries, "place", "cosine", s.settings)
    assert outcome.reachable.all()
    assert outcome.correct.mean() > 0.95


def test_context_maps_trade_undefined_recall_for_scene_recall(cache):
    result = sweep(cache, shares=(0.2, 1.0)).run(progress=False)
    rows = result["results"]["place"]["context"]
    assert [r["share"] for r in rows] == [0.2, 1.0]
    full = rows[-1]
    # the references drawn for context (2 of each 10-frame block) left the map: 80 % of scene
    # queries have a keyframe at their place, and the perfect descriptor finds every one of them
    assert full["ceiling_scene"] == pytest.approx(80.0)
    assert full["recall_scene"] == pytest.approx(full["ceiling_scene"])
    assert full["change_scene"] > 30.0
    assert full["change_undefined"] < 0.0
    for strategy in ("memorability", "context", "dmc"):
        for row in result["results"]["place"][strategy]:
            for key in ("recall_scene", "recall_undefined", "distance_recall_scene", "distance_recall_undefined"):
                assert 0.0 <= row[key] <= 100.0
            assert math.isfinite(row["change_scene"]) and math.isfinite(row["change_undefined"])
            for kind in ("scene", "undefined"):  # pooled-seed intervals bracket the seed means
                low, high = row[f"change_{kind}_ci"]
                assert low <= high and row[f"change_{kind}_significant"] == (low > 0 or high < 0)
                assert 0.0 <= row[f"recall_{kind}_ci"][0] <= row[f"recall_{kind}_ci"][1] <= 100.0
    assert full["change_scene_significant"]  # a change above +30 % on the pooled scene queries
    assert result["settings"]["query_traversals"] == ["t1", "t2"] and result["settings"]["prior"] == "known"
    queries = min(len(q) for q in sweep(cache).queries)
    assert result["settings"]["bootstrap_block"] == math.ceil(math.sqrt(queries))  # consecutive queries resampled together


def test_the_distance_baseline_matches_the_map_size(cache):
    s = sweep(cache)
    selection = s.experiment.select(Strategy.CONTEXT, 0.6, 0)
    baseline = s.experiment.select(Strategy.DISTANCE, 0.0, None, target=selection.size)
    assert baseline.size == selection.size


def test_bad_requests_are_refused(cache):
    with pytest.raises(ValueError, match="cannot also be a query"):
        LocalizationSweep(cache, "t0", ["t0"])
    with pytest.raises(ValueError, match="not in the cache"):
        sweep(cache).run(["cnn"], progress=False)
    with pytest.raises(ValueError, match="tolerance_m"):
        SweepSettings(tolerance_m=0.0).validate()


def test_cli_writes_json(tmp_path, cache, capsys):
    path = tmp_path / "cache.npz"
    cache.save(path)
    out = tmp_path / "sweep.json"
    code = main(["evaluate", "localization-sweep", str(path), "--map-traversal", "t0", "--query-traversals", "t1",
                 "--seeds", "1", "--shares", "1", "--tolerance-m", "1", "--json", str(out), "--no-progress"])
    assert code == 0
    result = json.loads(out.read_text())
    assert set(result["results"]["place"]) == {"memorability", "context", "dmc"}
    printed = capsys.readouterr().out
    assert "% change in R@1" in printed and "* = significant" in printed
    assert main(["evaluate", "localization-sweep", str(path), "--map-traversal", "t9", "--query-traversals", "t1",
                 "--no-progress"]) == 2
    assert "no traversal 't9'" in capsys.readouterr().err
    assert np.isfinite(result["results"]["place"]["context"][0]["recall_scene"])
