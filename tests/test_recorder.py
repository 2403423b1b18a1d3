"""The robot's recording (robot_agent/recorder.py): the caps hold (count and bytes, the oldest
frames out), a restarted agent numbers on after the newest frame and counts what is there, a
full queue drops frames instead of blocking the frame loop, and an agent's recording reads back
with perception_common.recording.read_recording."""
from __future__ import annotations

import os
import sys
import tempfile
import threading
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from perception_common.recording import encode_frame, read_recording
from perception_common.samples import Sample
from robot_agent.agent import Agent
from robot_agent.agent_config import AgentConfig
from robot_agent.recorder import FrameRecorder, RecordingStore, stamp_ns
from robot_agent.sources import Frame


def _encoded(seed: int) -> tuple[bytes, bytes]:
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)  # noise: every frame about the same size
    return encode_frame(image, rng.random((5, 7), dtype=np.float32), np.zeros((0, 6), np.float32), frame=seed)


def _disk_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in (folder / "frames").iterdir())


def test_the_count_cap_holds_and_the_oldest_frames_leave_first(tmp_path):
    store = RecordingStore(tmp_path, max_frames=3, max_bytes=1 << 30)
    for i in range(5):
        assert store.add(*_encoded(i)) == i
    assert [f.seq for f in read_recording(tmp_path)] == [2, 3, 4]
    assert [f.frame for f in read_recording(tmp_path)] == [2, 3, 4]
    assert store.frames == 3 and store.evicted == 2
    assert sorted(p.name for p in (tmp_path / "frames").iterdir()) == [
        f"{i:010d}.{ext}" for i in (2, 3, 4) for ext in ("npz", "png")]  # whole frames left: no orphan image
    assert store.bytes == _disk_bytes(tmp_path)


