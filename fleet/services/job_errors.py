"""What a robot is told when its job fails: a code and a one-line reason, never a traceback or a
server path.

The worker records ``"<code>: <reason>"`` as the first line of the job's error in the registry,
the exception and its traceback below it (for operators: ``fleet registry`` shows the job); the
JobStatus and JobList a robot gets carry only that first line (``for_robot``), checked again
here so that an error written any other way (an older worker, the job queue itself) is reduced
to a code and a reason too.

Codes: ``bad_upload`` (the stored upload cannot be read as samples), ``bad_samples`` (too few or
unusable samples for adaptation), ``tasknet_unavailable`` (no responder answered), ``tasknet_refused``
(a responder refused an image), ``worker_stopped`` (queued again), ``internal`` (anything else:
the reason says only that, details in the worker's log).
"""
from __future__ import annotations

import re

from cloud_tasknet.client import NoResponderError, TaskNetError
from fleet.services.upload_blobs import UploadBlobError
from perception_common.safe_text import printable
from perception_common.samples import SampleError

__all__ = ["JOB_ERROR_CODES", "MAX_REASON_CHARS", "INTERNAL_REASON", "job_error", "registry_error", "for_robot"]

JOB_ERROR_CODES = ("bad_upload", "bad_samples", "tasknet_unavailable", "tasknet_refused", "worker_stopped", "internal")
MAX_REASON_CHARS = 200
INTERNAL_REASON = "the worker failed on this job (details in the fleet's logs)"
_FIRST_LINE = re.compile(r"^([a-z_]+): (.*)$")
# Anything that looks like a file system path: two or more /-separated parts, or a drive letter.
_PATH = re.compile(r"(?:[A-Za-z]:)?(?:[\\/][^\s\\/'\"]+){2,}[\\/]?")


def _reason(text: str) -> str:
    line = " ".join(str(text).split())  # one line
    line = printable(_PATH.sub("<path>", line))
    return line if len(line) <= MAX_REASON_CHARS else line[: MAX_REASON_CHARS - 3] + "..."


def job_error(exc: BaseException) -> tuple[str, str]:
    """(code, one-line reason) of the exception a job failed with."""
    if isinstance(exc, NoResponderError) or (isinstance(exc, TaskNetError) and exc.code in ("timeout", "no_reply", "busy")):
        return "tasknet_unavailable", _reason(f"no TaskNet responder answered: {exc}")
    if isinstance(exc, TaskNetError):
        return "tasknet_refused", _reason(f"the TaskNet refused an image ({exc.code}): {exc}")
    if isinstance(exc, UploadBlobError):
        return "bad_upload", _reason(str(exc))
    if isinstance(exc, SampleError):
        return "bad_samples", _reason(str(exc))
    return "internal", INTERNAL_REASON


def registry_error(code: str, reason: str, detail: str) -> str:
    """The job's error as the registry keeps it: the robot's line, then the operators' detail."""
    return f"{code}: {reason}\n{detail}"[:8000]


def for_robot(error: str | None) -> str | None:
    """A job's recorded error -> what the robot is sent: ``"<code>: <reason>"`` on one line."""
    if not error:
        return None
    first = str(error).split("\n", 1)[0]
    m = _FIRST_LINE.match(first)
    if m is None or m.group(1) not in JOB_ERROR_CODES:
        return f"internal: {INTERNAL_REASON}"
    code, reason = m.groups()
    return f"{code}: {_reason(reason) if code != 'internal' else INTERNAL_REASON}"
