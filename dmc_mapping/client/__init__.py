"""The consumer API a robot stack copies: the map's keyframes as complete records.

    from dmc_mapping.client import KeyframeListener, read_map

``KeyframeListener`` (needs rclpy) pairs the mapper's three keyframe topics by stamp;
``read_map`` yields the same ``Keyframe`` records from a map file without ROS. See docs/client.md.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dmc_mapping.client.records import Keyframe, KeyframeAssembler, read_map

if TYPE_CHECKING:
    from dmc_mapping.client.listener import KeyframeListener

__all__ = ["Keyframe", "KeyframeAssembler", "KeyframeListener", "read_map"]


def __getattr__(name: str) -> object:
    """KeyframeListener is imported on first use, so reading a map file never needs rclpy."""
    if name == "KeyframeListener":
        from dmc_mapping.client.listener import KeyframeListener

        return KeyframeListener
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
