"""stderr logging: journald priority prefixes without timestamps under systemd."""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import pytest

from daemon.logsetup import setup_logging, stderr_is_journal


@pytest.fixture
def restore_root():
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
    root.setLevel(level)


def emit(stream_path: Path, monkeypatch, journal: bool) -> list[str]:
    with open(stream_path, "w") as stream:
        st = os.fstat(stream.fileno())
        if journal:
            monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        else:
            monkeypatch.delenv("JOURNAL_STREAM", raising=False)
        setup_logging("INFO", stream=stream)
        log = logging.getLogger("sonotrack.test")
        log.info("frames flowing")
        log.warning("data stale")
        log.error("source lost: /dev/video0")
        log.debug("not shown at INFO")
    return stream_path.read_text().splitlines()


def test_under_journald_lines_carry_priority_and_no_timestamp(
    tmp_path: Path, monkeypatch, restore_root
) -> None:
    lines = emit(tmp_path / "err", monkeypatch, journal=True)
    assert lines == [
        "<6>sonotrack.test: frames flowing",
        "<4>sonotrack.test: data stale",
        "<3>sonotrack.test: source lost: /dev/video0",
    ]


def test_elsewhere_lines_carry_time_and_level(tmp_path: Path, monkeypatch, restore_root) -> None:
    lines = emit(tmp_path / "err", monkeypatch, journal=False)
    assert len(lines) == 3
    assert re.match(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} WARNING sonotrack.test: data stale$",
                    lines[1])


def test_journal_stream_of_another_file_is_ignored(tmp_path: Path, monkeypatch) -> None:
    other = tmp_path / "other"
    other.write_text("")
    st = os.stat(other)
    with open(tmp_path / "err", "w") as stream:
        assert not stderr_is_journal(stream, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})
        assert not stderr_is_journal(stream, {"JOURNAL_STREAM": "garbage"})
        mine = os.fstat(stream.fileno())
        assert stderr_is_journal(stream, {"JOURNAL_STREAM": f"{mine.st_dev}:{mine.st_ino}"})
