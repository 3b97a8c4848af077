"""REST batch jobs of the offline EMD stabilizer (docs/API.md, "Jobs").

- :mod:`.models`: the job, its options (a validated subset of ``EmdConfig``) and states;
- :mod:`.paths`: confinement of client-named paths to the recordings folder;
- :mod:`.store`: the persisted job list (atomic JSON);
- :mod:`.runner`: one job's work (``service.media.emd_file``), in a thread or a child;
- :mod:`.manager`: the bounded worker pool, restart policy and cancellation.
"""

from service.jobs.manager import JobManager, JobsConfig
from service.jobs.models import (
    Job,
    JobConflictError,
    JobError,
    JobInputMissingError,
    JobNotFoundError,
    JobOptions,
    JobPathError,
    JobRequest,
    JobResult,
    JobState,
    JobsUnavailableError,
)
from service.jobs.store import JobStore, JobStoreError, JsonJobStore, MemoryJobStore

__all__ = [
    "Job",
    "JobConflictError",
    "JobError",
    "JobInputMissingError",
    "JobManager",
    "JobNotFoundError",
    "JobOptions",
    "JobPathError",
    "JobRequest",
    "JobResult",
    "JobState",
    "JobStore",
    "JobStoreError",
    "JobsConfig",
    "JobsUnavailableError",
    "JsonJobStore",
    "MemoryJobStore",
]
