"""Scene label csv files beside a traversal: ``frame,class`` or ``stamp_ns,class``.

The key column's header says which form a file uses. Rows that cannot be read (wrong number of
fields, a non-integer key, an empty class, a repeated key) are skipped and counted by reason, so a
hand-edited file with one typo still loads, and the caller can report what was dropped.
"""

from __future__ import annotations

import csv
import io
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

KEY_COLUMNS = ("frame", "stamp_ns")


class LabelError(ValueError):
    """A label file that cannot be used at all (missing, no usable header)."""


@dataclass
class Labels:
    """Class label per frame index or per image stamp, with the rows skipped while reading."""

    key: str                                   # "frame" or "stamp_ns"
    by_key: dict[int, str]
    skipped: Counter[str] = field(default_factory=Counter)
    source: str = ""

    def label_for(self, frame_index: int, stamp_ns: int) -> str | None:
        """The label of a frame, looked up by whichever key the file uses."""
        return self.by_key.get(frame_index if self.key == "frame" else stamp_ns)

    @property
    def classes(self) -> list[str]:
        return sorted(set(self.by_key.values()))


def parse_labels(text: str, source: str = "<labels>") -> Labels:
    """Parse label csv text (any line ending)."""
    rows = csv.reader(io.StringIO(text.replace("\r\n", "\n").replace("\r", "\n")))
    header = next((r for r in rows if r and any(c.strip() for c in r)), None)
    if header is None:
        raise LabelError(f"{source}: empty label file (expected a header frame,class or stamp_ns,class)")
    names = [c.strip().lower() for c in header]
    if len(names) != 2 or names[0] not in KEY_COLUMNS or names[1] != "class":
        raise LabelError(f"{source}: header {','.join(header)!r} is not frame,class or stamp_ns,class")
    labels = Labels(key=names[0], by_key={}, source=source)
    for row in rows:
        if not row or not any(c.strip() for c in row):
            continue
        if len(row) != 2:
            labels.skipped["wrong_field_count"] += 1
            continue
        key_text, label = row[0].strip(), row[1].strip()
        try:
            key = int(key_text)
        except ValueError:
            labels.skipped["bad_key"] += 1
            continue
        if key < 0:
            labels.skipped["bad_key"] += 1
        elif not label:
            labels.skipped["empty_class"] += 1
        elif key in labels.by_key:
            labels.skipped["duplicate_key"] += 1
        else:
            labels.by_key[key] = label
    return labels


def read_labels(path: Path | str) -> Labels:
    path = Path(path)
    if not path.is_file():
        raise LabelError(f"label file {path} does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise LabelError(f"label file {path} cannot be read: {exc}") from None
    return parse_labels(text, str(path))


def write_labels(path: Path | str, rows: Iterable[tuple[int, str]], key: str = "frame") -> None:
    """Write ``key,class`` rows (LF endings, in the order given)."""
    if key not in KEY_COLUMNS:
        raise ValueError(f"label key {key!r} is not one of {KEY_COLUMNS}")
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow([key, "class"])
        writer.writerows([int(k), c] for k, c in rows)
