"""The benchmark: every row of a config trained and tested under one protocol (``benchmark``)."""
