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
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

from dmc_mapping.ros.diagnostics import NodeStatistics

T = TypeVar("T")


class _WorkerThread(ABC):
    """One daemon thread taking work under a condition; work that raises is counted as ``errors`` and
    logged, never the end of the node's only worker."""

    #: what a failure log line says failed
    WHAT = "a piece of work"

    def __init__(self, stats: NodeStatistics, name: str) -> None:
        self._stats = stats
        self._condition = threading.Condition()
        self._busy = False
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def stop(self, timeout_s: float = 10.0) -> None:
        """End the thread (waiting at most ``timeout_s``); what is left to do is each worker's rule."""
        with self._condition:
            self._stopping = True
            self._condition.notify()
        self._thread.join(timeout_s)

    @abstractmethod
    def _next(self) -> Callable[[], None] | None:
        """With the condition held: wait for the next work, None to end the thread."""

    def _run(self) -> None:
        while True:
            with self._condition:
                work = self._next()
                if work is None:
                    return
                self._busy = True
            try:
                work()
            except Exception:
                self._stats.count("errors")
                self._stats.logger.error(f"{self.WHAT} failed:\n{traceback.format_exc()}")
            finally:
                with self._condition:
                    self._busy = False


class LatestFrameWorker(_WorkerThread, Generic[T]):
    WHAT = "processing a frame"

    def __init__(self, process: Callable[[T], None], stats: NodeStatistics, name: str) -> None:
        super().__init__(stats, name)
        self._process = process
        self._waiting: T | None = None
        self._has_waiting = False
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

    def _next(self) -> Callable[[], None] | None:
        """Stopping drops the frame waiting."""
        while not self._has_waiting and not self._stopping:
            self._condition.wait()
        if self._stopping:
            return None
        item, self._waiting, self._has_waiting = self._waiting, None, False
        self._stats.set("queue", 0)
        return lambda: self._process(item)  # type: ignore[arg-type]


class OrderedWorker(_WorkerThread):
    """A bounded first-in first-out queue of tasks, run in order by one worker thread.

    The mapper decides every frame in stamp order and writes keyframes to SQLite, which can block
    for seconds while another process holds the file's lock. Run here, a blocked write holds up
    only the queue, not the executor: frames keep arriving, and once ``max_tasks`` wait,
    ``submit`` refuses and the caller answers the frame at once (``map_busy``). Tasks submitted
    with ``always=True`` (a reset between frames) are never refused, so order is kept.
    """

    WHAT = "deciding a frame"

    def __init__(self, stats: NodeStatistics, name: str, max_tasks: int) -> None:
        super().__init__(stats, name)
        self.max_tasks = max_tasks
        self._tasks: deque[Callable[[], None]] = deque()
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

    def _next(self) -> Callable[[], None] | None:
        """Stopping runs what is queued first."""
        while not self._tasks and not self._stopping:
            self._condition.wait()
        if not self._tasks:
            return None
        task = self._tasks.popleft()
        self._stats.set("queue", len(self._tasks))
        return task
