"""Errors of the dataset store."""
from __future__ import annotations


class StoreError(RuntimeError):
    """A dataset directory that is missing, foreign, corrupt, or used against its contract."""


class EpisodeValidationError(StoreError, ValueError):
    """An episode (or derived arrays) refused before anything is written.

    ``episode`` and ``field`` name what was wrong; the message says what was expected.
    """

    def __init__(self, episode: str, field: str, message: str):
        self.episode = episode
        self.field = field
        super().__init__(f"episode {episode}: field {field!r}: {message}")