def test_the_byte_cap_holds(tmp_path):
    size = sum(map(len, _encoded(0)))
    store = RecordingStore(tmp_path, max_frames=100, max_bytes=int(size * 2.5))
    for i in range(6):
        store.add(*_encoded(i))
        assert store.bytes == _disk_bytes(tmp_path) <= store.max_bytes
    assert [f.seq for f in read_recording(tmp_path)] == [4, 5]
    big = RecordingStore(tmp_path / "small", max_frames=10, max_bytes=size // 2)
    assert big.add(*_encoded(0)) is None and big.frames == 0  # a frame larger than the whole cap is refused


def test_a_restart_numbers_on_and_counts_what_is_there(tmp_path):
    first = RecordingStore(tmp_path, max_frames=10, max_bytes=1 << 30)
    for i in range(4):
        first.add(*_encoded(i))
    (tmp_path / "frames" / "0000000004.png").write_bytes(b"x" * 100)  # a crash between the image and the .npz
    # a crash while writing: write_private's temporary files, named as perception_common/private_files.py names them
    partial = [Path(tempfile.mkstemp(dir=tmp_path / "frames", prefix=f".000000000{i}.{ext}.", suffix=".tmp")[1])
               for i, ext in ((4, "npz"), (5, "png"))]
    again = RecordingStore(tmp_path, max_frames=10, max_bytes=1 << 30)
    assert again.next_seq == 5 and again.frames == 4 and again.bytes == first.bytes == _disk_bytes(tmp_path)
    assert not any(p.exists() for p in partial)
    assert not (tmp_path / "frames" / "0000000004.png").exists()
    assert again.add(*_encoded(9)) == 5
    assert [f.seq for f in read_recording(tmp_path)] == [0, 1, 2, 3, 5] and again.bytes == _disk_bytes(tmp_path)
    smaller = RecordingStore(tmp_path, max_frames=2, max_bytes=1 << 30)  # tighter caps: honoured at once
    assert smaller.frames == 2 and [f.seq for f in read_recording(tmp_path)] == [3, 5]
    assert smaller.bytes == _disk_bytes(tmp_path) and smaller.next_seq == 6


class _StalledStore:
    """A store whose first write waits until the test lets it go (a disk that stalls)."""

    def __init__(self) -> None:
        self.entered, self.release = threading.Event(), threading.Event()
        self.written: list[int] = []
        self.folder, self.max_frames, self.max_bytes, self.frames, self.bytes, self.evicted, self.next_seq = (
            Path("stalled"), 10, 1 << 30, 0, 0, 0, 0)

    def add(self, png: bytes, npz: bytes) -> int:
        self.entered.set()
        assert self.release.wait(30)
        self.written.append(len(self.written))
        return len(self.written) - 1


def _published(i: int) -> tuple[Frame, np.ndarray, SimpleNamespace]:
    frame = Frame(i, np.zeros((24, 32, 3), np.uint8), f"test:{i}", stamp=1765778400.0 + i)
    msg = SimpleNamespace(source_id=frame.source_id, stamp=frame.stamp, mode="tasknet", adapter_version=None,
                          frame_index=i, boxes=np.zeros((0, 6), np.float32))
    return frame, np.zeros((3, 7), np.float32), msg


def test_a_full_queue_drops_frames_and_never_waits(tmp_path):
    store = _StalledStore()
    rec = FrameRecorder(store, queue_size=2).start()  # type: ignore[arg-type]
    try:
        assert rec.offer(*_published(0))
        assert store.entered.wait(30)  # the writer holds frame 0 and is stuck in the store
        taken = [rec.offer(*_published(i)) for i in range(1, 10)]
        assert taken == [True, True] + [False] * 7  # two wait in the queue, the rest are dropped at once
        assert rec.dropped == 7 and rec.queued() == 2
    finally:
        store.release.set()
        rec.stop()
    assert rec.recorded == 3 and store.written == [0, 1, 2]


def test_every_nth_frame_and_arming(tmp_path):
    rec = FrameRecorder(RecordingStore(tmp_path, 100, 1 << 30), every=3, armed=False).start()
    try:
        assert not any(rec.offer(*_published(i)) for i in range(4))  # not armed: nothing, nothing counted
        rec.arm()
        kept = [i for i in range(4, 11) if rec.offer(*_published(i))]
    finally:
        rec.stop()
    assert kept == [4, 7, 10] and rec.offered == 7
    assert [f.frame for f in read_recording(tmp_path)] == [4, 7, 10]


class _PriorityProbe(RecordingStore):
    """A store that notes the nice value of the thread that writes into it."""

    def add(self, png: bytes, npz: bytes) -> int | None:
        self.writer_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        return super().add(png, npz)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a nice value per thread is Linux's")
@pytest.mark.parametrize("nice", [0, 7])
def test_the_writer_thread_alone_runs_at_a_lower_priority(tmp_path, nice):
    own = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    store = _PriorityProbe(tmp_path, 10, 1 << 30)
    rec = FrameRecorder(store, nice=nice).start()
    try:
        assert rec.offer(*_published(0))
    finally:
        rec.stop()
    assert rec.recorded == 1 and store.writer_nice == min(19, own + nice)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == own  # the frame loop's thread: unchanged


def test_bad_caps_are_refused(tmp_path):
    with pytest.raises(ValueError, match="at least one frame"):
        RecordingStore(tmp_path, 0, 100)
    with pytest.raises(ValueError, match="record_max_frames"):
        AgentConfig(robot_id="r1", record=str(tmp_path), record_max_frames=0)
    with pytest.raises(ValueError, match="record_on_drift"):
        AgentConfig(robot_id="r1", record_on_drift=True)
    with pytest.raises(ValueError, match="record_nice"):
        AgentConfig(robot_id="r1", record=str(tmp_path), record_nice=20)
    with pytest.raises(ValueError, match="nice"):
        FrameRecorder(RecordingStore(tmp_path, 1, 100), nice=-1)


class _TaskNet:
    def __init__(self) -> None:
        self.calls = 0

    def propose(self, image, k, deadline_s=None):
        self.calls += 1
        p = np.tile(np.array([[0.5, 0.5, 0.2, 0.5, 0.9, 0.8, 0.1]], np.float32), (4, 1))
        p[:, 4] = [0.9, 0.6, 0.3 + 0.01 * self.calls, 0.1]
        return p, None


@pytest.mark.parametrize("compress", [False, True])
def test_an_agent_records_what_it_published(tmp_path, compress):
    cfg = AgentConfig(robot_id="r1", cache_dir=str(tmp_path / "cache"), publish_detections=False,
                      record=str(tmp_path / "rec"), record_max_frames=3, record_compress=compress, record_nice=3)
    agent = Agent(cfg, None, iter(()), tasknet=_TaskNet())
    assert (agent.recorder.compress, agent.recorder.nice) == (compress, 3)
    agent.recorder.start()
    image = np.full((240, 320, 3), 90, np.uint8)
    truth = Sample(image, np.zeros((0, 4), np.float32), np.zeros(0, np.int64))
    msgs = [agent.process(Frame(i, image, f"test:{i}", truth, stamp=1765778400.25 + i)) for i in range(5)]
    agent.recorder.stop()
    frames = read_recording(tmp_path / "rec")
    assert [f.frame for f in frames] == [2, 3, 4] and [f.seq for f in frames] == [2, 3, 4]
    for f, msg in zip(frames, msgs[2:]):
        assert f.proposals.shape == (4, 7) and np.isclose(f.proposals[2, 4], 0.3 + 0.01 * (f.frame + 1))
        assert np.array_equal(f.detections, msg.boxes) and len(f.detections) == 1  # the 0.9 box passes 0.75
        assert (f.source_id, f.mode, f.adapter_version, f.stamp_ns) == (
            f"test:{f.frame}", "tasknet", None, stamp_ns(1765778400.25 + f.frame))
        assert np.array_equal(f.load_image(), image)
        stored = f.image_path.stat().st_size >= image.size  # a flat image: compressed, a few hundred bytes
        assert stored != compress
    s = agent.summary()["recording"]
    assert (s["recorded"], s["evicted"], s["frames"], s["dropped"], s["next_seq"]) == (5, 2, 3, 0, 5)
