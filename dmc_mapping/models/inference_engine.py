"""One inference engine: a trunk on a device with its preprocessing, batched passes, a per-frame cache.

``trunk_for_frame(key, image)`` computes a frame's trunk once however many consumers ask for it,
so the scene classifier and the memorability node share the ResNet-152 pass. Preprocessing lives
here, in one place, so every consumer sees identical inputs. The pass itself runs in torch eager
(the reference) or in a graph exported to OpenVINO or ONNX Runtime (an ``ExportedTrunk``); either
way the engine hands out the same ``TrunkOutput`` of torch tensors. Building, preprocessing and
passes run on the process's torch thread (:mod:`dmc_mapping.models.torch_thread`), whichever
thread asks. The process-wide registry of engines (``get_engine``) is :mod:`dmc_mapping.models.engine`.
"""

from __future__ import annotations

import threading
import zlib
from collections import OrderedDict
from collections.abc import Hashable, Sequence

import numpy as np
import torch

from dmc_mapping.models.backbones import Backbone, BackboneSpec, build_backbone
from dmc_mapping.models.torch_thread import on_torch_thread
from dmc_mapping.models.trunk_types import (
    INPUTS,
    LOGITS,
    POOLED,
    ExportedTrunk,
    GraphRunner,
    Preprocessing,
    TrunkInterface,
    TrunkOutput,
)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _concat(parts: Sequence[TrunkOutput]) -> TrunkOutput:
    if len(parts) == 1:
        return parts[0]
    logits = None if parts[0].logits is None else torch.cat([p.logits for p in parts])  # type: ignore[misc]
    return TrunkOutput(
        inputs=torch.cat([p.inputs for p in parts]),
        pooled=torch.cat([p.pooled for p in parts]),
        logits=logits,
        feature_maps={name: torch.cat([p.feature_maps[name] for p in parts]) for name in parts[0].feature_maps},
    )


def as_rgb_uint8(image: np.ndarray) -> np.ndarray:
    """Validate a frame: HxWx3 uint8 RGB, or HxW / HxWx1 mono (replicated to three channels)."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"expected a numpy image, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got dtype {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected HxWx3 RGB or HxW mono, got shape {image.shape}")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"empty image of shape {image.shape}")
    return image


def _fingerprint(image: np.ndarray) -> tuple[tuple[int, ...], str, int]:
    """Cheap identity of a frame's pixels (CRC-32 runs at GB/s, far below one trunk pass)."""
    array = np.ascontiguousarray(image)
    return tuple(array.shape), str(array.dtype), zlib.crc32(array.data)


class _PendingFrame:
    """A frame's trunk result, computed by the first caller and awaited by the others."""

    def __init__(self, fingerprint: tuple[tuple[int, ...], str, int]) -> None:
        self.fingerprint = fingerprint
        self.done = threading.Event()
        self.result: TrunkOutput | None = None
        self.error: BaseException | None = None


