"""The agent's state stays bounded however long it runs (issue 21): the frame latencies, the
timeline and the fetch errors keep their newest entries (the timeline also the first of each
name), and the summary's figures stay right past the bound."""
from __future__ import annotations

import threading
import types

import numpy as np

from perception_common.transport import wire
from robot_agent import adapter_updater
from robot_agent.adapter_updater import AdapterUpdater
from robot_agent.agent_config import AgentConfig
from robot_agent.agent_report import AgentReport
from robot_agent.sources import Frame
from robot_agent.timeline import Timeline


def test_timeline_keeps_the_newest_and_the_first_of_each_name():
    t = Timeline(max_events=10)
    t.record("start")
    t.record("adapter_installed", version=1)
    for i in range(100):
        t.record("champion_announced", version=i)
    events = t.events()
    assert len(events) == 13 and t.dropped == 89
    assert [e["event"] for e in events[:2]] == ["start", "adapter_installed"]  # what the demo's timings read
    assert [e["version"] for e in events[2:]] == [0, *range(90, 100)]  # the first of its name, then the newest
    assert [e["t"] for e in events] == sorted(e["t"] for e in events)


def test_frame_latencies_are_a_window_and_the_figures_stay_right(tmp_path, monkeypatch):
    monkeypatch.setattr(AgentReport, "FRAME_MS_WINDOW", 50)
    cfg = AgentConfig(robot_id="r1", cache_dir=str(tmp_path))
    adapters = types.SimpleNamespace(slot=types.SimpleNamespace(version=None), fetch_errors=[], fetch_error_count=0)
    report = AgentReport(cfg, "r1", adapters, Timeline())
    frame = Frame(0, np.zeros((8, 8, 3), np.uint8), "test", None, 0.0)
    for i in range(200):  # 150 slow frames, then 50 fast ones
        msg = wire.Detections("r1", i, "test", "tasknet", 8, 8, 100.0 if i < 150 else 10.0)
        report.frame_done(msg, np.zeros((0, 6), np.float32), frame, False)
    summary = report.summary(1.0)
    assert len(report.frame_ms) == 50 and summary["frame_ms_window"] == 50
    assert summary["frames"] == 200 and summary["frame_ms_median"] == 10.0  # the newest frames
    assert summary["frame_ms_mean"] == (150 * 100.0 + 50 * 10.0) / 200  # over every frame


def test_fetch_errors_keep_the_newest_and_count_them_all(tmp_path):
    updater = AdapterUpdater(AgentConfig(robot_id="r1", cache_dir=str(tmp_path)), "r1", None, Timeline(), threading.Event())
    n = adapter_updater.MAX_FETCH_ERRORS + 25
    for i in range(n):
        updater._fetch_failed(f"error {i}")
    assert len(updater.fetch_errors) == adapter_updater.MAX_FETCH_ERRORS
    assert updater.fetch_errors[-1] == f"error {n - 1}" and updater.fetch_error_count == n
