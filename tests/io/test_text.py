"""Reading a text input with the caller's error: missing, unreadable, not UTF-8."""

from __future__ import annotations

import pytest

from directfusion.errors import CaptureError, TrajectoryError
from directfusion.io.text import is_file, read_text


def test_read_text_returns_the_text_or_the_callers_one_line_error(tmp_path):
    f = tmp_path / "a.txt"
    f.write_text("héllo\n", encoding="utf-8")
    assert read_text(f, CaptureError) == "héllo\n"
    with pytest.raises(CaptureError, match=r"missing\.txt: file not found$"):
        read_text(tmp_path / "missing.txt", CaptureError)
    with pytest.raises(TrajectoryError, match=r"missing\.txt: trajectory file not found$"):
        read_text(tmp_path / "missing.txt", TrajectoryError, "trajectory file not found")
    bad = tmp_path / "bad.txt"
    bad.write_bytes(b"\xff\xfe\x00not utf-8")
    with pytest.raises(CaptureError, match=r"bad\.txt: cannot read index: .*codec") as e:
        read_text(bad, CaptureError, unreadable="cannot read index")
    assert "\n" not in str(e.value)
    with pytest.raises(CaptureError, match=r"cannot read: "):
        read_text(tmp_path, CaptureError)  # a folder


def test_is_file_treats_unusable_names_as_absent(tmp_path):
    (tmp_path / "x").write_text("")
    assert is_file(tmp_path / "x") and not is_file(tmp_path) and not is_file(tmp_path / "nope")
    assert not is_file(tmp_path / ("n" * 5000))  # too long a name: OSError inside is_file()
    assert not is_file(tmp_path / "nul\x00byte")  # ValueError inside is_file()
