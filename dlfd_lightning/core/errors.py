"""The exception types for a user's mistakes, so the CLI can show them as one paragraph instead of a traceback.

Every message names the file or argument, the bad value and what would be right.
"""

__all__ = ["CheckpointError", "DatasetError"]


class DatasetError(ValueError):
    """A dataset file or argument is missing, malformed or inconsistent."""


class CheckpointError(ValueError):
    """A checkpoint or weights file is missing, unreadable, of another format, or built for other data."""
