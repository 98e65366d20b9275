"""Lazily resolved command groups (``dmc-mapping evaluate …``, ``dmc-mapping bench …``).

A group is a table name -> (module, help); each module exposes ``add_arguments(parser)`` and
``run(args) -> int``, exactly like a top-level command, and is imported only when chosen.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Mapping

Table = Mapping[str, tuple[str, str]]


def add_group_arguments(parser: argparse.ArgumentParser, table: Table, dest: str) -> None:
    """Declare one sub-parser per entry; each entry's own options are added only when it is chosen."""
    names = list(table)
    parser.add_argument(dest, choices=names, help=", ".join(f"{n}: {h}" for n, (_, h) in table.items()))
    parser.add_argument("rest", nargs=argparse.REMAINDER, help="options of the chosen entry")


def run_group(args: argparse.Namespace, table: Table, dest: str, prog: str) -> int:
    name = getattr(args, dest)
    module_name, help_ = table[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"{prog} {name}", description=help_)
    module.add_arguments(parser)
    return int(module.run(parser.parse_args(args.rest)) or 0)
