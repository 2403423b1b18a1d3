"""Clean messages both ways (issue #21): a robot is told a job's failure as a code and one line,
never the traceback or a server path (the registry keeps the full text for operators); strings a
robot chooses are checked at the border and escaped in every CLI line that shows them
(perception_common/safe_text.py, fleet/services/job_errors.py)."""
from __future__ import annotations

import json
import threading
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import wait_for_token

from adapter_registry.opening import open_store
from cloud_tasknet.client import NoResponderError
from fleet.cli.main import main
from fleet.services.job_errors import for_robot, job_error
from fleet.services.orchestrator import Orchestrator, OrchestratorConfig, job_status_message
from fleet.services.registry_access import open_registry
from fleet.services.upload_blobs import store_upload
from fleet.services.uploads import UploadRefused, UploadStore
from fleet.services.worker import Worker, WorkerConfig
from perception_common.safe_text import TextError, check_meta, check_text, printable
from perception_common.samples import Sample, SampleError, write_coco
from perception_common.transport import keys, wire
from perception_common.transport.bundle import bundle_from_files
from robot_agent.onboarding import OnboardingClient, OnboardingError

HOSTILE = "e1\x1b[2J\x1b[31mPWNED\nrobot r2: champion v9 \u2028ok"
TRACEBACK = ('Traceback (most recent call last):\n  File "/srv/fleet/venv/lib/python3.11/site-packages/x.py", line 3\n'
             "OSError: [Errno 2] No such file: '/srv/fleet/data/uploads/r1/abc/images/1.png'")


def test_printable_escapes_every_control_character():
    assert printable("plain Zürich text") == "plain Zürich text"
    shown = printable(HOSTILE)
    assert shown.isprintable() and "\x1b" not in shown and "\n" not in shown
    assert shown == "e1\\x1b[2J\\x1b[31mPWNED\\nrobot r2: champion v9 \\u2028ok"


def test_robot_text_is_checked_at_the_border():
    assert check_text("e3_glass_office", "environment") == "e3_glass_office"
    for bad in (HOSTILE, "x" * 201, 7, "tab\there"):
        with pytest.raises(TextError) as e:
            check_text(bad, "environment")
        assert e.value.code == "bad_text" and "\x1b" not in str(e.value)
    assert check_meta({"environment": "e1", "n": 3}) == {"environment": "e1", "n": 3}
    for bad in ({"environment": HOSTILE}, {"k\n": "v"}, {"nested": {"a": 1}}, {str(i): i for i in range(65)}):
        with pytest.raises(TextError):
            check_meta(bad)


def test_an_upload_whose_manifest_meta_holds_escapes_is_refused(tmp_path):
    m, _ = bundle_from_files({"annotations.json": b"{}"}, "coco", meta={"environment": HOSTILE})
    with pytest.raises(UploadRefused) as e:
        UploadStore(tmp_path / "up", 64 << 20, 1).begin("r1", m)
    assert e.value.code == "bad_text"
    assert wire.decode(wire.encode(wire.UploadError(e.value.code, str(e.value)))).code == "bad_text"
    m, _ = bundle_from_files({"annotations.json": b"{}", "img\x1b[31m.png": b"x"}, "coco")
    with pytest.raises(UploadRefused) as e:
        UploadStore(tmp_path / "up2", 64 << 20, 1).begin("r1", m)
    assert e.value.code == "bad_text" and "file name" in str(e.value)


def test_registry_cli_escapes_robot_chosen_strings(tmp_path, capsys):
    """Finding: ``fleet registry show`` and ``robots list`` printed a robot's environment raw."""
    url, art = f"sqlite:///{tmp_path}/reg.db", tmp_path / "art"
    with open_store(url, art) as s:  # as stored before the border checked it, or by hand
        s.ensure_robot("r1", HOSTILE, {"note": HOSTILE})
    for args in (["show", "r1"], ["robots", "list"]):
        assert main(["registry", *args, "--db", url, "--artifacts", str(art)]) == 0
        out = capsys.readouterr().out
        assert "\x1b" not in out and "\u2028" not in out and "PWNED\\n" in out, args
        assert not any(line.startswith("robot r2") for line in out.splitlines()), args  # no forged line
    assert main(["registry", "show", "r1", "--json", "--db", url, "--artifacts", str(art)]) == 0
    assert json.loads(capsys.readouterr().out)["robot"]["environment"] == HOSTILE  # JSON escapes it itself


