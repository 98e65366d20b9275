"""The nodes' per-frame computations without ROS, each stage timed: what ``bench pipeline`` compares
the pipeline with, and where a frame's time goes."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from dmc_mapping.models.backbone_spec import DEFAULT_BACKBONE

#: what a frame costs in the network nodes, in the order they run it
STAGES = ("trunk", "head", "scene", "entropy", "staticity", "descriptor")


class NetworksAlone:
    """The per-frame computations of the nodes with their default settings, called directly in a
    loop on the nodes' own engine: one trunk pass (with its preprocessing), the ResMem head, the scene
    embedding and classification, entropy, HOG staticity, the patchnorm descriptor. As in the
    memorability node (``core.memorability.FrameScorer``), entropy and staticity run on a thread of
    their own beside the trunk and the head, so each stage's time is its own, measured while the
    other side runs."""

    def __init__(self, bag_settings: Any, backend: str, precision: str) -> None:
        from dmc_mapping.core.dynamic_objects import HogPeopleDetector, hog_available
        from dmc_mapping.core.memorability import MemorabilityParams
        from dmc_mapping.core.place_descriptors import PatchNormDescriber
        from dmc_mapping.core.scene_retrieval import ReferenceClasses, SceneClassifier
        from dmc_mapping.models.backbones import BackboneSpec
        from dmc_mapping.models.engine import get_engine
        from dmc_mapping.models.heads import SceneEmbedder
        from dmc_mapping.models.resmem import get_resmem_scorer

        s = bag_settings
        self.engine = get_engine(BackboneSpec(s.backbone), "resmem", s.device, s.threads, backend, precision)
        self.embedder = SceneEmbedder(None, self.engine.device)
        self.classifier = SceneClassifier(ReferenceClasses.from_folder(
            s.scene_classes, lambda images: self.embedder(self.engine.trunk(images).pooled)))
        resmem = s.backbone == DEFAULT_BACKBONE  # the memorability node's scorer, not a second head
        self.resmem = get_resmem_scorer(s.device, s.threads, backend=backend, precision=precision) if resmem else None
        self.detector = HogPeopleDetector() if hog_available() else None  # the memorability node's default
        defaults = MemorabilityParams()
        self.params = MemorabilityParams(w_memorability=defaults.w_memorability if self.resmem else 0.0,
                                         w_staticity=defaults.w_staticity if self.detector else 0.0)
        self.patchnorm = PatchNormDescriber()

    def _frame(self, rgb: Any, timed: Callable[[str, Callable[[], Any]], Any], pixels: ThreadPoolExecutor) -> None:
        from dmc_mapping.core.memorability import combine, local_entropy, staticity

        p = self.params

        def pixel_components() -> tuple[float, float]:
            entropy = timed("entropy", lambda: local_entropy(rgb, p.entropy_radius, p.entropy_footprint,
                                                                p.entropy_size))  # fmt: skip
            if self.detector is None:
                return entropy, float("nan")
            return entropy, timed("staticity", lambda: staticity(self.detector(rgb), rgb.shape[0], rgb.shape[1]))

        beside = pixels.submit(pixel_components)
        trunk = timed("trunk", lambda: self.engine.trunk([rgb], batch_size=1))
        memorability = float(timed("head", lambda: self.resmem.score_trunk(trunk))[0]) if self.resmem else float("nan")
        timed("scene", lambda: self.classifier.classify_batch(self.embedder(trunk.pooled)))
        combine(p, memorability, *beside.result())
        timed("descriptor", lambda: self.patchnorm.describe([rgb]))

    def measure(self, bag: Path, warmup: int) -> dict[str, Any]:
        """fps over the frames of ``bag`` after ``warmup`` (those run first, untimed, as in the replays),
        and the median ms of each stage per frame."""
        from dmc_mapping.datasets.bag_io import iter_images

        frames = [rgb for _, rgb in iter_images(bag)]
        stage_ms: dict[str, list[float]] = {stage: [] for stage in STAGES}

        def timed(stage: str, run: Callable[[], Any]) -> Any:
            start = time.perf_counter()
            result = run()
            stage_ms[stage].append(1e3 * (time.perf_counter() - start))
            return result

        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="networks_alone_pixels") as pixels:
            for rgb in frames[:warmup]:
                self._frame(rgb, lambda _stage, run: run(), pixels)
            frames = frames[warmup:]
            started = time.perf_counter()
            for rgb in frames:
                self._frame(rgb, timed, pixels)
            elapsed = time.perf_counter() - started
        return {"frames": len(frames), "fps": len(frames) / elapsed,
                "stages_ms": {stage: statistics.median(ms) if ms else 0.0 for stage, ms in stage_ms.items()}}  # fmt: skip
