"""ResMem on the shared trunk: the process's scorer, whose head runs beside the engine's trunk pass.

The head, its checkpoint and the scoring of a trunk pass are :mod:`dmc_mapping.models.resmem_head`;
here the scorer gets its engine from the process-wide registry (so the scene classifier and the
memorability node share the pass) and its head in the engine's backend and precision: torch's
module, or the exported head graph, compiled in BF16 when the trunk runs BF16 (the accuracy budget
that admitted the BF16 trunk was measured with that head, models.bf16).
"""

from __future__ import annotations

import pathlib

from dmc_mapping.models.backbones import DEFAULT_BACKBONE, BackboneSpec, resmem_checkpoint_path
from dmc_mapping.models.engine import get_engine
from dmc_mapping.models.export_cache import checkpoint_sha256
from dmc_mapping.models.exported_graphs import load_resmem_head_graph
from dmc_mapping.models.inference_engine import InferenceEngine
from dmc_mapping.models.resmem_head import (
    RESMEM_INPUT_SIZE,
    RESMEM_PREPROCESSING,
    ResMemHead,
    ResMemScorer,
    head_precision,
    load_resmem_head,
)
from dmc_mapping.models.torch_thread import on_torch_thread
from dmc_mapping.models.trunk_types import GraphRunner

_SCORERS: dict[tuple[str, str, str, str], ResMemScorer] = {}


@on_torch_thread
def get_resmem_scorer(
    device: str = "auto", threads: int = 0, checkpoint_path: str = "", backend: str = "torch", precision: str = "auto"
) -> ResMemScorer:
    """The process's ResMem scorer on the shared ``resnet152_imagenet`` engine (built once).

    ``checkpoint_path`` empty uses the resmem package's ``model.pt`` for trunk and head alike,
    which is what makes the engine the one the scene classifier uses by default. ``backend`` and
    ``precision`` choose the engine as in ``get_engine``; the head follows the engine's backend and
    precision (an INT8 trunk keeps an FP32 head).
    """
    engine = get_engine(
        BackboneSpec(DEFAULT_BACKBONE, checkpoint_path), RESMEM_PREPROCESSING, device, threads, backend, precision
    )
    key = (checkpoint_path, str(engine.device), engine.backend, engine.precision)
    scorer = _SCORERS.get(key)
    if scorer is None:
        scorer = ResMemScorer(engine, _head_for(engine, checkpoint_path, threads))
        _SCORERS[key] = scorer
    return scorer


def _head_for(engine: InferenceEngine, checkpoint_path: str, threads: int) -> ResMemHead | GraphRunner:
    if engine.backend == "torch":
        return load_resmem_head(checkpoint_path or None)
    source = pathlib.Path(checkpoint_path) if checkpoint_path else resmem_checkpoint_path()
    runner, _entry = load_resmem_head_graph(
        lambda: load_resmem_head(source), checkpoint_sha256(source), RESMEM_INPUT_SIZE, engine.backend, threads,
        head_precision(engine.precision),
    )  # fmt: skip
    return runner
