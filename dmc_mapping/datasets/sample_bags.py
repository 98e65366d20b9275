"""The sample folder of ``dmc-mapping synth`` (or any folder laid out like it), checked before use.

A demo or an experiment that stops after minutes on a missing traversal wastes the minutes, so
:func:`find_sample` looks at everything up front and names what is missing (:class:`SampleError`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from dmc_mapping.core.sampling import UNDEFINED_CLASS
from dmc_mapping.datasets.bag_io import COMPRESSED_TYPE, BagError, summarize

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


class SampleError(RuntimeError):
    """Sample bags that cannot be used (missing folder or traversal, no ground truth, no scene classes)."""


@dataclass(frozen=True)
class SampleSet:
    """The parts of a ``dmc-mapping synth`` output a map-then-localize run uses."""

    map_bag: Path
    query_bag: Path
    scene_classes: Path
    image_transport: str  # raw | compressed, from the map bag's image topic
    image_topic: str  # the base topic the nodes subscribe to (without /compressed)


def find_sample(bags: Path, map_traversal: str, query_traversal: str) -> SampleSet:
    """Check the sample folder and name what is missing (SampleError)."""
    if not bags.is_dir():
        raise SampleError(
            f"bags folder {bags} does not exist (generate it with `make bags` or `dmc-mapping synth --out {bags}`)"
        )
    if map_traversal == query_traversal:
        raise SampleError(f"the map and query traversals must differ (both are {map_traversal})")
    summaries = {}
    for name in (map_traversal, query_traversal):
        bag = bags / name
        if not bag.is_dir():
            found = sorted(p.name for p in bags.glob("traversal_*")) or ["none"]
            raise SampleError(f"{bags} has no traversal {name} (found: {', '.join(found)})")
        try:
            summaries[name] = summarize(bag)
        except BagError as exc:
            raise SampleError(str(exc)) from None
        if summaries[name].label_topic is None and not (bag / "labels.csv").is_file():
            raise SampleError(f"{bag} has neither /ground_truth/scene nor labels.csv: the demo needs ground truth")
    classes = bags / "scene_classes"
    usable = [d.name for d in sorted(classes.iterdir()) if d.is_dir() and _has_images(d)] if classes.is_dir() else []
    if not usable:
        raise SampleError(f"{classes} holds no class folder with example images (scene_classes/<class>/*.png)")
    if usable == [UNDEFINED_CLASS]:
        raise SampleError(f"{classes} holds only the {UNDEFINED_CLASS} class: scene retrieval needs scene classes")
    summary = summaries[map_traversal]
    image_type = summary.topics[summary.image_topic][0]  # type: ignore[index]
    query_type = summaries[query_traversal].topics[summaries[query_traversal].image_topic][0]  # type: ignore[index]
    if image_type != query_type:
        raise SampleError(f"the traversals carry different image types ({image_type} and {query_type})")
    compressed = image_type == COMPRESSED_TYPE
    topic = str(summary.image_topic)
    base = topic.removesuffix("/compressed") if compressed else topic
    return SampleSet(
        bags / map_traversal, bags / query_traversal, classes, "compressed" if compressed else "raw", base
    )


def _has_images(folder: Path) -> bool:
    return any(p.suffix.lower() in IMAGE_SUFFIXES for p in folder.iterdir() if p.is_file())
