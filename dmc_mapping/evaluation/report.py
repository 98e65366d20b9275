"""``dmc-mapping report OUT_DIR``: one self-contained HTML page of the experiments, with PNG plots.

The page holds the inclusion curves of the mapping experiment (paper Figs. 7/8), the localization
tables coloured like the paper's Tables IV/V (green = better than the distance map, red = worse),
a trajectory plot with keyframes coloured by reason and by scene class, a strip of keyframe
thumbnails per class, the confusion matrix of scene retrieval and every setting that produced it.

Inputs: a score cache (``--cache``), or bags (``--bags DIR`` with ``DIR/traversal_*`` and
``DIR/scene_classes``) from which the cache is built first (``OUT_DIR/cache.npz``, reused on the
next run when its fingerprint still matches). ``--map MAP`` draws the trajectory and thumbnails
from a map store built by the mapper; without it they come from the DMC map of the experiment.
No external asset: the page references only the PNGs written beside it.
"""

from __future__ import annotations

import argparse
import datetime
import html
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dmc_mapping.core.localization import Prior, SearchParams
from dmc_mapping.core.sampling import Strategy
from dmc_mapping.core.scene_retrieval import SceneClassesError
from dmc_mapping.core.visual_map import MapStoreError, open_map
from dmc_mapping.datasets.bag_io import BagError
from dmc_mapping.evaluation import plots
from dmc_mapping.evaluation.cache import CacheError, CacheSettings, NetworkProducers, ScoreCache, build_cache
from dmc_mapping.evaluation.localization_sweep import LocalizationSweep, SweepSettings
from dmc_mapping.evaluation.localization_sweep import format_table as sweep_table
from dmc_mapping.evaluation.mapping import MappingExperiment, MappingSettings
from dmc_mapping.evaluation.metrics import confusion_matrix, format_number
from dmc_mapping.models.backbone_spec import CheckpointError
from dmc_mapping.models.model_options import ModelOption, ModelSettings, add_model_arguments

THUMBNAILS_PER_CLASS = 8
STYLE = """
body { font-family: sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.92em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th { background: #f0f0f0; } td.text, th.text { text-align: left; }
img { max-width: 100%; border: 1px solid #ddd; } .note { color: #555; font-size: 0.9em; }
"""


@dataclass
class MapView:
    """The keyframes drawn in the trajectory plot and the thumbnail strips."""

    source: str
    positions: np.ndarray  # [K, 3]
    reasons: list[str]
    scene_classes: list[str]
    images: list[np.ndarray]
    settings: dict[str, Any] = field(default_factory=dict)


@dataclass
class ReportSettings:
    map_traversal: str | None = None
    query_traversals: list[str] | None = None  # None: every other traversal
    example_share: float = 0.6  # share of the DMC map drawn when no map store is given
    mapping: MappingSettings | None = None
    sweep: SweepSettings | None = None


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]], styles: Sequence[Sequence[str]] | None = None,
           text_columns: int = 1) -> str:
    """An HTML table; every cell gets text (empty cells become ``n/a``), the first columns left-aligned."""
    def cell(tag: str, value: Any, column: int, style: str = "") -> str:
        text = html.escape(str(value)) if value not in (None, "") else "n/a"
        klass = ' class="text"' if column < text_columns else ""
        attr = f' style="{style}"' if style else ""
        return f"<{tag}{klass}{attr}>{text}</{tag}>"

    lines = ["<table>", "<tr>" + "".join(cell("th", h, i) for i, h in enumerate(header)) + "</tr>"]
    for r, row in enumerate(rows):
        row_styles = styles[r] if styles else [""] * len(row)
        lines.append("<tr>" + "".join(cell("td", v, i, s) for i, (v, s) in enumerate(zip(row, row_styles, strict=True)))
                     + "</tr>")
    lines.append("</table>")
    return "\n".join(lines)


