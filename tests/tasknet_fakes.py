"""Test doubles and helpers of the TaskNet responder / client tests: a fake model whose
proposals encode the image's mean colour (a reply mixed up with another request's is
detected), one held at a gate (and a responder serving it), frames, and raw queries."""
from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import cv2
import numpy as np

from cloud_tasknet.responder import Responder, ResponderConfig
from perception_common.transport import keys, wire


class FakeModel:
    """propose(images) -> [N, 7] per image; row i = [mean_b, mean_g, mean_r, h/1000, conf_i, 0, 0]
    with conf descending. Records the batch sizes it was called with."""

    model_id = "fake-tasknet"
    model_version = "0"

    def __init__(self, n: int = 50, delay_s: float = 0.0, gate: threading.Event | None = None, fail: bool = False):
        self.n, self.delay_s, self.gate, self.fail = n, delay_s, gate, fail
        self.batches: list[int] = []

    def propose(self, images):
        self.batches.append(len(images))
        if self.gate is not None:
            self.gate.wait(30)
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.fail:
            raise RuntimeError("model exploded")
        out = []
        for img in images:
            m = img.reshape(-1, 3).mean(0) / 255.0
            p = np.zeros((self.n, 7), np.float32)
            p[:, 0:3] = m
            p[:, 3] = img.shape[0] / 1000.0
            p[:, 4] = np.linspace(1.0, 0.01, self.n)
            out.append(p)
        return out


class GatedModel(FakeModel):
    """FakeModel (5 proposals per image) whose calls wait for ``gate``; ``entered`` is set once
    the first call waits."""

    def __init__(self) -> None:
        super().__init__(n=5, gate=threading.Event())
        self.entered = threading.Event()

    def propose(self, images):
        self.entered.set()
        return super().propose(images)


@contextmanager
def gated_responder(session, cfg: ResponderConfig) -> Iterator[tuple[GatedModel, Responder]]:
    """A responder with ``cfg`` serving a GatedModel on ``session`` -> (model, responder); the
    gate opened and the responder stopped on the way out."""
    model = GatedModel()
    responder = Responder(session, model, cfg).start()
    try:
        yield model, responder
    finally:
        model.gate.set()
        responder.stop()


def synthetic_frame(seed: int, w: int = 320, h: int = 240) -> np.ndarray:
    """A door-like drawing: a wall colour, a darker door rectangle with a handle."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), rng.integers(60, 200, 3), np.uint8)
    x0 = int(rng.integers(10, w - 90))
    y0 = int(rng.integers(10, 60))
    colour = tuple(int(c) for c in rng.integers(20, 120, 3))
    cv2.rectangle(img, (x0, y0), (x0 + 70, h - 5), colour, -1)
    cv2.circle(img, (x0 + 60, (y0 + h) // 2), 4, (200, 200, 200), -1)
    return img


def simulated_frame(seed: int) -> np.ndarray:
    """A 320x240 frame of the simulated door world (fleet.sim), or a synthetic drawing when
    fleet.sim is not importable."""
    try:  # lazy: loads OpenCV and fleet.sim, which the tests that use only synthetic frames do not
        from fleet.sim.environment import list_environments, load_environment
        from fleet.sim.render import render_frame
    except ImportError:
        return synthetic_frame(seed)
    names = list_environments()
    return render_frame(load_environment("house1" if "house1" in names else names[0]), seed).image


def jpeg(img: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()


def ask_raw(session, responder_id: str, payload: bytes, timeout: float = 5.0):
    """One raw query -> decoded ProposalsReply or ErrorReply."""
    replies = list(session.get(keys.tasknet_proposals(responder_id), payload=payload, timeout=timeout))
    assert len(replies) == 1, f"expected one reply, got {len(replies)}"
    r = replies[0]
    data = r.ok.payload.to_bytes() if r.ok is not None else r.err.payload.to_bytes()
    return wire.decode(data, expect=(wire.ProposalsReply, wire.ErrorReply))


def request(img_bytes: bytes, k: int = 10) -> bytes:
    return wire.encode(wire.ProposalsRequest(image=img_bytes, k=k, request_id=uuid.uuid4().hex[:12]))
