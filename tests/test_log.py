"""Logging: journald JSON lines with a priority prefix, console output, foreign loggers."""
from __future__ import annotations

import io
import json
import logging
import os
from pathlib import Path
from typing import Iterator

import pytest
import structlog

from lensd.daemon import log as L


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    try:
        yield
    finally:
        for h in list(root.handlers):
            if h not in handlers:
                root.removeHandler(h)
        root.setLevel(level)
        structlog.reset_defaults()


def test_json_lines_with_journal_priority_prefix() -> None:
    out = io.StringIO()
    L.configure_logging("debug", "json", stream=out, priority_prefix=True)
    log = L.get_logger("lensd.test")
    log.debug("d")
    log.info("map loaded", map_id="9f2c", places=120)
    log.warning("w")
    log.error("e")
    log.critical("c")
    lines = out.getvalue().splitlines()
    assert [line[:3] for line in lines] == ["<7>", "<6>", "<4>", "<3>", "<2>"]
    obj = json.loads(lines[1][3:])
    assert obj["event"] == "map loaded" and obj["map_id"] == "9f2c" and obj["places"] == 120
    assert obj["level"] == "info" and obj["logger"] == "lensd.test" and obj["timestamp"].endswith("Z")
    assert list(obj)[:4] == ["timestamp", "level", "logger", "event"]


def test_level_filtering_and_no_prefix_off_the_journal() -> None:
    out = io.StringIO()
    L.configure_logging("warning", "json", stream=out)
    log = L.get_logger()
    log.info("hidden")
    log.warning("shown")
    [line] = out.getvalue().splitlines()
    assert json.loads(line)["event"] == "shown"


def test_tracebacks_are_structured_and_carry_no_locals() -> None:
    out = io.StringIO()
    L.configure_logging("info", "json", stream=out, priority_prefix=True)
    secret = "do-not-log-me"  # a local that must not reach the log
    try:
        raise ValueError(f"bad map ({len(secret)})")
    except ValueError:
        L.get_logger().exception("load failed")
    line = out.getvalue().splitlines()[0]
    assert line.startswith("<3>")
    obj = json.loads(line[3:])
    assert obj["exception"][0]["exc_type"] == "ValueError"
    assert "do-not-log-me" not in line and "\"locals\"" not in line


def test_foreign_stdlib_loggers_use_the_same_stream_and_format() -> None:
    out = io.StringIO()
    L.configure_logging("info", "json", stream=out, priority_prefix=True)
    logging.getLogger("zenoh.handlers").error("callback error")
    obj = json.loads(out.getvalue().splitlines()[0][3:])
    assert obj["logger"] == "zenoh.handlers" and obj["event"] == "callback error" and obj["level"] == "error"


def test_console_format_is_readable_and_has_no_locals() -> None:
    out = io.StringIO()
    L.configure_logging("info", "console", stream=out)
    secret = "do-not-log-me"
    try:
        raise KeyError(len(secret))
    except KeyError:
        L.get_logger("lensd").exception("oops", robot="r1")
    text = out.getvalue()
    assert "oops" in text and "robot=r1" in text and "Traceback" in text
    assert "do-not-log-me" not in text and "\x1b[" not in text  # no colours off a terminal


def test_auto_format_and_journal_detection(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    assert L.choose_format("auto", io.StringIO()) == "json"  # not a terminal
    assert L.choose_format("console", io.StringIO()) == "console"
    with open(tmp_path / "f", "w") as f:
        st = os.fstat(f.fileno())
        assert not L.under_journal(f)
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        assert L.under_journal(f)
        assert L.choose_format("auto", f) == "json"
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino + 1}")
        assert not L.under_journal(f)
    assert not L.under_journal(io.StringIO())


def test_bad_level_is_refused() -> None:
    with pytest.raises(ValueError):
        L.configure_logging("loud", "json", stream=io.StringIO())
