"""The console scripts' entry points (``setup.py``; ``ros2 run dmc_mapping <node>`` runs them).

Each takes the stop signals before it imports its node's module, so a Ctrl-C or SIGTERM during
those imports (rclpy, numpy, OpenCV, torch: about half a second) is a clean stop with status 0, like
one at any later moment (``ros.node_main``). This module imports nothing heavy itself.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib import import_module

from dmc_mapping.stop_signals import take_stop_signals


def _entry(module: str) -> Callable[[], int]:
    """The console script of ``dmc_mapping.nodes.<module>``: its ``main()``, the signals taken first."""

    def main() -> int:
        take_stop_signals()
        return int(import_module(f"dmc_mapping.nodes.{module}").main())

    return main


scene_classifier_node = _entry("scene_classifier_node")
memorability_node = _entry("memorability_node")
dmc_mapper_node = _entry("dmc_mapper_node")
dmc_mapper_lifecycle_node = _entry("dmc_mapper_lifecycle_node")
localizer_node = _entry("localizer_node")
localizer_lifecycle_node = _entry("localizer_lifecycle_node")
