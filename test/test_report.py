"""The HTML report on a small synthetic cache: parsed with html.parser, every referenced image
exists (and is a PNG), every table is filled, and every section of the issue is there."""

from __future__ import annotations

from html.parser import HTMLParser

import numpy as np
import pytest
from test_eval_mapping import synthetic_cache

from dmc_mapping.cli import main
from dmc_mapping.evaluation.report import change_style

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class PageParser(HTMLParser):
    """Collects image sources, headings, tables (rows of cell texts) and external references."""

    def __init__(self) -> None:
        super().__init__()
        self.images: list[str] = []
        self.headings: list[str] = []
        self.tables: list[list[list[str]]] = []
        self.external: list[str] = []
        self.cell_styles: list[str] = []
        self._heading: list[str] | None = None
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        attributes = dict(attrs)
        for name in ("src", "href"):
            if name in attributes and "://" in (attributes[name] or ""):
                self.external.append(attributes[name])
        if tag == "img":
            self.images.append(attributes["src"])
        elif tag in ("h1", "h2", "h3"):
            self._heading = []
        elif tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = []
            if tag == "td":
                self.cell_styles.append(attributes.get("style") or "")

    def handle_endtag(self, tag):
        if tag in ("h1", "h2", "h3") and self._heading is not None:
            self.headings.append("".join(self._heading).strip())
            self._heading = None
        elif tag in ("td", "th") and self._cell is not None:
            self.tables[-1][-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data):
        if self._heading is not None:
            self._heading.append(data)
        if self._cell is not None:
            self._cell.append(data)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    cache_path = root / "cache.npz"
    synthetic_cache(traversals=2, memorability=np.random.default_rng(2).uniform(0, 1, 200)).save(cache_path)
    out = root / "out"
    assert main(["report", str(out), "--cache", str(cache_path), "--seeds", "2", "--tolerance-m", "2",
                 "--no-progress"]) == 0
    parser = PageParser()
    parser.feed((out / "index.html").read_text())
    return out, parser


def test_every_referenced_image_exists_and_is_a_png(report):
    out, page = report
    assert len(page.images) >= 5
    for source in page.images:
        path = out / source
        assert path.is_file(), source
        assert path.read_bytes()[:8] == PNG_MAGIC, source
    assert page.external == []


def test_every_table_is_filled(report):
    _, page = report
    assert len(page.tables) >= 6
    for table in page.tables:
        assert len(table) >= 2  # a header and at least one row
        width = len(table[0])
        for row in table:
            assert len(row) == width
            assert all(cell for cell in row), row


def test_the_sections_of_the_issue_are_all_there(report):
    out, page = report
    text = " ".join(page.headings)
    for expected in ("inclusion", "Localization", "trajectory", "thumbnails", "confusion", "Settings"):
        assert expected.lower() in text.lower(), expected
    assert {"inclusion.png", "trajectory.png", "confusion.png"} <= set(page.images)
    assert any(name.startswith("thumbnails_") for name in page.images)
    # the localization table is coloured: green and red cells both appear on this route
    assert any("rgb(" in s and ", 235, " in s for s in page.cell_styles)
    settings = {row[0]: row[1] for row in page.tables[-1][1:]}
    assert settings["fingerprint.backbone"] == "synthetic"
    assert "mapping.map_fraction" in settings and "localization.tolerance_m" in settings
    assert settings["report.seeds"] == "2" and settings["report.tolerance_m"] == "2.0"
    assert (out / "mapping.json").is_file() and (out / "localization_sweep.json").is_file()


def test_change_colours_follow_the_sign():
    assert change_style(10.0).startswith("background: rgb(") and ", 235, " in change_style(10.0)
    assert change_style(-10.0).startswith("background: rgb(235,")
    assert change_style(float("nan")) == "background: #eeeeee"


def test_the_report_draws_a_map_store(tmp_path):
    from dmc_mapping.core.visual_map import Keyframe, VisualMap

    cache_path = tmp_path / "cache.npz"
    synthetic_cache().save(cache_path)
    map_path = tmp_path / "map.db"
    with VisualMap.open(map_path, "create") as visual_map:
        for i, (cls, reason) in enumerate([("undefined", "distance"), ("roundabout", "context"),
                                           ("roundabout", "context"), ("undefined", "memorability")]):
            image = np.full((24, 32, 3), 40 * i, np.uint8)
            visual_map.append(Keyframe(stamp_ns=i, frame_id="camera", position=(3.0 * i, 0.0, 0.0),
                                       orientation=(0.0, 0.0, 0.0, 1.0), scene_class=cls, score=0.1, memorability=0.5,
                                       reason=reason, distance_since_last=3.0, path_position=3.0 * i, image=image))
    out = tmp_path / "out"
    assert main(["report", str(out), "--cache", str(cache_path), "--map", str(map_path), "--seeds", "1",
                 "--no-progress"]) == 0
    page = PageParser()
    page.feed((out / "index.html").read_text())
    reason_table = next(t for t in page.tables if t[0] == ["reason", "keyframes"])
    reasons = {row[0]: row[1] for row in reason_table[1:]}
    assert reasons == {"context": "2", "distance": "1", "memorability": "1"}
    assert "roundabout (2 keyframes)" in page.headings


def test_bad_inputs_are_clear_errors(tmp_path, capsys):
    assert main(["report", str(tmp_path / "out"), "--cache", str(tmp_path / "absent.npz")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "out"), "--bags", str(tmp_path / "empty")]) == 2
    assert "no traversal_* bags" in capsys.readouterr().err
