"""One torch thread per process: whichever thread asks, loading and passes run on the same one."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from dmc_mapping.models.backbones import BackboneSpec
from dmc_mapping.models.heads import SceneEmbedder
from dmc_mapping.models.inference_engine import InferenceEngine
from dmc_mapping.models.torch_thread import (
    THREAD_NAME,
    is_torch_thread,
    on_torch_thread,
    run_on_torch_thread,
    set_torch_threads,
    torch_threads,
)
from dmc_mapping.models.trunk_types import PREPROCESSINGS


def _in_threads(work, count: int = 3) -> list[object]:
    results: list[object] = [None] * count

    def call(slot: int) -> None:
        results[slot] = work()

    threads = [threading.Thread(target=call, args=(slot,)) for slot in range(count)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    return results


def test_every_caller_thread_gets_its_work_run_on_the_one_torch_thread() -> None:
    names = _in_threads(lambda: run_on_torch_thread(lambda: threading.current_thread().name))
    assert names == [THREAD_NAME] * 3
    assert not is_torch_thread()
    assert run_on_torch_thread(is_torch_thread) is True


def test_engine_passes_and_heads_run_on_the_torch_thread_from_any_caller() -> None:
    engine = InferenceEngine(BackboneSpec("tiny"), torch.device("cpu"), PREPROCESSINGS["resmem"])
    seen: list[str] = []
    engine.backbone.register_forward_hook(lambda *_: seen.append(threading.current_thread().name))
    frame = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    embedder = SceneEmbedder()
    outputs = _in_threads(lambda: embedder(engine.trunk([frame]).pooled))
    assert seen == [THREAD_NAME] * 3
    assert all(np.array_equal(outputs[0], other) for other in outputs[1:])  # type: ignore[arg-type]


def test_errors_reach_the_caller_and_the_thread_keeps_serving() -> None:
    @on_torch_thread
    def fail() -> None:
        raise ValueError("bad frame")

    with pytest.raises(ValueError, match="bad frame"):
        fail()
    assert run_on_torch_thread(lambda: 41 + 1) == 42


def test_nested_calls_run_inline_instead_of_deadlocking() -> None:
    @on_torch_thread
    def inner() -> str:
        return threading.current_thread().name

    @on_torch_thread
    def outer() -> str:
        return inner()  # already on the torch thread: must not queue behind itself

    assert outer() == THREAD_NAME


def test_thread_count_is_set_where_it_is_used() -> None:
    before = torch_threads()
    try:
        set_torch_threads(1)
        assert torch_threads() == 1
        with pytest.raises(ValueError, match=">= 1"):
            set_torch_threads(0)
    finally:
        set_torch_threads(before)
