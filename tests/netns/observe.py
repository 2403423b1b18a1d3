"""An observer inside one namespace of the netns test: every Detections, JobStatus and
ChampionAnnouncement its router passes it, one JSON line each (with the receive time) in
``--out``, until SIGTERM. Run as ``python -m tests.netns.observe`` (tests/netns/mesh.py)."""
from __future__ import annotations

import argparse
import json
import threading
import time

from perception_common.runtime.signals import stop_on_signals
from perception_common.transport import keys, wire
from perception_common.transport.zenoh_config import open_client


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--router", required=True)
    p.add_argument("--credentials", required=True)
    p.add_argument("--out", required=True)
    args = p.parse_args()
    lock = threading.Lock()
    out = open(args.out, "a", buffering=1)

    def write(kind: str, msg) -> None:
        row = {"kind": kind, "t": time.time(), **{k: getattr(msg, k) for k in FIELDS[kind]}}
        with lock:
            out.write(json.dumps(row, default=str) + "\n")

    def handler(kind: str, cls):
        def on(sample) -> None:
            try:
                write(kind, wire.decode(sample.payload.to_bytes(), cls))
            except wire.WireError:
                pass
        return on

    stop = threading.Event()
    with stop_on_signals(stop), open_client(args.router, 10_000, args.credentials) as session:
        subs = [session.declare_subscriber(keys.ALL_DETECTIONS, handler("det", wire.Detections)),
                session.declare_subscriber(keys.ALL_JOB_STATUS, handler("job", wire.JobStatus)),
                session.declare_subscriber(keys.ALL_ADAPTER_CHAMPION, handler("champion", wire.ChampionAnnouncement))]
        print("observing", flush=True)
        while not stop.wait(0.5):
            pass
        for s in subs:
            s.undeclare()
    out.close()
    return 0


FIELDS = {"det": ("robot_id", "frame_index", "mode", "tasknet_error", "adapter_version", "stamp"),
          "job": ("robot_id", "job_id", "state", "outcome", "version", "error"),
          "champion": ("robot_id", "version")}

if __name__ == "__main__":
    raise SystemExit(main())
