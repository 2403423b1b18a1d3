"""Registry operations run inside the netns test's cloud namespace (where PostgreSQL listens):
``requeue URL ROBOT`` enqueues a copy of the robot's newest job (the same stored upload), as an
operator re-running an adaptation would, and prints its id. ``python -m tests.netns.cloud_ops``."""
from __future__ import annotations

import sys

from adapter_registry.opening import open_store


def main() -> int:
    verb, url, robot = sys.argv[1:4]
    if verb != "requeue":
        print(f"unknown verb {verb!r}", file=sys.stderr)
        return 2
    with open_store(url, "registry") as store:
        [last] = store.jobs.list(robot_id=robot, page_size=1).items
        print(store.jobs.enqueue(robot, dict(last.payload)).id, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