def test_a_robot_is_told_a_code_and_one_line_never_the_traceback():
    """Finding: a job's full traceback, with server paths, was sent in JobStatus / JobList."""
    job = SimpleNamespace(robot_id="r1", id=3, state="failed", progress=0.4, message="failed", worker_id="w1",
                          result=None, error=f"internal: {TRACEBACK}")
    sent = job_status_message(job).error
    assert sent == "internal: the worker failed on this job (details in the fleet's logs)"
    job.error = TRACEBACK  # an error recorded some other way: reduced all the same
    assert job_status_message(job).error.startswith("internal: ") and "/srv" not in job_status_message(job).error
    job.error = "bad_upload: upload file 'images/000001.png' has 3 bytes, the manifest says 9\n" + TRACEBACK
    assert job_status_message(job).error == "bad_upload: upload file 'images/000001.png' has 3 bytes, the manifest says 9"
    assert for_robot(None) is None
    code, reason = job_error(SampleError("images/1.png: box outside the /srv/fleet/x/y image"))
    assert code == "bad_samples" and "/srv" not in reason and "\n" not in reason
    assert job_error(NoResponderError("no TaskNet responder"))[0] == "tasknet_unavailable"
    assert job_error(OSError(2, "No such file", "/srv/fleet/data/x"))[0] == "internal"


class _NoTaskNet:
    def wait_for_responders(self, n, timeout_s):
        pass

    def close(self):
        pass


def test_a_failed_job_keeps_its_traceback_for_operators_only(tmp_path, migrated_registry, zenoh_session):
    store = open_registry(migrated_registry(tmp_path / "reg.db"), str(tmp_path / "art"))
    try:
        samples = [Sample(np.zeros((40, 40, 3), np.uint8), [[2, 2, 20, 30]], [0]) for _ in range(4)]
        write_coco(samples, tmp_path / "up")
        store.ensure_robot("r1")
        job = store.jobs.enqueue("r1", store_upload(store.artifacts, tmp_path / "up").payload(), max_attempts=1)

        def adapt(*_a, **_k):
            raise OSError(2, "No such file or directory", "/srv/fleet/weights/r2snet.safetensors")

        cfg = WorkerConfig(worker_id="w1", heartbeat_s=0.2, poll_s=0.1, max_jobs=1)
        worker = Worker(cfg, zenoh_session, store=store, tasknet=_NoTaskNet(), adapt_fn=adapt)
        published = []
        real_status = worker._status
        worker._status = lambda job, state, progress, message, **extra: (published.append(extra.get("error")),
                                                                       real_status(job, state, progress, message, **extra))
        worker.run(threading.Event())
        recorded = store.jobs.get(job.id)
        assert recorded.state == "failed" and "/srv/fleet/weights" in recorded.error and "Traceback" in recorded.error
        assert published[-1] == "internal: the worker failed on this job (details in the fleet's logs)"
        assert job_status_message(recorded).error == published[-1]
        worker.close()
    finally:
        store.close()


def test_the_orchestrator_refuses_an_environment_with_escapes(tmp_path, open_session, migrated_registry):
    cfg = OrchestratorConfig(registry_url=migrated_registry(tmp_path / "reg.db"), artifact_root=str(tmp_path / "art"),
                             upload_root=str(tmp_path / "up"), min_samples=4)
    o = Orchestrator(cfg, open_session()).start()
    try:
        client = open_session()
        wait_for_token(client, keys.ORCHESTRATOR_PRESENCE)
        samples = [Sample(np.zeros((40, 40, 3), np.uint8), [[2, 2, 20, 30]], [0]) for _ in range(4)]
        with pytest.raises(OnboardingError) as e:
            OnboardingClient(client, "r1").upload_samples(samples, environment=HOSTILE)
        assert e.value.code == "bad_text" and "\x1b" not in e.value.message
        with pytest.raises(LookupError):
            o.store.get_robot("r1")  # nothing registered
    finally:
        o.stop()
