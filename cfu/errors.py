"""Typed errors of the library: a user's input is wrong (a file, a setting, a data set).

Library code raises these (never ``SystemExit``); the command-line shims turn them into a message
and exit status 2. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

__all__ = ["UserError", "DatasetError", "TrainingError", "EvaluationError"]


class UserError(ValueError):
    """The input is wrong; the message names what and where."""


class DatasetError(UserError):
    """A data set cannot be built or read (another build's folder, a missing source)."""


class TrainingError(UserError):
    """Training cannot start (another run's folder, an unknown preset, incompatible data sets)."""


class EvaluationError(UserError):
    """An evaluation cannot run (no model, a map without tasks)."""
