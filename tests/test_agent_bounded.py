"""The agent's state stays bounded however long it runs (issue 21): the frame latencies, the
timeline and the fetch errors keep their newest entries (the timeline also the first of each
name), and the summary's figures stay right past the bound. The bounds are the shipped ones."""
from __future__ import annotations

import threading
import types

import numpy as np

from perception_common.transport import wire
from robot_agent.adapter_updater import AdapterUpdater
from robot_agent.agent_config import AgentConfig
from robot_agent.agent_report import AgentReport
from robot_agent.sources import Frame
from robot_agent.timeline import Timeline


def test_timeline_keeps_the_newest_and_the_first_of_each_name():
    t = Timeline()
    t.record("start")
    t.record("adapter_installed", version=1)
    for i in range(5000):
        t.record("champion_announced", version=i)
    events = t.events()
    assert len(events) == 1003
    assert [e["event"] for e in events[:2]] == ["start", "adapter_installed"]  # what the demo's timings read
    assert [e["version"] for e in events[2:]] == [0, *range(4000, 5000)]  # the first of its name, then the newest
    assert [e["t"] for e in events] == sorted(e["t"] for e in events)


def test_frame_latencies_are_a_window_and_the_figures_stay_right(tmp_path):
    cfg = AgentConfig(robot_id="r1", cache_dir=str(tmp_path))
    adapters = types.SimpleNamespace(slot=types.SimpleNamespace(version=None), fetch_errors=[], fetch_error_count=0)
    class SmallWindowReport(AgentReport):
        FRAME_MS_WINDOW = 1_000  # a tenth of the shipped window: the same bookkeeping, 1,500 frames instead of 15,000

    report = SmallWindowReport(cfg, "r1", adapters, Timeline())
    frame = Frame(0, np.zeros((8, 8, 3), np.uint8), "test", None, 0.0)
    boxes = np.zeros((0, 6), np.float32)
    for i in range(1_500):  # 500 slow frames, then 1000 fast ones
        report.frame_done(wire.Detections("r1", i, "test", "tasknet", 8, 8, 100.0 if i < 500 else 10.0), boxes, frame, False)
    summary = report.summary(1.0)
    assert len(report.frame_ms) == 1_000 and summary["frame_ms_window"] == 1_000
    assert summary["frames"] == 1_500 and summary["frame_ms_median"] == summary["frame_ms_p95"] == 10.0  # the newest
    assert summary["frame_ms_mean"] == (500 * 100.0 + 1_000 * 10.0) / 1_500  # over every frame


def test_fetch_errors_keep_the_newest_and_count_them_all(tmp_path):
    updater = AdapterUpdater(AgentConfig(robot_id="r1", cache_dir=str(tmp_path)), "r1", None, Timeline(), threading.Event())
    for i in range(250):
        updater._fetch_failed(f"error {i}")
    assert len(updater.fetch_errors) == 100 and updater.fetch_errors[-1] == "error 249"
    assert updater.fetch_error_count == 250
