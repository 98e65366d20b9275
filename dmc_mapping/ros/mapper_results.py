"""The per-frame results the mapper joins, checked at the boundary.

A result comes from another process over DDS, so nothing in it is trusted: a scene result needs a
printable, non-blank label of sane length, ``distance/<class>`` values (the classifier sends one
for every class it scores), a label among those classes, and a finite non-negative score (a
distance); a memorability result a finite score in [0, 1]. The classes themselves are learnt from
the results (:class:`ScoredClasses`), so a result that scores a class set of its own (``volcano``
and its ``distance/volcano``) is refused too. A refused result is counted (``bad_scene_result``,
``bad_memorability_result``) and its frame is decided without it (docs/mapper.md).
"""

from __future__ import annotations

import math
import unicodedata
from dataclasses import dataclass

from dmc_mapping.core.sampling import UNDEFINED_CLASS

#: a scene label longer than this, or with a control character, is refused at the boundary
MAX_LABEL_LENGTH = 128


@dataclass(frozen=True)
class SceneResult:
    label: str
    score: float
    classes: frozenset[str] = frozenset()  # the classes the result scores (its distance/<class> keys)


@dataclass(frozen=True)
class MemorabilityResult:
    score: float  # the combined 0..1 score Algorithm 1 uses


def scene_result(message: str, values: dict[str, str]) -> SceneResult:
    """A scene result checked at the boundary: a printable label of sane length and a finite,
    non-negative score (a distance); ValueError says what is wrong."""
    label = values.get("class") or message
    if not label:
        raise ValueError("no class")
    if not label.strip():
        raise ValueError(f"a blank class label {label!r}")
    if len(label) > MAX_LABEL_LENGTH:
        raise ValueError(f"a class label of {len(label)} characters (at most {MAX_LABEL_LENGTH})")
    if any(unicodedata.category(character).startswith("C") for character in label):
        raise ValueError(f"a class label with control characters: {label[:40]!r}")
    # The strings of a message end at a NUL byte in transport: "tun\0nel" arrives as "tun". The
    # distances the contract sends for every class tell such a label from a real one.
    scored = frozenset(key.removeprefix("distance/") for key in values if key.startswith("distance/"))
    if not scored:
        raise ValueError(f"class {label[:40]!r} without distance/<class> values (the classes scored are unknown)")
    if label not in scored | {UNDEFINED_CLASS}:
        raise ValueError(f"class {label!r} is none of the classes the result scores ({', '.join(sorted(scored))})")
    score = _number(values, "score")
    if score < 0.0:
        raise ValueError(f"a negative score {score} (scores are distances)")
    return SceneResult(label, score, scored)


class ScoredClasses:
    """The classes the scene classifier scores: announced on its latched ``scene_classifier/classes``
    (:meth:`announce`), else learnt from its results.

    Announced, a result that scores another set is refused. Learnt, the first result's classes are
    taken, and a result that scores another set is refused until ``confirm`` results in a row agree
    on that set (the classifier's ``~/reload_classes`` or a new ``scene_classes_dir`` changed them).
    Either way a lone result with classes of its own is refused and the classifier's next result
    keeps the set it has.
    """

    def __init__(self, confirm: int = 3) -> None:
        self._confirm = confirm
        self.known: frozenset[str] | None = None
        self._announced = False
        self._candidate: frozenset[str] | None = None
        self._agreeing = 0

    def announce(self, classes: frozenset[str]) -> None:
        """The classifier said which classes it scores (again after every change)."""
        self.known, self._announced, self._candidate, self._agreeing = classes, True, None, 0

    def checked(self, result: SceneResult) -> SceneResult:
        """``result`` if it scores the classifier's classes; ValueError (the reason) otherwise."""
        if self.known is None or result.classes == self.known:
            self.known, self._candidate, self._agreeing = result.classes, None, 0
            return result
        self._agreeing = self._agreeing + 1 if result.classes == self._candidate else 1
        self._candidate = result.classes
        if self._agreeing >= self._confirm and not self._announced:
            self.known, self._candidate, self._agreeing = result.classes, None, 0
            return result
        raise ValueError(f"class {result.label!r}: the result scores {', '.join(sorted(result.classes))}, not the "
                         f"classifier's classes ({', '.join(sorted(self.known))})")


def memorability_result(_message: str, values: dict[str, str]) -> MemorabilityResult:
    """A memorability result checked at the boundary: a finite combined score in [0, 1]."""
    score = _number(values, "score")
    if not 0.0 <= score <= 1.0:
        raise ValueError(f"a score {score} outside [0, 1]")
    return MemorabilityResult(score)


def _number(values: dict[str, str], key: str) -> float:
    try:
        number = float(values[key])
    except KeyError:
        raise ValueError(f"no {key}") from None
    except ValueError:
        raise ValueError(f"{key} {values[key][:40]!r} is not a number") from None
    if not math.isfinite(number):
        raise ValueError(f"{key} {number} is not finite")
    return number
