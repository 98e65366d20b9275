"""Scene label csv files: both key forms, any line ending, bad rows skipped and counted."""

from __future__ import annotations

import pytest

from dmc_mapping.datasets.labels import LabelError, parse_labels, read_labels, write_labels


def test_frame_form_with_crlf_and_cr_line_endings() -> None:
    for newline in ("\n", "\r\n", "\r"):
        text = newline.join(["frame,class", "0,undefined", "1,roundabout", "2,roundabout", ""])
        labels = parse_labels(text)
        assert labels.key == "frame"
        assert labels.by_key == {0: "undefined", 1: "roundabout", 2: "roundabout"}
        assert labels.label_for(1, 999) == "roundabout"
        assert not labels.skipped


def test_stamp_form_looks_up_by_stamp() -> None:
    labels = parse_labels("stamp_ns,class\n1700000000000000000,t_junction\n1700000000100000000,undefined\n")
    assert labels.key == "stamp_ns"
    assert labels.label_for(0, 1700000000000000000) == "t_junction"
    assert labels.label_for(0, 5) is None
    assert labels.classes == ["t_junction", "undefined"]


def test_bad_rows_are_skipped_and_counted_by_reason() -> None:
    text = "\n".join([
        "frame,class", "0,undefined", "x,roundabout", "-3,roundabout", "1,", "2,a,b", "0,roundabout", "",
        "3, four_way_junction ",
    ])
    labels = parse_labels(text)
    assert labels.by_key == {0: "undefined", 3: "four_way_junction"}
    assert labels.skipped == {"bad_key": 2, "empty_class": 1, "wrong_field_count": 1, "duplicate_key": 1}


@pytest.mark.parametrize("text", ["", "\n\n", "index,label\n0,a\n", "frame\n0\n", "frame,class,extra\n"])
def test_unusable_header_is_an_error(text: str) -> None:
    with pytest.raises(LabelError):
        parse_labels(text)


def test_round_trip_through_a_file(tmp_path) -> None:
    path = tmp_path / "labels.csv"
    write_labels(path, [(0, "undefined"), (7, "pedestrian_crossing")], key="frame")
    assert read_labels(path).by_key == {0: "undefined", 7: "pedestrian_crossing"}
    with pytest.raises(LabelError, match="does not exist"):
        read_labels(tmp_path / "missing.csv")
    (tmp_path / "binary.csv").write_bytes(b"\xff\xfe\x00frame")
    with pytest.raises(LabelError, match="cannot be read"):
        read_labels(tmp_path / "binary.csv")