def change_style(value: float) -> str:
    """Cell colour of a % change: green above zero, red below, stronger with the size (full at 50 %)."""
    if not math.isfinite(value):
        return "background: #eeeeee"
    strength = min(abs(value) / 50.0, 1.0)
    light = round(235 - 110 * strength)
    return f"background: rgb({light}, 235, {light})" if value > 0 else f"background: rgb(235, {light}, {light})" \
        if value < 0 else ""


def _settings_rows(prefix: str, values: dict[str, Any]) -> list[list[str]]:
    rows = []
    for key, value in values.items():
        if isinstance(value, dict):
            rows += _settings_rows(f"{prefix}{key}.", value)
        else:
            rows.append([f"{prefix}{key}", json.dumps(value) if isinstance(value, list) else str(value)])
    return rows


def map_view_from_store(path: Path) -> MapView:
    with open_map(path, "read") as visual_map:
        keyframes = list(visual_map.iter_keyframes(with_images=True))
        metadata = visual_map.metadata()
    if not keyframes:
        raise ValueError(f"map {path} holds no keyframe")
    return MapView(str(path), np.asarray([kf.position for kf in keyframes], dtype=float),
                   [kf.reason for kf in keyframes], [kf.scene_class for kf in keyframes],
                   [kf.image for kf in keyframes], {k: v for k, v in metadata.items() if not isinstance(v, (dict, list))})


def map_view_from_experiment(experiment: MappingExperiment, share: float) -> MapView:
    """The DMC map of seed 0 at ``share``: what the mapper would keep with the reported thresholds."""
    selection = experiment.select(Strategy.DMC, share, 0)
    rows = np.flatnonzero(selection.accepted)
    inputs = experiment.inputs(0)
    frames = experiment.frames
    params = selection.params
    settings = {"strategy": "dmc", "share": share, "threshold_s": params.threshold_s, "threshold_mem": params.threshold_mem,
                "b_mem": params.b_mem, "dist_min": params.dist_min, "dist_max": params.dist_max,
                "keyframes": int(rows.size)}
    return MapView(f"DMC map of {frames.name} at {share:.0%} share (seed 0)", frames.position[rows],
                   [str(r) for r in selection.reasons[rows]], [str(c) for c in inputs.scene_class[rows]],
                   list(frames.thumbnails[rows]), settings)


def scene_confusion(cache: ScoreCache, experiment: MappingExperiment) -> tuple[np.ndarray, list[str], str]:
    """Confusion of scene retrieval: the cache's reference classes on every labelled frame, or (a
    cache without classes) the classes drawn from the map traversal for seed 0, on its other frames."""
    if cache.classes:
        truth, predicted = [], []
        for name in cache.traversal_names:
            frames = cache.traversal(name)
            labelled = frames.labels != ""
            best = np.argmin(frames.scene_distances, axis=1)
            truth += frames.labels[labelled].tolist()
            predicted += [cache.classes[i] for i in best[labelled]]
        classes = list(cache.classes)
        source = f"reference classes {cache.settings.get('scene_classes', '')}, every labelled frame of the cache"
    else:
        inputs = experiment.inputs(0)
        pool = inputs.pool & (experiment.frames.labels != "")
        truth = experiment.frames.labels[pool].tolist()
        predicted = inputs.scene_class[pool].tolist()
        classes = sorted(set(truth) | set(predicted))
        source = f"references drawn from {experiment.frames.name} (seed 0), its remaining frames"
    return confusion_matrix(truth, predicted, classes), classes, source


