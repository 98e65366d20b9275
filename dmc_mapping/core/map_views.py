"""What the map's RViz/Foxglove view shows, as plain data: a colour per scene class, one sphere per
keyframe, and a text label where the class changes along the route.

Pure Python, so the mapper's live ``visual_map/markers`` and ``dmc-mapping map export`` draw the
same picture from one rule; each turns the view into ``visualization_msgs/MarkerArray`` its own way
(rclpy messages, rosbags messages).
"""

from __future__ import annotations

import colorsys
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

from dmc_mapping.core.sampling import UNDEFINED_CLASS

#: the class a keyframe taken without a scene result is stored under
UNCLASSIFIED = "unclassified"
RGBA = tuple[float, float, float, float]
#: undefined and unclassified keyframes: no class colour to tell them apart by
GREY: RGBA = (0.6, 0.6, 0.6, 1.0)
#: labels float this many sphere diameters above their keyframe, this many diameters tall
LABEL_HEIGHT = 2.0
LABEL_SIZE = 1.5


def class_colour(label: str) -> RGBA:
    """A stable colour per scene class (same label, same colour, in every run and process)."""
    if label in (UNDEFINED_CLASS, UNCLASSIFIED):
        return GREY
    hue = (zlib.crc32(label.encode()) % 360) / 360.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.8, 0.95)
    return (r, g, b, 1.0)


@dataclass(frozen=True)
class Label:
    """A class name drawn above the first keyframe of a stretch of that class."""

    keyframe_index: int  # position in the keyframe sequence (also the marker id)
    text: str
    position: tuple[float, float, float]
    colour: RGBA


@dataclass(frozen=True)
class MarkerView:
    """The markers of a map: a sphere list (one point and colour per keyframe) and the labels."""

    points: list[tuple[float, float, float]]
    colours: list[RGBA]
    labels: list[Label]
    sphere_diameter: float
    text_height: float


def marker_view(
    positions: Sequence[Sequence[float]], classes: Sequence[str], scale: float = 1.0
) -> MarkerView:
    """The view of keyframes at ``positions`` with scene ``classes`` (same order), spheres ``scale`` m
    across. One sphere list keeps the message small for maps of many thousands of keyframes."""
    if len(positions) != len(classes):
        raise ValueError(f"{len(positions)} positions but {len(classes)} classes")
    if not scale > 0:
        raise ValueError(f"marker scale must be positive, got {scale}")
    points = [(float(p[0]), float(p[1]), float(p[2])) for p in positions]
    labels = []
    previous = None
    for index, (point, label) in enumerate(zip(points, classes, strict=True)):
        if label == previous:
            continue
        previous = label
        x, y, z = point
        labels.append(Label(index, label, (x, y, z + LABEL_HEIGHT * scale), class_colour(label)))
    return MarkerView(points, [class_colour(label) for label in classes], labels, scale, LABEL_SIZE * scale)
