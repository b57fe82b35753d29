"""Errors a user can act on.

Every problem with the user's input (a wrong path, a corrupt DICOM, a malformed file, a missing
device or SDK) is raised as :class:`LpguideError` with a one-line message that names the thing and
the problem. The CLI prints that line and exits non-zero, without a traceback.
"""

from __future__ import annotations

from pathlib import Path


class LpguideError(Exception):
    """A problem the user can fix; ``str(err)`` is one line naming the thing and the problem."""

    exit_code = 1

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


class InputError(LpguideError):
    """Bad input data: a file or folder that is missing, unreadable or inconsistent."""

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


class UsageError(LpguideError):
    """A bad argument or option value (exit code 2, like argparse)."""

    exit_code = 2


class MissingDependencyError(LpguideError):
    """An optional backend (SDK, device library) is not installed; the message says what to install."""
