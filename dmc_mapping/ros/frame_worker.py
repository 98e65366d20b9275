"""Worker threads that keep slow work off the executor: a latest-only frame queue, and an
ordered bounded task queue.

Networks are slower than cameras: a frame that arrives while the worker is busy replaces the one
waiting, so the node always works on the newest frame and its latency stays bounded. Every
replaced frame is counted as ``dropped_by_queue`` on /diagnostics (frames lost before the node
are ``lost_in_transport``, counted by ``ros.image_input``).
"""

from __future__ import annotations

import threading
import traceback
from collections import deque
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
                self._stats.count("dropped_by_queue")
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


class OrderedWorker:
    """A bounded first-in first-out queue of tasks, run in order by one worker thread.

    The mapper decides every frame in stamp order and writes keyframes to SQLite, which can block
    for seconds while another process holds the file's lock. Run here, a blocked write holds up
    only the queue, not the executor: frames keep arriving, and once ``max_tasks`` wait,
    ``submit`` refuses and the caller answers the frame at once (``map_busy``). Tasks submitted
    with ``always=True`` (a reset between frames) are never refused, so order is kept.
    """

    def __init__(self, stats: NodeStatistics, name: str, max_tasks: int) -> None:
        self.max_tasks = max_tasks
        self._stats = stats
        self._condition = threading.Condition()
        self._tasks: deque[Callable[[], None]] = deque()
        self._busy = False
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, task: Callable[[], None], always: bool = False) -> bool:
        """Queue ``task``; False (and not queued) when ``max_tasks`` already wait and not ``always``."""
        with self._condition:
            if self._stopping or (not always and len(self._tasks) >= self.max_tasks):
                return False
            self._tasks.append(task)
            self._stats.set("queue", len(self._tasks))
            self._condition.notify()
            return True

    def idle(self) -> bool:
        with self._condition:
            return not self._tasks and not self._busy

    def __len__(self) -> int:
        with self._condition:
            return len(self._tasks)

    def discard(self) -> int:
        """Drop every queued task (a shutdown that can no longer announce them); how many there were."""
        with self._condition:
            count = len(self._tasks)
            self._tasks.clear()
            return count

    def stop(self, timeout_s: float = 10.0) -> None:
        """Run what is queued, then end the thread (waiting at most ``timeout_s``)."""
        with self._condition:
            self._stopping = True
            self._condition.notify()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            with self._condition:
                while not self._tasks and not self._stopping:
                    self._condition.wait()
                if not self._tasks:
                    return
                task = self._tasks.popleft()
                self._busy = True
                self._stats.set("queue", len(self._tasks))
            try:
                task()
            except Exception:  # one failing frame must not end the decisions of every later one
                self._stats.count("errors")
                self._stats.logger.error(f"deciding a frame failed:\n{traceback.format_exc()}")
            finally:
                with self._condition:
                    self._busy = False
