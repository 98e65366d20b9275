"""``evaluate cache --engine ray``: the score cache of many traversals, scored by the workers of a Ray cluster.

The driver (the process running the command) reads the bags: the odometry (poses, path positions),
the labels and the raw image messages, which it cuts into chunks (:mod:`cache_chunks`) and sends
to the workers, a few at a time per worker so that its memory stays bounded. A worker is a Ray
actor that builds its producers once, from the run's own :class:`CacheSettings` object, the one
the local engine builds from (so the same backbone, head, preprocessing, inference backend and
memorability settings, and the same fingerprint, which the driver checks), then decodes and scores
chunk after chunk. The driver writes each chunk to the chunk folder as it arrives, so a killed run
resumes, and merges them into the cache the local engine would have written.

So the workers need the networks' files (the ``resmem`` package, ``--checkpoint``, ``--head``) and
the ``--scene-classes`` folder at the same paths; the bags, the chunk folder and the cache stay
with the driver. Ray is optional (``pip install 'dmc_mapping[ray]'``).
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dmc_mapping.core.trajectory import stamp_to_ns
from dmc_mapping.evaluation.bag_frames import FramePose, bag_labels, pose_at, posed_frame
from dmc_mapping.evaluation.cache_build import (
    batched,
    scene_distances,
    score_batch,
    settings_header,
    thumbnail_size,
    traversal_inputs,
)
from dmc_mapping.evaluation.cache_chunks import (
    CHUNK_VERSION,
    IMAGE_INDEX,
    ChunkResult,
    ChunkSpec,
    ChunkStore,
    TraversalPlan,
    aligned_chunk_frames,
    bag_identity,
    merge_chunks,
    plan_chunks,
)
from dmc_mapping.evaluation.cache_format import CacheError, ScoreCache, folder_digest
from dmc_mapping.evaluation.cache_producers import CacheSettings, NetworkProducers

RAY_REQUIREMENT = "ray==2.61.0"
#: chunks queued per worker: one running, one waiting, so a worker never idles on a round trip
IN_FLIGHT_PER_WORKER = 2


def require_ray() -> Any:
    """The ``ray`` module, or a CacheError that says how to install it."""
    try:
        import ray
    except ImportError:
        raise CacheError(f"--engine ray needs Ray, an optional dependency: pip install 'dmc_mapping[ray]' "
                         f"({RAY_REQUIREMENT}, the same version as the cluster's)") from None
    return ray


@dataclass(frozen=True)
class RayOptions:
    """Where and how wide the run goes; none of it changes a score."""

    address: str = ""  # "": a Ray instance on this machine's cores, started and stopped by the run
    workers: int = 0  # 0: as many as the cluster's free CPUs (and GPUs) fit
    num_gpus_per_worker: float = 0.0  # fractions share a GPU between workers
    chunk_frames: int = 64  # images per chunk (rounded up to whole batches)
    chunks_dir: Path | None = None  # default: beside the cache, <out>.chunks
    #: seconds the workers get to be placed and to build their networks; the run goes on with those
    #: ready by then, and fails with the reason when none is
    placement_timeout_s: float = 600.0

    def validate(self) -> None:
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0 (0: as many as fit), got {self.workers}")
        if not (math.isfinite(self.num_gpus_per_worker) and self.num_gpus_per_worker >= 0):
            raise ValueError(f"num_gpus_per_worker must be >= 0, got {self.num_gpus_per_worker}")
        if self.chunk_frames < 1:
            raise ValueError(f"chunk_frames must be >= 1, got {self.chunk_frames}")
        if not self.placement_timeout_s > 0:
            raise ValueError(f"placement_timeout_s must be > 0, got {self.placement_timeout_s}")


def chunks_folder(out: Path, options: RayOptions) -> Path:
    return options.chunks_dir if options.chunks_dir is not None else out.with_name(out.name + ".chunks")


@dataclass
class RayRunStats:
    """What a run did, and where its time went (the bench's figures)."""

    workers: int = 0
    chunks: int = 0
    resumed: int = 0  # found finished in the chunk folder
    computed: int = 0
    startup_s: float = 0.0  # from asking for the workers to every worker's networks built
    scoring_s: float = 0.0  # from the first chunk sent to the last one back
    worker_s: float = 0.0  # the workers' own time on their chunks, summed

    @property
    def overhead_per_chunk_s(self) -> float:
        """Worker time not spent scoring, per computed chunk: reading, sending, scheduling, waiting."""
        return (self.scoring_s * self.workers - self.worker_s) / self.computed if self.computed else 0.0


@dataclass(frozen=True)
class RawFrame:
    """An image message as the bag holds it, with the pose the driver interpolated for it."""

    index: int  # among the bag's images
    msgtype: str
    raw: bytes  # serialised CDR
    pose: FramePose


class ChunkScorer:
    """The work of one Ray actor: the producers built once, then chunk after chunk.

    A failure to build them (a checkpoint missing on this node) is kept and raised by
    :meth:`identity`, so the driver gets the cause itself rather than a dead actor.
    """

    def __init__(self, settings: CacheSettings, scene_classes: str | None) -> None:
        self._failure = ""
        try:
            self.producers = NetworkProducers(settings)
            folder = Path(scene_classes) if scene_classes else None
            self.classes, self.classifier = scene_distances(self.producers, folder)
            self._identity = {"fingerprint": self.producers.fingerprint(folder), "classes": list(self.classes),
                              "descriptor_metrics": self.producers.descriptor_metrics(),
                              "notes": list(self.producers.notes)}
        except Exception as exc:  # any failure: reported whole to the driver by identity()
            self._failure = f"{type(exc).__name__}: {exc}"

    def identity(self) -> dict[str, Any]:
        """Fingerprint, classes, descriptor metrics and notes of this worker's producers."""
        if self._failure:
            raise CacheError(self._failure)
        return self._identity

    def score(self, spec: ChunkSpec, frames: Sequence[RawFrame], thumb_size: tuple[int, int]) -> ChunkResult:
        from dmc_mapping.datasets.bag_io import BagError, typestore

        started = time.perf_counter()
        skipped: Counter[str] = Counter()
        kept = []
        for raw in frames:
            try:
                msg = typestore().deserialize_cdr(raw.raw, raw.msgtype)
            except Exception as exc:  # rosbags raises several types for corrupt CDR
                raise BagError(f"bag {spec.bag.split('|')[0]}: image {raw.index} is corrupt: {exc}") from None
            frame = posed_frame(raw.index, msg, raw.pose, skipped)
            if frame is not None:
                kept.append(frame)
        parts = [score_batch(self.producers, self.classifier, self.classes, batch, thumb_size)
                 for batch in batched(kept, self.producers.settings.batch_size)]
        rows = {name: np.concatenate([part[name] for part in parts]) for name in parts[0]} if parts else {}
        rows[IMAGE_INDEX] = np.asarray([frame.index for frame in kept], np.int64)
        return ChunkResult(spec, rows, dict(skipped), self._identity, time.perf_counter() - started)


def build_cache_on_ray(
    bags: Sequence[Path],
    settings: CacheSettings,
    out: Path,
    scene_classes: Path | None = None,
    labels: Sequence[Path | None] | None = None,
    names: Sequence[str] | None = None,
    options: RayOptions = RayOptions(),
    existing: ScoreCache | None = None,
    progress: bool = True,
) -> tuple[ScoreCache, RayRunStats]:
    """The cache of ``bags`` as :func:`~dmc_mapping.evaluation.cache_build.build_cache` makes it, scored on Ray.

    Finished chunks stay in :func:`chunks_folder` (the caller removes it once the cache is saved).
    ``existing`` (``--append``) is checked against the workers' fingerprint before any chunk is scored.
    """
    ray = require_ray()
    settings.validate()
    options.validate()
    labels, names = traversal_inputs(bags, labels, names)
    chunk_frames = aligned_chunk_frames(options.chunk_frames, settings.batch_size)
    plans, trajectories = [], []
    for index, (bag, labels_csv, name) in enumerate(zip(bags, labels, names, strict=True)):
        plan, trajectory = _plan_traversal(index, Path(bag), labels_csv, name, chunk_frames, settings)
        plans.append(plan)
        trajectories.append(trajectory)
    thumb_size = _thumbnail_size(Path(bags[0]), plans[0], trajectories[0], settings)
    store = ChunkStore(chunks_folder(out, options), _run_key(settings, scene_classes, chunk_frames))
    specs = [spec for plan in plans for spec in plan.chunks]
    results = {spec: result for spec in specs if (result := store.load(spec)) is not None}
    stats = RayRunStats(chunks=len(specs), resumed=len(results))
    todo = {spec for spec in specs if spec not in results}
    if todo:
        started_here = connect(ray, options.address)
        actors: list[Any] = []
        try:
            _start_workers(ray, actors, settings, scene_classes, options, existing, stats, private=started_here)
            frames = (chunk for bag, plan, trajectory in zip(bags, plans, trajectories, strict=True)
                      for chunk in _raw_chunks(Path(bag), plan, trajectory, todo))
            _score_chunks(ray, actors, frames, thumb_size, store, results, stats, progress)
        finally:
            for actor in actors:
                ray.kill(actor)
            if started_here:
                ray.shutdown()
    cache = merge_chunks(plans, results, settings_header(settings, [], scene_classes), thumb_size)
    return cache, stats


def _plan_traversal(index: int, bag: Path, labels_csv: Path | None, name: str, chunk_frames: int,
                    settings: CacheSettings) -> tuple[TraversalPlan, Any]:
    from dmc_mapping.datasets import bag_io

    summary = bag_io.summarize(bag)
    skipped: Counter[str] = Counter()
    trajectory = bag_io.bag_trajectory(bag, settings.max_jump_m, skipped)
    label_of, labels_source = bag_labels(bag, labels_csv)
    chunks = plan_chunks(index, name, bag_identity(bag), summary.topics[summary.image_topic][1], chunk_frames)
    return TraversalPlan(name, str(bag), chunks, skipped, label_of, labels_source), trajectory


def _thumbnail_size(bag: Path, plan: TraversalPlan, trajectory: Any, settings: CacheSettings) -> tuple[int, int]:
    """The thumbnails' size, from the first usable frame of the first bag (as the local run takes it)."""
    from dmc_mapping.datasets import bag_io

    skipped = Counter(plan.odometry_skipped)
    summary = bag_io.summarize(bag)
    for index, (_, _, msg) in enumerate(bag_io.iter_messages(bag, (summary.image_topic,))):
        frame = posed_frame(index, msg, pose_at(trajectory, stamp_to_ns(msg.header.stamp)), skipped)
        if frame is not None:
            return thumbnail_size(frame.image.shape, settings.thumbnail_height)
    raise CacheError(f"bag {bag} gave no usable frame (skipped: {dict(skipped) or 'none'})")


def _run_key(settings: CacheSettings, scene_classes: Path | None, chunk_frames: int) -> dict[str, Any]:
    """What the chunks of a folder must share: every setting that changes a score or the cut."""
    header = settings_header(settings, [], scene_classes)
    return {"version": CHUNK_VERSION, "chunk_frames": chunk_frames,
            "settings": {k: v for k, v in header.items() if k not in ("device", "threads", "notes")},
            "reference_classes": folder_digest(scene_classes) if scene_classes else "none"}


def _raw_chunks(bag: Path, plan: TraversalPlan, trajectory: Any,
                todo: set[ChunkSpec]) -> Iterator[tuple[ChunkSpec, list[RawFrame]]]:
    """The raw frames of the chunks still to score, chunk by chunk, in bag order."""
    from dmc_mapping.datasets import bag_io

    reader = bag_io.open_reader(bag)
    try:
        connections = [c for c in reader.connections if c.topic == bag_io.summarize(bag).image_topic]
        chunks = iter(plan.chunks)
        spec = next(chunks, None)
        frames: list[RawFrame] = []
        try:
            for index, (connection, _, raw) in enumerate(reader.messages(connections=connections)):
                if spec is None or index >= spec.stop:
                    raise bag_io.BagError(f"bag {bag} holds more images than its metadata counts")
                if spec in todo:
                    stamp = bag_io.raw_header_stamp(raw)
                    frames.append(RawFrame(index, connection.msgtype, bytes(raw), pose_at(trajectory, stamp)))
                if index == spec.stop - 1:
                    if spec in todo:
                        yield spec, frames
                    frames, spec = [], next(chunks, None)
        except bag_io.BagError:
            raise
        except Exception as exc:  # rosbags raises several types for a corrupt or truncated file
            raise bag_io.BagError(f"bag {bag} is corrupt or truncated: {exc}") from None
        if spec is not None:
            raise bag_io.BagError(f"bag {bag} holds fewer images than its metadata counts (truncated?)")
    finally:
        reader.close()


def connect(ray: Any, address: str) -> bool:
    """Join the cluster at ``address`` (or start a private instance here); True when this call did,
    so the run also ends it. A process already connected (a notebook, a test) keeps its connection."""
    if ray.is_initialized():
        return False
    if address:
        ray.init(address=address, logging_level="warning")
    else:
        ray.init(num_cpus=os.cpu_count(), include_dashboard=False, _node_ip_address="127.0.0.1",
                 logging_level="warning")
    return True


def _start_workers(ray: Any, actors: list[Any], settings: CacheSettings, scene_classes: Path | None,
                   options: RayOptions, existing: ScoreCache | None, stats: RayRunStats, private: bool) -> None:
    """Fill ``actors`` (the caller ends them) with workers whose networks are built; CacheError if
    one cannot build them, if they disagree, if none is ready within ``placement_timeout_s``, or if
    they would not make the cache ``existing`` is.

    Never waits forever for workers the cluster cannot place: on the private instance of this run
    (no autoscaler can add a node) the workers are reduced to what its resources fit; on a cluster
    given by ``--address`` the run waits ``placement_timeout_s`` and goes on with the workers ready.
    """
    cpus = max(1, settings.threads)
    gpus = options.num_gpus_per_worker
    # the cluster's whole resources, not the free ones: busy ones free up, absent ones never do
    total = ray.cluster_resources()
    fit = int(total.get("CPU", 0) // cpus)
    if gpus > 0:
        fit = min(fit, int(total.get("GPU", 0) // gpus))
    each = f"{cpus} CPU(s){f', {gpus:g} GPU(s)' if gpus else ''} each"
    wanted = options.workers or fit
    if wanted == 0:
        raise CacheError(f"the Ray cluster has no room for a worker of {cpus} CPUs"
                         f"{f' and {gpus:g} GPUs' if gpus else ''} (it has {_resources(total)}); "
                         "lower --threads or --num-gpus-per-worker, or add nodes")
    if wanted > fit:
        if private:
            print(f"evaluate cache: {wanted} workers asked, this machine's resources ({_resources(total)}) fit {fit} "
                  f"of {each}: starting {fit}", file=sys.stderr)
            wanted = fit
        else:
            print(f"evaluate cache: {wanted} workers asked, the cluster's resources ({_resources(total)}) fit {fit} "
                  f"of {each}: the others are waited for {options.placement_timeout_s:g} s (an autoscaler may add "
                  "nodes), then the run goes on without them", file=sys.stderr)
    print(f"starting {wanted} Ray worker(s) ({each}) ...", file=sys.stderr, flush=True)
    started = time.perf_counter()
    actor_class = ray.remote(ChunkScorer).options(num_cpus=cpus, num_gpus=gpus)
    folder = str(scene_classes) if scene_classes else None
    actors += [actor_class.remote(settings, folder) for _ in range(wanted)]
    pending = {actor.identity.remote(): actor for actor in actors}
    ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=options.placement_timeout_s)
    try:
        identities = ray.get(ready)
    except ray.exceptions.RayError as exc:
        raise CacheError(f"a Ray worker could not build its networks: {_cause(exc)}") from None
    if len(ready) < len(pending):
        late = [actor for reference, actor in pending.items() if reference not in ready]
        for actor in late:  # never placed, or still building its networks: ended, not waited for
            ray.kill(actor)
            actors.remove(actor)
        if not ready:
            raise CacheError(f"no Ray worker ({each}) was ready within {options.placement_timeout_s:g} s: the cluster "
                             f"({_resources(total)}) could not place one, or its networks took longer to build; "
                             "lower --threads, or give the cluster more resources")
        print(f"evaluate cache: {len(late)} of {wanted} workers were not ready within "
              f"{options.placement_timeout_s:g} s: going on with {len(ready)}", file=sys.stderr)
    stats.startup_s = time.perf_counter() - started
    stats.workers = len(actors)
    if any(identity != identities[0] for identity in identities):
        raise CacheError("the Ray workers built different producers (nodes with other packages or files?): "
                         + "; ".join(sorted({str(identity['fingerprint']) for identity in identities})))
    if existing is not None:
        existing.check_fingerprint(identities[0]["fingerprint"])


def _score_chunks(ray: Any, actors: Sequence[Any], chunks: Iterator[tuple[ChunkSpec, list[RawFrame]]],
                  thumb_size: tuple[int, int], store: ChunkStore, results: dict[ChunkSpec, ChunkResult],
                  stats: RayRunStats, progress: bool) -> None:
    """Keep every worker busy until the chunks run out; each result is stored as it arrives."""
    from tqdm import tqdm

    in_flight: dict[Any, tuple[ChunkSpec, int]] = {}
    queued = [0] * len(actors)
    started = time.perf_counter()
    with tqdm(total=stats.chunks, initial=stats.resumed, desc=f"cache on ray ({len(actors)} workers)",
              unit="chunk", disable=not progress) as bar:
        for spec, frames in chunks:
            while len(in_flight) >= IN_FLIGHT_PER_WORKER * len(actors):
                _collect(ray, in_flight, queued, store, results, stats, bar)
            worker = queued.index(min(queued))
            in_flight[actors[worker].score.remote(spec, frames, thumb_size)] = (spec, worker)
            queued[worker] += 1
        while in_flight:
            _collect(ray, in_flight, queued, store, results, stats, bar)
    stats.scoring_s = time.perf_counter() - started


def _collect(ray: Any, in_flight: dict[Any, tuple[ChunkSpec, int]], queued: list[int], store: ChunkStore,
             results: dict[ChunkSpec, ChunkResult], stats: RayRunStats, bar: Any) -> None:
    """Wait for one chunk, store it; a worker's failure becomes one CacheError naming the chunk."""
    (done,), _ = ray.wait(list(in_flight), num_returns=1)
    spec, worker = in_flight.pop(done)
    queued[worker] -= 1
    try:
        result = ray.get(done)
    except ray.exceptions.RayError as exc:
        raise CacheError(f"{spec.label} failed on a Ray worker: {_cause(exc)}") from None
    # own the arrays: views into Ray's object store would keep every chunk pinned there
    result.rows = {name: np.array(values) for name, values in result.rows.items()}
    store.save(result)
    results[spec] = result
    stats.computed += 1
    stats.worker_s += result.seconds
    bar.update(1)


def _cause(exc: Exception) -> str:
    """The worker's own exception as one line (Ray wraps it with the remote traceback)."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, Exception):
        return f"{type(cause).__name__}: {cause}" if not isinstance(cause, CacheError) else str(cause)
    lines = [line for line in str(exc).splitlines() if line.strip()]
    return lines[-1] if lines else type(exc).__name__


def _resources(resources: dict[str, float]) -> str:
    return ", ".join(f"{name} {value:g}" for name, value in sorted(resources.items()) if name in ("CPU", "GPU")) or "none"
