"""The mapper's boundary checks of scene and memorability results (pure, no ROS)."""

from __future__ import annotations

import pytest

from dmc_mapping.ros.mapper_results import ScoredClasses, memorability_result, scene_result

SCORED = {"distance/bright": "0.1", "distance/dark": "0.9"}


def scene(label: str, **distances: str) -> dict[str, str]:
    return {"class": label, "score": "0.1", **(distances or SCORED)}


@pytest.mark.parametrize(("values", "needle"), [
    ({"class": "   ", "score": "0.1", **SCORED}, "blank class label"),
    ({"class": "volcano", "score": "0.1"}, "without distance/<class> values"),
    ({"class": "bright", "score": "0.1"}, "without distance/<class> values"),
    ({"class": "volcano", "score": "0.1", **SCORED}, "none of the classes the result scores"),
    ({"class": "bright", "score": "-1", **SCORED}, "negative score"),
])  # fmt: skip
def test_a_scene_result_outside_the_contract_is_refused(values: dict[str, str], needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        scene_result("", values)


def test_a_result_scoring_classes_of_its_own_is_refused_and_the_classifiers_stay() -> None:
    classes = ScoredClasses()
    assert classes.checked(scene_result("", scene("bright"))).label == "bright"
    with pytest.raises(ValueError, match="not the classifier's classes"):
        classes.checked(scene_result("", scene("volcano", **{"distance/volcano": "0.1"})))
    assert classes.checked(scene_result("", scene("dark"))).label == "dark"
    assert classes.known == {"bright", "dark"}


def test_a_new_class_set_is_taken_once_three_results_in_a_row_agree() -> None:
    """The classifier reloaded its classes: its first results after the change are refused, then taken."""
    classes = ScoredClasses()
    classes.checked(scene_result("", scene("bright")))
    reloaded = scene("tunnel", **{"distance/tunnel": "0.2", "distance/station": "0.8"})
    for _ in range(2):
        with pytest.raises(ValueError):
            classes.checked(scene_result("", reloaded))
    assert classes.checked(scene_result("", reloaded)).label == "tunnel" and classes.known == {"tunnel", "station"}


def test_undefined_is_a_label_of_every_class_set() -> None:
    assert scene_result("", scene("undefined")).label == "undefined"


@pytest.mark.parametrize("score", ["1.5", "nan", "-0.1"])
def test_a_memorability_score_outside_0_1_is_refused(score: str) -> None:
    with pytest.raises(ValueError):
        memorability_result("", {"score": score})


def test_announced_classes_are_the_only_ones_taken() -> None:
    """The classifier's latched scene_classifier/classes: no run of results changes them."""
    classes = ScoredClasses()
    classes.announce(frozenset({"bright", "dark"}))
    other = scene("tunnel", **{"distance/tunnel": "0.2", "distance/station": "0.8"})
    for _ in range(5):
        with pytest.raises(ValueError, match="not the classifier's classes"):
            classes.checked(scene_result("", other))
    assert classes.checked(scene_result("", scene("bright"))).label == "bright"
    classes.announce(frozenset({"tunnel", "station"}))  # after its ~/reload_classes
    assert classes.checked(scene_result("", other)).label == "tunnel"
