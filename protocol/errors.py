"""The one exception that decoding and validation raise."""

from __future__ import annotations


class ProtocolError(ValueError):
    """A message that is not valid protocol v1.

    Parameters
    ----------
    field : str
        Dotted path of the offending field (``"idx.contrast"``, ``"data"``, ``"<message>"`` for the
        envelope).
    reason : str
        What was wrong, in words a scanner-adapter author can act on.
    """

    def __init__(self, field: str, reason: str):
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")
