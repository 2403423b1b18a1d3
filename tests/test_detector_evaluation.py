"""The robot's evaluation of its detectors reports the operating curve (robot_agent/detection.py)."""
import numpy as np

from perception_common.samples import Sample
from robot_agent.detection import DetectorEvaluation

DOOR = np.array([[10, 10, 30, 60]], np.float32)
BG = np.array([[60, 10, 80, 60]], np.float32)


def test_metrics_carry_the_operating_curve():
    ev = DetectorEvaluation()
    for i in range(10):
        ev.truth.append(Sample(np.zeros((80, 100, 3), np.uint8), DOOR, [0]))
        # every door found with the right class at 0.8; a phantom door above it in 2 of the 10 frames
        rows = [(DOOR, 0.8, 0)] + ([(BG, 0.9, 0)] if i < 2 else [])
        ev.tasknet.append((np.concatenate([b for b, _, _ in rows]), np.array([s for _, s, _ in rows], np.float32),
                           np.array([lab for _, _, lab in rows])))
    m = ev.metrics(0.75, 0.5)["tasknet"]
    # the phantom doors (20 % of the doors) come first: no threshold keeps a door within 8 %, all within 32 %
    assert m["tp_at_bfd"] == 0.0 and m["curve"]["tp"][-1] == 100.0 and m["curve"]["bfd"][-1] == 32.0
    assert m["door_ap"] < 100.0 and m["class_accuracy"] == 100.0 and m["map_full"] < 100.0
