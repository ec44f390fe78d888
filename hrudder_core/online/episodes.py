"""Input checks and the bookkeeping of episodes in flight (torch-free).

:class:`InvalidInput` lives here so that the torch-free readers of recorded
runs (topic packing, ``bag info``, ``bag to-dataset``) can raise and catch it
without importing the model code.
"""

from __future__ import annotations


class InvalidInput(ValueError):
    """Bad input; ``reason`` is a short code (counted in diagnostics)."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason
