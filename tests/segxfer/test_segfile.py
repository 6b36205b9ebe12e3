"""Tests of segxfer.segfile: the PSB .seg format."""

from __future__ import annotations

import os

import numpy as np
import pytest

from segxfer.errors import ParameterError, SegFileError
from segxfer.segfile import read_seg, write_seg


def test_round_trip(tmp_path):
    labels = np.array([0, 0, 3, 1, 2, 2, 10], dtype=np.int32)
    path = tmp_path / "m_0.seg"
    write_seg(path, labels)
    assert path.read_text() == "0\n0\n3\n1\n2\n2\n10\n"
    back = read_seg(path, n_faces=7)
    assert back.dtype == np.int64
    np.testing.assert_array_equal(back, labels)
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left


def test_write_accepts_list_and_replaces_existing(tmp_path):
    path = tmp_path / "a.seg"
    path.write_text("9\n9\n")
    write_seg(path, [1, 2, 3])
    np.testing.assert_array_equal(read_seg(path), [1, 2, 3])


def test_trailing_blank_lines_and_crlf_are_accepted(tmp_path):
    path = tmp_path / "a.seg"
    path.write_bytes(b"1\r\n2\r\n 3 \r\n\r\n\n  \n")
    np.testing.assert_array_equal(read_seg(path, n_faces=3), [1, 2, 3])


@pytest.mark.parametrize(
    ("content", "line", "reason"),
    [
        ("0\n1\nx\n2\n", 3, "expected one integer"),
        ("0\n1.5\n", 2, "expected one integer"),
        ("0\n1 2\n", 2, "expected one integer"),
        ("0\n\n1\n", 2, "blank line"),
        ("0\n-1\n", 2, "negative"),
        ("0\n1\n99999999999999999999\n", 3, "too large"),
    ],
)
def test_malformed_line_names_file_line_and_reason(tmp_path, content, line, reason):
    path = tmp_path / "bad.seg"
    path.write_text(content)
    with pytest.raises(SegFileError) as info:
        read_seg(path)
    message = str(info.value)
    assert str(path) in message
    assert f"line {line}" in message
    assert reason in message
    assert info.value.source == str(path)


def test_wrong_count_gives_both_counts(tmp_path):
    path = tmp_path / "a.seg"
    path.write_text("0\n1\n1\n")
    with pytest.raises(SegFileError) as info:
        read_seg(path, n_faces=5)
    assert "3" in str(info.value) and "5" in str(info.value)


def test_empty_and_missing_files(tmp_path):
    empty = tmp_path / "empty.seg"
    empty.write_text("\n\n")
    with pytest.raises(SegFileError, match="no segment ids"):
        read_seg(empty)
    with pytest.raises(SegFileError, match="cannot read"):
        read_seg(tmp_path / "missing.seg")


def test_non_ascii_is_rejected(tmp_path):
    path = tmp_path / "a.seg"
    path.write_bytes(b"0\n1\n\xff\n")
    with pytest.raises(SegFileError, match="line 3"):
        read_seg(path)


@pytest.mark.parametrize(
    "labels",
    [
        np.array([0.0, 1.0, 2.5]),
        np.array([0, -1, 2]),
        np.array([[0, 1], [1, 0]]),
        np.array([True, False]),
        np.array([], dtype=np.int64),
    ],
)
def test_invalid_labels_write_nothing(tmp_path, labels):
    path = tmp_path / "out.seg"
    with pytest.raises(ParameterError):
        write_seg(path, labels)
    assert list(tmp_path.iterdir()) == []


def test_invalid_labels_leave_existing_file_intact(tmp_path):
    path = tmp_path / "out.seg"
    path.write_text("4\n4\n")
    with pytest.raises(ParameterError):
        write_seg(path, np.array([0.5, 1.0]))
    assert path.read_text() == "4\n4\n"
    assert list(tmp_path.iterdir()) == [path]


def test_unwritable_directory_raises_and_writes_nothing(tmp_path):
    missing_dir = tmp_path / "does" / "not" / "exist"
    with pytest.raises(SegFileError) as info:
        write_seg(missing_dir / "out.seg", [0, 1])
    assert "out.seg" in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_failure_while_replacing_leaves_no_partial_file(tmp_path, monkeypatch):
    path = tmp_path / "out.seg"
    path.write_text("7\n7\n7\n")

    def failing_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(SegFileError, match="No space left"):
        write_seg(path, np.arange(1000))
    assert path.read_text() == "7\n7\n7\n"
    assert list(tmp_path.iterdir()) == [path]
