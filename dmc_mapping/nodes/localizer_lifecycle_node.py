"""localizer_lifecycle_node: the localizer as a managed node, for nav2-style bringup.

A lifecycle manager (nav2's ``lifecycle_manager``, ``ros2 lifecycle set``, the launch file's
``managed:=true``) configures and activates it; ``ros2 run dmc_mapping localizer_node`` stays the
plain node. Everything else is :class:`LocalizerNode`'s.
"""

from __future__ import annotations

from rclpy.lifecycle import LifecycleNode, State, TransitionCallbackReturn

from dmc_mapping.nodes.localizer_node import NODE_NAME, LocalizerNode
from dmc_mapping.ros.lifecycle import TransitionGuard
from dmc_mapping.ros.node_main import run_node


class LocalizerLifecycleNode(LocalizerNode, LifecycleNode):
    """The localizer as a managed node (nav2-style bringup); see the module docstring. A transition
    the current state does not offer is refused with a reason (``ros.lifecycle``), never the end of
    the process."""

    MANAGED = True

    def __init__(self, node_name: str = NODE_NAME, **node_kwargs) -> None:
        super().__init__(node_name, **node_kwargs)
        self._transitions = TransitionGuard(self)

    def on_configure(self, state: State) -> TransitionCallbackReturn:
        try:
            self._start()
        except (ValueError, OSError) as error:
            self.get_logger().error(f"cannot configure: {error}")
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        self._active = True
        return super().on_activate(state)

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        self._active = False
        return super().on_deactivate(state)

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        self._stop()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        self._active = False
        if self._running:
            self._stop()
        return TransitionCallbackReturn.SUCCESS


def main(args: list[str] | None = None) -> int:
    return run_node(LocalizerLifecycleNode, NODE_NAME, args)


if __name__ == "__main__":
    raise SystemExit(main())
