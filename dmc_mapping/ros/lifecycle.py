"""Lifecycle transition requests that are always answered, never fatal.

rclpy's ``LifecycleNode`` triggers a requested transition without asking whether the current state
has it: ``ChangeState`` with an unknown id (99), ``activate`` before ``configure`` or
``deactivate`` before ``configure`` raises ``RCLError: ... Transition is not registered`` from the
service callback, the exception leaves the executor's spin and the process dies (a bare
``rclpy.lifecycle.LifecycleNode`` dies the same way). :class:`TransitionGuard` wraps a node's
``~/change_state`` service: a request is checked against the transitions the current state offers
(the node's own ``~/get_available_transitions`` answer) and refused with ``success: false`` and a
log line saying why; one transition runs at a time, so a request that comes while another is in
progress (another thread, a transition callback that spins) is refused too. Both managed nodes use it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node


def _own_service(node: Node, srv_type: type, name: str) -> Any:
    """One of the lifecycle services rclpy made for ``node`` (they are in ``node.services``)."""
    for service in node.services:
        if service.srv_type is srv_type and service.srv_name.endswith(f"/{name}"):
            return service
    raise ValueError(f"{node.get_name()} has no {name} service: is it a LifecycleNode?")


class TransitionGuard:
    """Refuses, with a reason, every ``~/change_state`` request the current state cannot take."""

    def __init__(self, node: Node) -> None:
        self._logger = node.get_logger()
        self._change_state = _own_service(node, ChangeState, "change_state")
        self._get_state: Callable[..., Any] = _own_service(node, GetState, "get_state").callback
        self._get_transitions: Callable[..., Any] = _own_service(
            node, GetAvailableTransitions, "get_available_transitions"
        ).callback
        self._trigger: Callable[..., Any] = self._change_state.callback
        self._change_state.callback = self._on_change_state
        self._busy = threading.Lock()

    def state(self) -> str:
        """The current state's label (``unconfigured``, ``inactive``, ``active``, ``configuring`` ...)."""
        return self._get_state(GetState.Request(), GetState.Response()).current_state.label

    def available(self) -> dict[int, str]:
        """The transitions the current state offers: id -> label."""
        answer = self._get_transitions(GetAvailableTransitions.Request(), GetAvailableTransitions.Response())
        return {item.transition.id: item.transition.label for item in answer.available_transitions}

    def refusal(self, request: ChangeState.Request) -> str | None:
        """Why the current state cannot take ``request``; None when it can."""
        available = self.available()
        label = request.transition.label
        known = label in available.values() if label else request.transition.id in available
        if known:
            return None
        asked = f"{label!r}" if label else f"id {request.transition.id}"
        offered = ", ".join(f"{name} ({number})" for number, name in sorted(available.items())) or "none"
        return f"transition {asked} is not available in state {self.state()!r} (available: {offered})"

    def _on_change_state(self, request: ChangeState.Request, response: ChangeState.Response) -> ChangeState.Response:
        if not self._busy.acquire(blocking=False):
            return self._refuse(response, f"transition {request.transition.label or request.transition.id} "
                                          "refused: another transition is in progress")  # fmt: skip
        try:
            if reason := self.refusal(request):
                return self._refuse(response, reason)
            try:
                return self._trigger(request, response)
            except _rclpy.RCLError as error:  # the state machine refused after all
                return self._refuse(response, f"transition refused by the state machine: {error}")
        finally:
            self._busy.release()

    def _refuse(self, response: ChangeState.Response, reason: str) -> ChangeState.Response:
        self._logger.warning(reason)
        response.success = False
        return response
