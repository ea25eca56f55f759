"""The one exception type for bad input data, so the CLI can show it as a message instead of a traceback."""


class DatasetError(ValueError):
    """A dataset file or argument is missing, malformed or inconsistent.

    The message always names the file or argument, the bad value and what would be right.
    """
