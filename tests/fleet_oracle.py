"""Test double of the TaskNet for the fleet tests: a "domain-shifted" proposal model that
knows the ground truth of the simulated frames the test registered with it.

Training a real TaskNet takes minutes (fleet tasknet train), too long for the default suite.
This model is served by the real ``cloud_tasknet.responder.Responder`` over real Zenoh; it
recognises a frame (sent as JPEG) by the nearest 16x12 grey thumbnail among the registered
samples, and returns proposals with a systematic shift an adapter can learn to undo:
- every door gets three jittered boxes (IoU well above 0.5) whose class scores are swapped
  (closed looks open and vice versa) and whose confidence is below the TaskNet threshold;
- 20 random background boxes with random scores.
So the TaskNet baseline scores close to 0 mAP, and R2SNet can relabel its way above it.
"""
from __future__ import annotations

import cv2
import numpy as np

from perception_common.boxes import xyxy_to_cxcywh_norm


def _thumb(image: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return cv2.resize(g, (16, 12), interpolation=cv2.INTER_AREA).astype(np.float32).reshape(-1)


class OracleTaskNet:
    model_id = "oracle-shifted"
    model_version = "test"

    def __init__(self, seed: int = 0):
        self.thumbs: list[np.ndarray] = []
        self.truth: list[tuple[np.ndarray, np.ndarray]] = []
        self.seed = seed
        self.calls = 0

    def register(self, samples) -> None:
        for s in samples:
            self.thumbs.append(_thumb(s.image))
            self.truth.append((s.boxes.copy(), s.labels.copy()))

    def _lookup(self, image: np.ndarray):
        d = np.linalg.norm(np.stack(self.thumbs) - _thumb(image)[None], axis=1)
        return self.truth[int(np.argmin(d))]

    def propose(self, images: list[np.ndarray]) -> list[np.ndarray]:
        out = []
        for img in images:
            self.calls += 1
            h, w = img.shape[:2]
            boxes, labels = self._lookup(img)
            rng = np.random.default_rng(self.seed + int(img[::17, ::13].sum()) % 100_000)
            rows = []
            for b, lab in zip(boxes, labels):
                bw, bh = b[2] - b[0], b[3] - b[1]
                for _ in range(3):
                    j = b + rng.uniform(-0.06, 0.06, 4) * np.array([bw, bh, bw, bh])
                    j = np.clip(j, 0, [w, h, w, h])
                    if j[2] - j[0] < 2 or j[3] - j[1] < 2:
                        continue
                    cx, cy, nw, nh = xyxy_to_cxcywh_norm(j[None], w, h)[0]
                    wrong, right = rng.uniform(0.55, 0.7), rng.uniform(0.05, 0.2)
                    p = (right, wrong) if lab == 0 else (wrong, right)  # swapped class scores
                    rows.append([cx, cy, nw, nh, rng.uniform(0.45, 0.7), *p])
            for _ in range(20):
                cx, cy = rng.uniform(0.1, 0.9, 2)
                nw, nh = rng.uniform(0.05, 0.3), rng.uniform(0.05, 0.5)
                pc = rng.uniform(0.1, 0.8)
                rows.append([cx, cy, nw, nh, rng.uniform(0.2, 0.8), pc, 1 - pc])
            p = np.asarray(rows, np.float32).reshape(-1, 7)
            out.append(p[np.argsort(-p[:, 4], kind="stable")])
        return out
