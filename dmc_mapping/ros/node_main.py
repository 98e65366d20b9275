"""The ros2/demos ``main()`` idiom, once for the four nodes.

init → construct → spin; Ctrl-C and an external shutdown end it quietly; a start-up the node
refuses (invalid parameter, unusable map) is one line on stderr and exit status 1, not a
traceback; the node is always destroyed and rclpy shut down.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


def run_node(
    factory: Callable[[], Node],
    name: str,
    args: Sequence[str] | None = None,
    refused: tuple[type[BaseException], ...] = (),
) -> int:
    rclpy.init(args=args)
    node: Node | None = None
    try:
        node = factory()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, ParameterException, *refused) as error:
        print(f"{name}: cannot start: {error}", file=sys.stderr, flush=True)
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