def build_report(out_dir: Path, cache: ScoreCache, settings: ReportSettings, map_path: Path | None = None,
                 progress: bool = True, arguments: dict[str, Any] | None = None) -> Path:
    """Run the experiments on ``cache`` and write ``out_dir/index.html`` with its PNGs; returns the page."""
    out_dir.mkdir(parents=True, exist_ok=True)
    mapping_settings = settings.mapping or MappingSettings()
    map_name = settings.map_traversal or cache.traversal_names[0]
    experiment = MappingExperiment(cache.traversal(map_name), cache.classes, mapping_settings)
    mapping = experiment.run(progress=progress)
    (out_dir / "mapping.json").write_text(json.dumps(mapping, indent=2))
    queries = settings.query_traversals
    if queries is None:
        queries = [n for n in cache.traversal_names if n != map_name]
    sweep = None
    if queries and cache.descriptor_metrics:
        sweep = LocalizationSweep(cache, map_name, queries, mapping_settings, settings.sweep or SweepSettings()).run(
            progress=progress)
        (out_dir / "localization_sweep.json").write_text(json.dumps(sweep, indent=2))

    sections = [f"<h1>dmc_mapping experiments: {html.escape(map_name)}</h1>",
                f'<p class="note">generated {datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")} '
                f"from {html.escape(cache.source)}</p>"]

    # -- mapping ----------------------------------------------------------------------------
    plots.inclusion_curves(mapping, out_dir / "inclusion.png", f"scene-class inclusion, {map_name}")
    strategies = [s.value for s in Strategy if s.value in mapping]
    rows = []
    for i, row in enumerate(mapping[strategies[0]]):
        cells = [f"{row['share']:.0%}"]
        for strategy in strategies:
            r = mapping[strategy][i]
            cells.append(f"{format_number(r['inclusion_mean'])} ± {format_number(r['inclusion_std'])}")
        rows.append(cells)
    m = mapping["settings"]
    sections += [
        "<h2>Mapping experiment: scene-class inclusion (paper Figs. 7/8)</h2>",
        f"<p>Map size fixed to {m['map_fraction']:.0%} of the frames of {html.escape(map_name)} "
        f"({m['frames']} frames, {m['scene_frames']} of them in a scene class); each strategy sources a share of "
        f"the map and distance-interval mapping fills the rest. References: {html.escape(m['references'])}; "
        f"{m['seeds']} seeds (mean ± std).</p>",
        '<img src="inclusion.png" alt="inclusion curves">',
        _table(["share", *strategies], rows),
    ]
    threshold_rows = [[f"{r['share']:.0%}", format_number(r["threshold_s"], 3), format_number(r["threshold_mem"], 3),
                       format_number(r["dist_max"], 2), format_number(r["achieved_share_mean"] * 100.0)]
                      for r in mapping["dmc"]]
    sections += ["<p>DMC settings found by the search over the cached scores (means over seeds; run the mapper with "
                 "them to reproduce the maps):</p>",
                 _table(["share", "threshold_s", "threshold_mem", "dist_max (m)", "achieved share (%)"], threshold_rows)]

    # -- localization -----------------------------------------------------------------------
    sections.append("<h2>Localization: % change in R@1 against the distance map of the same size (Tables IV/V)</h2>")
    if sweep is None:
        sections.append('<p class="note">Needs a second traversal and a localization descriptor in the cache.</p>')
    else:
        s = sweep["settings"]
        sections.append(f"<p>Map {html.escape(map_name)}, queries {html.escape(', '.join(s['query_traversals']))}; "
                        f"windowed search ({s['window']:g} {html.escape(s['window_unit'])}), correct within "
                        f"{s['tolerance_m']:g} m. Green: better than the distance map, red: worse.</p>")
        for descriptor, by_strategy in sweep["results"].items():
            rows, styles = [], []
            for strategy, entries in by_strategy.items():
                for r in entries:
                    rows.append([strategy, f"{r['share']:.0%}", format_number(r["change_scene"], signed=True),
                                 format_number(r["change_undefined"], signed=True),
                                 f"{format_number(r['recall_scene'])} / {format_number(r['distance_recall_scene'])}",
                                 f"{format_number(r['recall_undefined'])} / {format_number(r['distance_recall_undefined'])}",
                                 format_number(r["map_size"], 0)])
                    styles.append(["", "", change_style(r["change_scene"]), change_style(r["change_undefined"]), "", "", ""])
            sections += [f"<h3>{html.escape(descriptor)} ({html.escape(s['descriptors'][descriptor])})</h3>",
                         _table(["strategy", "share", "scene Δ%", "undefined Δ%", "R@1 scene (map / distance)",
                                 "R@1 undefined (map / distance)", "keyframes"], rows, styles, text_columns=1)]
        sections.append(f"<pre>{html.escape(sweep_table(sweep))}</pre>")

    # -- the map ----------------------------------------------------------------------------
    view = map_view_from_store(map_path) if map_path else map_view_from_experiment(experiment, settings.example_share)
    frames = experiment.frames
    class_names = sorted(set(cache.classes) | set(view.scene_classes) - {""})
    plots.trajectory(frames.position, view.positions, view.reasons, view.scene_classes, class_names,
                     out_dir / "trajectory.png", view.source)
    sections += ["<h2>Map: trajectory and keyframes</h2>", f"<p>{html.escape(view.source)}: {len(view.reasons)} keyframes"
                 "; the route of the map traversal in grey.</p>", '<img src="trajectory.png" alt="trajectory">']
    counts = [[reason, str(view.reasons.count(reason))] for reason in sorted(set(view.reasons))]
    sections.append(_table(["reason", "keyframes"], counts))
    strip_rows = []
    for name in sorted(set(view.scene_classes), key=lambda c: (c == "undefined", c)):
        images = [img for img, c in zip(view.images, view.scene_classes, strict=True) if c == name]
        if not images:
            continue
        step = max(1, len(images) // THUMBNAILS_PER_CLASS)
        file_name = f"thumbnails_{len(strip_rows)}.png"
        plots.thumbnail_strip(images[::step][:THUMBNAILS_PER_CLASS], out_dir / file_name)
        strip_rows.append(f"<h3>{html.escape(name or 'unclassified')} ({len(images)} keyframes)</h3>"
                          f'<img src="{file_name}" alt="{html.escape(name)} keyframes">')
    sections += ["<h2>Keyframe thumbnails per scene class</h2>", *strip_rows]

    # -- scene retrieval --------------------------------------------------------------------
    matrix, classes, source = scene_confusion(cache, experiment)
    plots.confusion(matrix, classes, out_dir / "confusion.png", "scene retrieval")
    total = int(matrix.sum())
    accuracy = 100.0 * np.trace(matrix) / total if total else math.nan
    sections += ["<h2>Scene retrieval: confusion matrix</h2>",
                 f"<p>{html.escape(source)}: {total} frames, accuracy {format_number(accuracy)} %.</p>",
                 '<img src="confusion.png" alt="confusion matrix">',
                 _table(["true \\ predicted", *classes], [[c, *map(str, matrix[i])] for i, c in enumerate(classes)])]

    # -- settings ---------------------------------------------------------------------------
    rows = _settings_rows("report.", {k: str(v) for k, v in (arguments or {}).items() if v not in (None, False)})
    rows += _settings_rows("fingerprint.", cache.fingerprint)
    rows += _settings_rows("cache.", {k: v for k, v in cache.settings.items() if v not in ("", [], None)})
    rows += _settings_rows("mapping.", mapping["settings"])
    if sweep is not None:
        rows += _settings_rows("localization.", {k: v for k, v in sweep["settings"].items() if k != "mapping"})
    rows += _settings_rows("map.", view.settings)
    for name in cache.traversal_names:
        info = cache.traversal_info(name)
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(info["skipped"].items())) or "none"
        rows.append([f"traversal.{name}", f"{info['frames']} frames from {info['source']}; labels "
                     f"{info['labels_source'] or 'none'}; skipped {skipped}"])
    sections += ["<h2>Settings</h2>", _table(["setting", "value"], rows, text_columns=2)]

    page = out_dir / "index.html"
    page.write_text("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>dmc_mapping report</title>"
                    f"<style>{STYLE}</style></head><body>\n" + "\n".join(sections) + "\n</body></html>\n")
    return page


