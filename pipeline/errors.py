"""The pipeline's exit codes and error types: one place, so the CLI, the stages and the docs agree.

A run ends with exactly one of these codes. ``OK`` is only returned when every row written is
``ok`` or excluded by a documented rule (see ``pipeline/energy/cycle.py``); any doubt about a
result is a non-zero code.
"""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    #: Every row written is ``ok`` or excluded by a documented rule (``pipeline/energy/cycle.py``).
    OK = 0
    #: Unexpected internal error (a bug): a traceback is printed with ``--debug``.
    INTERNAL = 1
    #: Bad input (workflow file, override, CLI flag, output folder, input data): nothing was written.
    INPUT = 2
    #: The run finished, but some rows are ``failed: ...`` (or a scenario had collisions); what
    #: succeeded was written.
    ROWS_FAILED = 3
    #: An FMU failed its load / reference-cycle check; nothing was evaluated.
    FMU_CHECK = 4
    #: Existing results in ``--out`` were made under other settings (stale); nothing was written.
    STALE = 5
    #: Another run holds the output folder's lock.
    LOCKED = 6
    #: A stored partition failed its checksum or could not be read: it was moved to
    #: ``<out>/quarantine/``; the next run recomputes it.
    CORRUPT = 7
    #: Interrupted (Ctrl-C / SIGTERM); finished work is kept for the resume.
    INTERRUPTED = 130


class PipelineError(RuntimeError):
    """An error the user can act on: printed as one line, mapped to ``exit_code``."""

    exit_code: ExitCode = ExitCode.INTERNAL


class InputError(PipelineError, ValueError):
    """Bad input (file, key, flag, data): the message names it and says what is allowed."""

    exit_code = ExitCode.INPUT


class StaleError(PipelineError):
    """Results in the output folder were made under other settings than this run's."""

    exit_code = ExitCode.STALE


class LockedError(PipelineError):
    """The output folder is in use by another run."""

    exit_code = ExitCode.LOCKED


class FmuCheckError(PipelineError):
    """An FMU does not load or does not reproduce its reference results."""

    exit_code = ExitCode.FMU_CHECK


class CorruptPartitionError(PipelineError):
    """A stored Parquet file is damaged (page checksum, footer); it has been moved aside.

    ``args`` are ``(path, reason, moved_to)`` so the error survives pickling from a dask
    worker (the driver quarantines what a worker found)."""

    exit_code = ExitCode.CORRUPT

    def __init__(self, path, reason: str, moved_to=None):
        super().__init__(str(path), reason, None if moved_to is None else str(moved_to))

    @property
    def path(self) -> str:
        return self.args[0]

    def __str__(self) -> str:
        path, reason, moved = self.args
        where = f"; moved to {moved}" if moved else ""
        return (f"{path}: corrupt Parquet file ({reason}){where}; "
                f"run the same command again to recompute it")


class ConfigError(InputError):
    """A workflow file (or override) is invalid; the message names file, key and rule."""


class PowertrainError(ConfigError):
    """A ``[powertrains.*]`` table or its FMU does not fit (a ConfigError: exit code 2)."""


class RemoteError(PipelineError):
    """A remote ``--out`` (an fsspec URL, pipeline/remote.py) cannot be listed, read or written;
    the message names the URL and the cause. Exit 2, as for a local folder that cannot be
    written; checked before any scenario runs, and again by every upload."""

    exit_code = ExitCode.INPUT


class TraceError(InputError):
    """A trace file is unusable; the message names file, vehicle and column."""


class FmuRunError(RuntimeError):
    """An FMI call failed; the message includes what the FMU logged."""


class FmuBuildError(RuntimeError):
    """The C compiler or the packaging step failed."""


class BuildError(RuntimeError):
    """The compiled MPC backend cannot be built here (no compiler, no OSQP sources, ...)."""


class ControllerError(PipelineError):
    """A user CAV controller (``[controllers.<name>]``) raised or returned a non-finite command
    during a run: a bug in the controller, not bad input (exit 1, traceback with ``--debug``)."""