class InferenceEngine:
    """A backbone on a device with its preprocessing, batched forward and a per-frame cache.

    Forward passes run one at a time, on the torch thread: the backbone's stage hooks hold per-pass
    state, and on a few CPU cores concurrent passes would only compete for the same cores. With
    ``exported`` the passes run in that graph and ``backbone`` is None (no torch weights held).
    """

    @on_torch_thread
    def __init__(
        self,
        spec: BackboneSpec,
        device: torch.device,
        preprocessing: Preprocessing,
        frame_cache_size: int = 16,
        backbone: Backbone | None = None,
        exported: ExportedTrunk | None = None,
    ) -> None:
        self.spec = spec
        self.device = device
        self.preprocessing = preprocessing
        self.exported = exported
        if exported is None:
            self.backbone: Backbone | None = (backbone or build_backbone(spec)).to(device).eval().requires_grad_(False)
            self.backend = "torch"
            self.precision = "fp32"
            #: how the precision was chosen, for the start-up log and /diagnostics
            self.precision_detail = "the torch reference"
            self.interface = TrunkInterface(
                self.backbone.feature_layers, self.backbone.has_classifier, self.backbone.feature_dim
            )
        else:
            if device.type != "cpu":
                raise ValueError(f"an exported trunk runs on the CPU, not {device}")
            self.backbone = None
            self.backend = exported.runner.backend
            self.precision = exported.precision
            self.precision_detail = exported.detail
            self.interface = exported.interface
        self.pass_count = 0
        #: frames whose key was cached with other pixels (e.g. two replays with the same stamps)
        self.key_collisions = 0
        self._frame_cache_size = max(1, frame_cache_size)
        self._frames: OrderedDict[Hashable, _PendingFrame] = OrderedDict()
        self._frames_lock = threading.Lock()
        self._mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)

    @classmethod
    def on_graph(cls, spec: BackboneSpec, preprocessing: Preprocessing, runner: GraphRunner,
                 interface: TrunkInterface) -> InferenceEngine:  # fmt: skip
        """An engine on the CPU around a compiled trunk graph, in the precision the runner computes in
        (the accuracy measurements build their candidates so, outside the process registry)."""
        return cls(spec, torch.device("cpu"), preprocessing, exported=ExportedTrunk(runner, interface, runner.precision))

    def describe(self) -> str:
        """Backend and precision, and why: what a node logs at start-up and puts on /diagnostics."""
        detail = f" ({self.precision_detail})" if self.precision_detail else ""
        return f"{self.backend} {self.precision}{detail}"

    @property
    def feature_dim(self) -> int:
        return self.interface.feature_dim

    @property
    def feature_layers(self) -> tuple[str, ...]:
        """The stages whose maps every ``TrunkOutput`` carries."""
        return self.interface.feature_layers

    @property
    def has_classifier(self) -> bool:
        return self.interface.has_classifier

    @on_torch_thread
    def preprocess(self, images: Sequence[np.ndarray]) -> torch.Tensor:
        """[N, 3, H, W] float batch on the CPU from HxWx3 uint8 RGB frames (any sizes).

        The resize is PIL's bilinear (what torchvision's Resize does on the PIL images ResMem was
        trained on), so the "resmem" preprocessing reproduces ResMem's transform exactly.
        """
        from PIL import Image
        from torchvision.transforms import functional as tvf

        if len(images) == 0:
            raise ValueError("no images to preprocess")
        p = self.preprocessing
        height, width = p.resize
        rows = []
        for image in images:
            resized = Image.fromarray(as_rgb_uint8(image)).resize((width, height), Image.Resampling.BILINEAR)
            chw = torch.from_numpy(np.array(resized)).permute(2, 0, 1)
            if p.crop is not None:
                chw = tvf.center_crop(chw, [p.crop, p.crop])
            rows.append(chw)
        batch = torch.stack(rows).float().div_(255.0)
        if p.normalize:
            batch = (batch - self._mean) / self._std
        return batch

    @on_torch_thread
    def trunk(self, images: Sequence[np.ndarray], batch_size: int = 8) -> TrunkOutput:
        """Preprocess and run the trunk over ``images`` in batches of ``batch_size``."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if len(images) == 0:
            raise ValueError("no images to run the trunk on")
        parts = []
        for start in range(0, len(images), batch_size):
            inputs = self.preprocess(images[start : start + batch_size]).to(self.device)
            parts.append(self._forward(inputs))
            self.pass_count += 1
        return _concat(parts)

    def _forward(self, inputs: torch.Tensor) -> TrunkOutput:
        if self.exported is None:
            assert self.backbone is not None
            with torch.inference_mode():
                out = self.backbone(inputs)
            return TrunkOutput(inputs, out.pooled, out.logits, dict(out.feature_maps))
        outputs = self.exported.runner.run({INPUTS: inputs.numpy()})
        logits = torch.from_numpy(outputs[LOGITS]) if self.interface.has_classifier else None
        maps = {layer: torch.from_numpy(outputs[layer]) for layer in self.interface.feature_layers}
        return TrunkOutput(inputs, torch.from_numpy(outputs[POOLED]), logits, maps)

    @on_torch_thread
    def pooled_features(self, images: Sequence[np.ndarray], batch_size: int = 8) -> np.ndarray:
        """[N, feature_dim] float32 pooled features on the CPU: the embedding before any head."""
        return self.trunk(images, batch_size).pooled.float().cpu().numpy()

    def trunk_for_frame(self, key: Hashable, image: np.ndarray) -> TrunkOutput:
        """The trunk of one frame, computed once per ``key`` (e.g. ``(stamp_ns, frame_id)``).

        The first caller for a key computes; concurrent callers for that key wait for its result.
        Results stay in a small LRU cache; a failed computation is not cached (a retry recomputes)
        and its error reaches every caller that waited for it. A cached key whose pixels differ
        from ``image`` (two sources or replays sharing stamps) is recomputed, never served stale.
        """
        if not isinstance(image, np.ndarray):
            raise ValueError(f"expected a numpy image, got {type(image).__name__}")
        fingerprint = _fingerprint(image)
        with self._frames_lock:
            pending = self._frames.get(key)
            if pending is not None and pending.fingerprint != fingerprint:
                self.key_collisions += 1
                pending = None
            owner = pending is None
            if owner:
                pending = _PendingFrame(fingerprint)
                self._frames[key] = pending
                self._frames.move_to_end(key)
                while len(self._frames) > self._frame_cache_size:
                    self._frames.popitem(last=False)
            else:
                self._frames.move_to_end(key)
        assert pending is not None
        if owner:
            try:
                pending.result = self.trunk([image], batch_size=1)
            except BaseException as exc:
                pending.error = exc
                with self._frames_lock:
                    if self._frames.get(key) is pending:
                        del self._frames[key]
                raise
            finally:
                pending.done.set()
            return pending.result
        pending.done.wait()
        if pending.error is not None:
            raise pending.error
        assert pending.result is not None
        return pending.result


def resolve_device(device: str) -> torch.device:
    """``auto`` takes a GPU when there is one; ``cuda`` without one is an error, not a silent CPU."""
    name = device.strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise RuntimeError(f"device {device!r} requested but no CUDA GPU is available")
        resolved = torch.device(name)
        if resolved.index is not None and resolved.index >= torch.cuda.device_count():
            raise RuntimeError(f"device {device!r} requested but only {torch.cuda.device_count()} GPU(s) exist")
        return resolved
    raise ValueError(f"unknown device {device!r}: use auto, cpu or cuda")
