"""Registry errors. Each carries the stable CLI exit code it maps to, so the CLI never has to
guess: 1 runtime failure, 2 bad input, 3 not found, 4 corrupt or missing artifact, 5 conflict
(the request is valid but the current state does not allow it)."""
from __future__ import annotations

__all__ = ["RegistryError", "RegistryBusy", "InvalidInput", "InvalidArtifact", "NotFound", "UnknownRobot",
           "UnknownVersion", "UnknownAlias", "UnknownBaseModel", "UnknownJob", "Conflict",
           "NothingToRollback", "ChecksumMismatch", "JobStateError", "LeaseLost", "JobCancelled",
           "ArtifactCorruptError", "ArtifactMissingError", "EXIT_OK", "EXIT_FAILURE", "EXIT_USAGE",
           "EXIT_NOT_FOUND", "EXIT_CORRUPT", "EXIT_CONFLICT"]

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_NOT_FOUND = 3
EXIT_CORRUPT = 4
EXIT_CONFLICT = 5


class RegistryError(Exception):
    """Base class of every error the registry raises on purpose."""

    exit_code = EXIT_FAILURE


class RegistryBusy(RegistryError):
    """The database stayed write-locked longer than the busy timeout (30 s)."""


class InvalidInput(RegistryError, ValueError):
    """A malformed reference, robot id, alias name, metrics object or artifact."""

    exit_code = EXIT_USAGE


class InvalidArtifact(InvalidInput):
    """The bytes offered for registration are not a safetensors file."""


class NotFound(RegistryError, LookupError):
    exit_code = EXIT_NOT_FOUND


class UnknownRobot(NotFound):
    def __init__(self, robot_id: str):
        super().__init__(f"unknown robot {robot_id!r}")
        self.robot_id = robot_id


class UnknownVersion(NotFound):
    def __init__(self, robot_id: str, version: int):
        super().__init__(f"robot {robot_id!r} has no adapter version {version}")
        self.robot_id, self.version = robot_id, version


class UnknownAlias(NotFound):
    def __init__(self, robot_id: str, alias: str):
        super().__init__(f"robot {robot_id!r} has no alias {alias!r}")
        self.robot_id, self.alias = robot_id, alias


class UnknownBaseModel(NotFound):
    def __init__(self, base_model_id: int):
        super().__init__(f"unknown base model id {base_model_id}")
        self.base_model_id = base_model_id


class UnknownJob(NotFound):
    def __init__(self, job_id: int):
        super().__init__(f"unknown job {job_id}")
        self.job_id = job_id


class Conflict(RegistryError):
    exit_code = EXIT_CONFLICT


class NothingToRollback(Conflict):
    def __init__(self, robot_id: str, alias: str):
        super().__init__(f"robot {robot_id!r}: alias {alias!r} has no earlier version to roll back to")
        self.robot_id, self.alias = robot_id, alias


class ChecksumMismatch(Conflict):
    """A base model (kind, name, version) was registered before with a different checksum."""


class JobStateError(Conflict):
    """The job is not in a state that allows the requested transition."""


class LeaseLost(JobStateError):
    """The worker no longer holds the job: its lease expired and another worker took it, or it
    finished. The worker must stop and must not report a result."""


class JobCancelled(LeaseLost):
    """The job was cancelled while the worker ran it."""


class ArtifactCorruptError(RegistryError):
    """An artifact's bytes do not hash to the sha256 recorded for them."""

    exit_code = EXIT_CORRUPT

    def __init__(self, sha256: str, detail: str):
        super().__init__(f"artifact {sha256}: {detail}")
        self.sha256 = sha256


class ArtifactMissingError(ArtifactCorruptError):
    """The artifact recorded for a version is not in the artifact store."""
