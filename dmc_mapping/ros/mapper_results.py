"""The per-frame results the mapper joins, checked at the boundary.

A result comes from another process over DDS, so nothing in it is trusted: a scene result needs a
printable label of sane length, one of the classes its own ``distance/<class>`` values score, and a
finite non-negative score (a distance); a memorability result a finite score in [0, 1]. A refused
result is counted (``bad_scene_result``, ``bad_memorability_result``) and its frame is decided
without it (docs/mapper.md).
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


@dataclass(frozen=True)
class MemorabilityResult:
    score: float  # the combined 0..1 score Algorithm 1 uses


def scene_result(message: str, values: dict[str, str]) -> SceneResult:
    """A scene result checked at the boundary: a printable label of sane length and a finite,
    non-negative score (a distance); ValueError says what is wrong."""
    label = values.get("class") or message
    if not label:
        raise ValueError("no class")
    if len(label) > MAX_LABEL_LENGTH:
        raise ValueError(f"a class label of {len(label)} characters (at most {MAX_LABEL_LENGTH})")
    if any(unicodedata.category(character).startswith("C") for character in label):
        raise ValueError(f"a class label with control characters: {label[:40]!r}")
    # The strings of a message end at a NUL byte in transport: "tun\0nel" arrives as "tun". The
    # distances the contract sends for every class tell such a label from a real one.
    scored = {key.removeprefix("distance/") for key in values if key.startswith("distance/")}
    if scored and label not in scored | {UNDEFINED_CLASS}:
        raise ValueError(f"class {label!r} is none of the classes the result scores ({', '.join(sorted(scored))})")
    score = _number(values, "score")
    if score < 0.0:
        raise ValueError(f"a negative score {score} (scores are distances)")
    return SceneResult(label, score)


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
