"""The daemons' stderr log (rtcore.cli.eventlog): text as before, JSON lines, the journal's
priority prefix, Python logging and warnings in json mode."""

from __future__ import annotations

import logging
import math
import os
import re
import warnings

import pytest

from rtcore.cli.eventlog import EventLog
from tests import strict_json


def _lines(path):
    return path.read_text().splitlines()


def test_text_lines_are_as_before(tmp_path, monkeypatch):
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    out = tmp_path / "err"
    with out.open("w") as f:
        log = EventLog("rtcore run:", stream=f)
        log("plain text")
        log("with fields", event="status", level="warning", cycle=3)
    assert [re.sub(r"\[ *[\d.]+\]", "[t]", ln) for ln in _lines(out)] == [
        "rtcore run: [t] plain text", "rtcore run: [t] with fields"]


def test_json_lines_are_strict_json_with_the_fields(tmp_path, monkeypatch):
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    out = tmp_path / "err"
    with out.open("w") as f:
        log = EventLog("sim-plant:", fmt="json", stream=f)
        log("a NaN stays JSON", event="status", level="notice", value=math.nan, pair=(1.5, 2), obj=object())
        log.bind("can")("from the bus")
    a, b = (strict_json.loads(ln) for ln in _lines(out))
    assert a["event"] == "status" and a["level"] == "notice" and a["program"] == "sim-plant"
    assert a["fields"]["value"] is None and a["fields"]["pair"] == [1.5, 2]
    assert a["fields"]["obj"].startswith("<object object")
    assert b["event"] == "can" and b["msg"] == "from the bus" and b["fields"] == {}


def test_under_the_journal_lines_carry_the_syslog_priority(tmp_path, monkeypatch):
    out = tmp_path / "err"
    with out.open("w") as f:
        st = os.fstat(f.fileno())
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        log = EventLog("rtcore run:", stream=f)
        log("info")
        log("warn", level="warning")
        log("err", level="error")
    assert [ln[:3] for ln in _lines(out)] == ["<6>", "<4>", "<3>"]
    monkeypatch.setenv("JOURNAL_STREAM", "1:2")           # another stream: no prefix
    with out.open("w") as f:
        EventLog("rtcore run:", stream=f)("info")
    assert _lines(out)[0].startswith("rtcore run:")


def test_json_mode_turns_python_logging_and_warnings_into_events(tmp_path, monkeypatch):
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    out = tmp_path / "err"
    with out.open("w") as f:
        log = EventLog("rtcore run:", fmt="json", stream=f)
        log.capture_python_logging()
        try:
            logging.getLogger("can.test").warning("bus said %s", "hello")
            logging.getLogger("can.test").info("below the level")
            with warnings.catch_warnings():
                warnings.simplefilter("always")
                warnings.warn("a deprecation", UserWarning, stacklevel=1)
        finally:
            log.release_python_logging()
        logging.getLogger("can.test").warning("after release")   # not ours any more
    objs = [strict_json.loads(ln) for ln in _lines(out)]
    assert [(o["event"], o["level"], o["fields"]["logger"]) for o in objs] == [
        ("python_log", "warning", "can.test"), ("python_log", "warning", "py.warnings")]
    assert objs[0]["msg"] == "bus said hello" and "a deprecation" in objs[1]["msg"]


def test_unknown_format_is_refused():
    with pytest.raises(ValueError, match="log format"):
        EventLog(fmt="xml")
