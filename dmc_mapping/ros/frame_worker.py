"""A latest-only frame queue served by one worker thread.

Networks are slower than cameras: a frame that arrives while the worker is busy replaces the one
waiting, so the node always works on the newest frame and its latency stays bounded. Every
replaced frame is counted as ``dropped`` on /diagnostics.
"""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable
from typing import Generic, TypeVar

from dmc_mapping.ros.diagnostics import NodeStatistics

T = TypeVar("T")


class LatestFrameWorker(Generic[T]):
    def __init__(self, process: Callable[[T], None], stats: NodeStatistics, name: str) -> None:
        self._process = process
        self._stats = stats
        self._condition = threading.Condition()
        self._waiting: T | None = None
        self._has_waiting = False
        self._busy = False
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, item: T) -> None:
        with self._condition:
            if self._has_waiting:
                self._stats.count("dropped")
            self._waiting, self._has_waiting = item, True
            self._stats.set("queue", 1)
            self._condition.notify()

    def idle(self) -> bool:
        """True when nothing waits and nothing is being processed."""
        with self._condition:
            return not self._has_waiting and not self._busy

    def stop(self, timeout_s: float = 5.0) -> None:
        with self._condition:
            self._stopping = True
            self._condition.notify()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            with self._condition:
                while not self._has_waiting and not self._stopping:
                    self._condition.wait()
                if self._stopping:
                    return
                item, self._waiting, self._has_waiting = self._waiting, None, False
                self._busy = True
                self._stats.set("queue", 0)
            try:
                self._process(item)  # type: ignore[arg-type]
            except Exception:  # a bad frame must not kill the node's only worker
                self._stats.count("errors")
                self._stats.logger.error(f"processing a frame failed:\n{traceback.format_exc()}")
            finally:
                with self._condition:
                    self._busy = False