def cache_for_bags(bags_dir: Path, out_dir: Path, model: ModelSettings = ModelSettings(),  # noqa: B008
                   resmem: bool = True) -> ScoreCache:
    """``out_dir/cache.npz`` for the traversals of ``bags_dir``: reused when made with the same
    settings and bags, otherwise (re)built with the networks (``model``; ResMem unless ``resmem`` is off)."""
    bags = sorted(p for p in bags_dir.glob("traversal_*") if p.is_dir())
    if not bags:
        raise ValueError(f"{bags_dir} has no traversal_* bags (make them with: dmc-mapping synth --out {bags_dir})")
    classes = bags_dir / "scene_classes"
    producers = NetworkProducers(CacheSettings(**asdict(model), resmem=resmem))
    path = out_dir / "cache.npz"
    if path.is_file():
        cache = ScoreCache.load(path)
        same_bags = [t["source"] for t in cache.header["traversals"]] == [str(b) for b in bags]
        if same_bags and cache.fingerprint == producers.fingerprint(classes if classes.is_dir() else None):
            print(f"report: reusing {path}")
            return cache
    cache = build_cache(bags, producers, classes if classes.is_dir() else None)
    cache.save(path)
    return cache


def add_arguments(parser: argparse.ArgumentParser) -> None:
    m = MappingSettings()
    parser.add_argument("out_dir", type=Path, help="folder for index.html and its PNGs")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--cache", type=Path, help="score cache (dmc-mapping evaluate cache)")
    source.add_argument("--bags", type=Path, help="folder with traversal_* bags and scene_classes/ (cache built first)")
    parser.add_argument("--map", type=Path, help="map store to draw (default: the experiment's DMC map)")
    parser.add_argument("--map-traversal", help="traversal the maps are built from (default: the first)")
    parser.add_argument("--query-traversals", help="comma list (default: every other traversal)")
    parser.add_argument("--map-fraction", type=float, default=m.map_fraction)
    parser.add_argument("--seeds", type=int, default=m.seeds)
    parser.add_argument("--references", choices=("traversal", "classes"), default=m.references)
    parser.add_argument("--example-share", type=float, default=0.6, help="share of the DMC map drawn without --map")
    parser.add_argument("--tolerance-m", type=float, default=10.0, help="correct-match radius for localization")
    parser.add_argument("--window", type=float, default=100.0, help="localization search window (keyframes)")
    parser.add_argument("--no-progress", action="store_true")
    networks = parser.add_argument_group("with --bags: the networks that score the cache")
    add_model_arguments(networks, ModelOption.ALL)
    networks.add_argument("--no-resmem", action="store_true", help="leave ResMem out")


def run(args: argparse.Namespace) -> int:
    try:
        cache = (ScoreCache.load(args.cache) if args.cache
                 else cache_for_bags(args.bags, args.out_dir, ModelSettings.from_args(args), not args.no_resmem))
        queries = [q.strip() for q in args.query_traversals.split(",") if q.strip()] if args.query_traversals else None
        settings = ReportSettings(
            map_traversal=args.map_traversal, query_traversals=queries, example_share=args.example_share,
            mapping=MappingSettings(map_fraction=args.map_fraction, seeds=args.seeds, references=args.references),
            sweep=SweepSettings(tolerance_m=args.tolerance_m, search=SearchParams(prior=Prior.KNOWN, window=args.window)),
        )
        page = build_report(args.out_dir, cache, settings, args.map, progress=not args.no_progress,
                            arguments=vars(args))
    except (CacheError, BagError, SceneClassesError, CheckpointError, MapStoreError, ValueError, RuntimeError) as exc:
        print(f"report: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {page}")
    return 0
