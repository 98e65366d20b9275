"""dmc_mapper_lifecycle_node: the mapper as a managed node, for nav2-style bringup.

A lifecycle manager (nav2's ``lifecycle_manager``, ``ros2 lifecycle set``, the launch file's
``managed:=true``) configures and activates it; ``ros2 run dmc_mapping dmc_mapper_node`` stays the
plain node. Everything else is :class:`DmcMapperNode`'s.
"""

from __future__ import annotations

from rclpy.lifecycle import LifecycleNode, State, TransitionCallbackReturn

from dmc_mapping.core.visual_map import MapStoreError
from dmc_mapping.nodes.dmc_mapper_node import NODE_NAME, DmcMapperNode
from dmc_mapping.ros.diagnostics import INACTIVE, UNCONFIGURED
from dmc_mapping.ros.lifecycle import TransitionGuard
from dmc_mapping.ros.node_main import run_node


class DmcMapperLifecycleNode(DmcMapperNode, LifecycleNode):
    """The mapper as a managed node (nav2-style bringup): configure opens the map and subscribes,
    activate starts deciding (inactive, frames are answered ``paused`` and ``~/pause`` is refused),
    deactivate stops it, cleanup closes the map; the inputs, ``map_path`` and the other start-up
    parameters may change between cleanup and configure. A transition the current state does not
    offer is refused with a reason (``ros.lifecycle``), never the end of the process."""

    MANAGED = True

    def __init__(self, node_name: str = NODE_NAME, **node_kwargs) -> None:
        super().__init__(node_name, **node_kwargs)
        self._transitions = TransitionGuard(self)

    def on_configure(self, state: State) -> TransitionCallbackReturn:
        try:
            self._start()
        except (MapStoreError, ValueError, OSError) as error:
            self.get_logger().error(f"cannot configure: {error}")
            return TransitionCallbackReturn.FAILURE
        self._stats.set_state("lifecycle", INACTIVE)
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        self._active = True
        self._stats.set_state("lifecycle", None)
        return super().on_activate(state)

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        self._active = False
        self._stats.set_state("lifecycle", INACTIVE)
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        self._stop()
        self._stats.set_state("lifecycle", UNCONFIGURED)
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        if self._running:
            self._stop()
        return TransitionCallbackReturn.SUCCESS


def main(args: list[str] | None = None) -> int:
    return run_node(DmcMapperLifecycleNode, NODE_NAME, args, refused=(MapStoreError,))


if __name__ == "__main__":
    raise SystemExit(main())
