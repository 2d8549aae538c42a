"""Errors that the CLI turns into one clear line and an exit code (no traceback unless --debug)."""

from __future__ import annotations

EXIT_PROCESSING = 1
EXIT_USAGE = 2


class OrchardError(Exception):
    """Base class: ``str(err)`` is the one line shown to the user; ``exit_code`` is the process status."""

    exit_code = EXIT_PROCESSING

    def __init__(self, message: str, hint: str | None = None) -> None:
        self.message = message
        self.hint = hint
        super().__init__(message if not hint else f"{message} — {hint}")


class InputError(OrchardError):
    """Bad input or usage: missing/corrupt files, wrong fields, absurd options (exit code 2)."""

    exit_code = EXIT_USAGE


class ProcessingError(OrchardError):
    """A processing step failed on valid input (exit code 1)."""

    exit_code = EXIT_PROCESSING


class WorkspaceLockedError(OrchardError):
    """Another live process holds the workspace lock (exit code 2)."""

    exit_code = EXIT_USAGE
