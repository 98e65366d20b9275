"""``dmc-mapping bench [stage]``: one stage benchmark, or (no stage) all of them, the pipeline last.

Every stage prints its own table; run together, their figures are also gathered into one JSON
(``--json``): the pipeline's headline figures at the top level, every stage under its name.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from dmc_mapping.subcommands import run_group

BENCHMARKS = {
    "mapper": ("dmc_mapping.benchmarks.mapper", "per-frame cost of the decision and of the map write"),
    "scenes": ("dmc_mapping.benchmarks.scenes", "embedding and classification cost"),
    "memorability": ("dmc_mapping.benchmarks.memorability", "ResMem, staticity, entropy; shared trunk ratio"),
    "localizer": ("dmc_mapping.benchmarks.localizer", "query latency and memory against map size"),
    "datasets": ("dmc_mapping.benchmarks.datasets", "conversion and replay throughput"),
    "inference": ("dmc_mapping.benchmarks.inference", "torch, OpenVINO, ONNX Runtime (FP32, INT8): speed and accuracy"),
    "pipeline": ("dmc_mapping.benchmarks.end_to_end", "all stages and the four nodes as a whole"),
    "soak": ("dmc_mapping.benchmarks.soak", "a live raw stream into the four nodes for minutes: loss, RSS, latency"),
    "transport": ("dmc_mapping.benchmarks.transport", "best-effort camera frames between processes, per Fast DDS profile"),
    "fleet": ("dmc_mapping.benchmarks.fleet", "N mappers into one PostgreSQL map, localizers following, a SIGKILL, a crash"),
}
#: run only when named: they take minutes
ON_REQUEST = frozenset({"soak", "transport", "fleet"})


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "stage", nargs="?", choices=list(BENCHMARKS),
        help="; ".join(f"{n}: {h}" for n, (_, h) in BENCHMARKS.items())
        + f" (default: all but {', '.join(sorted(ON_REQUEST))}, pipeline last)",
    )
    parser.add_argument("--json", type=Path, help="with no stage: write every stage's figures to this JSON file")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help="options of the chosen stage (see bench STAGE --help)")


def run(args: argparse.Namespace) -> int:
    if args.stage is not None:
        return run_group(args, BENCHMARKS, "stage", "dmc-mapping bench")
    output: Path | None = args.json
    figures: dict[str, object] = {}
    worst = 0
    with tempfile.TemporaryDirectory(prefix="dmc_bench_") as folder:
        for name in (n for n in BENCHMARKS if n not in ON_REQUEST):
            print(f"\n=== bench {name} ===", flush=True)
            stage_json = Path(folder) / f"{name}.json"
            stage_args = argparse.Namespace(stage=name, rest=["--json", str(stage_json)])
            code = run_group(stage_args, BENCHMARKS, "stage", "dmc-mapping bench")
            worst = max(worst, code)
            figures[name] = json.loads(stage_json.read_text()) if stage_json.exists() else {"exit_code": code}
    pipeline = figures.get("pipeline")
    combined = {**(pipeline if isinstance(pipeline, dict) else {}), "stages": figures}
    if output is not None:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(json.dumps(combined, indent=2, default=str) + "\n")
        print(f"\nall figures: {output}")
    return worst

