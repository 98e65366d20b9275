"""One thread runs every torch computation of the process.

torch's CPU kernels parallelise with OpenMP, and libgomp keeps one thread team per calling thread.
When several threads call torch (the scene classifier's worker, the memorability worker, the
thread that loaded the weights), the process holds several teams, more OpenMP threads than cores,
and libgomp then throttles its spin-wait: each of a ResNet-152 pass's ~2000 parallel regions ends
in a futex sleep and wake-up. On 2 cores a 160 ms pass took 300 ms that way (24 000 context
switches for 12 frames against 1 with a single team). Loading and inference therefore go through
:func:`on_torch_thread`, which runs them on one long-lived thread, so the process keeps one team.

Calls made on the torch thread itself run inline, so decorated functions may call each other;
but a function running there must never wait for torch work another thread has queued (it would
wait behind itself), which is why ``InferenceEngine.trunk_for_frame`` is not decorated: its waiting
happens on the caller's thread. Exceptions reach the caller unchanged. Computations queue one
behind the other, which is what a few CPU cores or one GPU want anyway. The thread is a daemon:
Ctrl+C during a long computation (training) ends the process instead of waiting for it to finish.
"""

from __future__ import annotations

import atexit
import functools
import queue
import threading
from collections.abc import Callable
from concurrent.futures import Future, wait
from typing import Any, ParamSpec, TypeVar

P = ParamSpec("P")
R = TypeVar("R")

THREAD_NAME = "dmc_torch"
#: seconds the interpreter's exit waits for the computation in progress (see ``_finish_at_exit``)
EXIT_WAIT_S = 10.0

_Job = tuple[Future, Callable[..., Any], tuple[Any, ...], dict[str, Any]]

_local = threading.local()
_jobs: queue.SimpleQueue[_Job] = queue.SimpleQueue()
_thread: threading.Thread | None = None
_thread_lock = threading.Lock()


def is_torch_thread() -> bool:
    """True on the thread that runs the process's torch work."""
    return getattr(_local, "is_torch_thread", False)


def _serve() -> None:
    _local.is_torch_thread = True
    while True:
        future, function, args, kwargs = _jobs.get()
        if not future.set_running_or_notify_cancel():
            continue
        try:
            future.set_result(function(*args, **kwargs))
        except BaseException as error:  # handed to the caller, which re-raises it
            future.set_exception(error)


def _start() -> None:
    global _thread
    with _thread_lock:
        if _thread is None or not _thread.is_alive():
            _thread = threading.Thread(target=_serve, name=THREAD_NAME, daemon=True)
            _thread.start()


@atexit.register
def _finish_at_exit() -> None:
    """Cancel the queued computations and let the one in progress end before Python finalizes: a
    daemon thread still inside torch then is ended by ``pthread_exit`` when it takes the GIL back,
    which unwinds through pybind11's noexcept destructors and aborts the process ("terminate called
    without an active exception"), as Ctrl-C did while a node's start-up loaded its weights."""
    if _thread is None or not _thread.is_alive() or is_torch_thread():
        return
    while True:
        try:
            future, *_ = _jobs.get_nowait()
        except queue.Empty:
            break
        future.cancel()
    finished: Future[None] = Future()
    _jobs.put((finished, lambda: None, (), {}))
    wait([finished], timeout=EXIT_WAIT_S)


def run_on_torch_thread(function: Callable[P, R], *args: P.args, **kwargs: P.kwargs) -> R:
    """``function(*args, **kwargs)`` on the torch thread; its result or its exception."""
    if is_torch_thread():
        return function(*args, **kwargs)
    _start()
    future: Future[R] = Future()
    _jobs.put((future, function, args, kwargs))
    return future.result()


def on_torch_thread(function: Callable[P, R]) -> Callable[P, R]:
    """Decorator: every call of ``function`` runs on the torch thread."""

    @functools.wraps(function)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        return run_on_torch_thread(function, *args, **kwargs)

    return wrapper


@on_torch_thread
def set_torch_threads(threads: int) -> None:
    """torch's intra-op thread count, set on the thread that uses it (OpenMP's setting is per thread)."""
    import torch

    if threads < 1:
        raise ValueError(f"torch threads must be >= 1, got {threads}")
    torch.set_num_threads(threads)


@on_torch_thread
def torch_threads() -> int:
    """torch's intra-op thread count as the torch thread sees it."""
    import torch

    return torch.get_num_threads()
