"""The one exception family of slamkit: every error a user can cause is one of these.

Messages say what was wrong, where (file, byte offset, topic, frame index) and what to do;
the CLI turns each kind into an exit code and never shows a traceback for them.
"""

from __future__ import annotations

INTERNAL_ERROR_EXIT = 70  # EX_SOFTWARE: a fault of slamkit's own, not of its input


class SlamkitError(Exception):
    """Base of every error slamkit raises on purpose."""

    exit_code = 1


class BadLogError(SlamkitError):
    """The log file is missing, unreadable, corrupt or not of a supported format."""

    exit_code = 3


class BadConfigError(SlamkitError):
    """A config file, key, value or command-line choice is wrong."""

    exit_code = 2


class BadDataError(SlamkitError):
    """A message decoded but its content is unusable (wrong shape, unknown encoding, ...)."""

    exit_code = 4


class EstimationError(SlamkitError):
    """An estimator failed numerically or lost track and could not recover."""

    exit_code = 5
