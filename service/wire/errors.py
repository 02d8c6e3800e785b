"""The refusal every layer raises: an HTTP status and the wire's one error body.

`{"error": {"code", "message", "field"}}` with the status beside it, the same over HTTP and
zenoh (docs/design.md, "The wire protocol"); a refused request changes no state.
"""

from __future__ import annotations

from typing import Any


class ProtocolError(Exception):
    """A request the service refuses; carries the HTTP status and the error body's fields."""

    def __init__(self, status: int, code: str, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.field = field

    def body(self) -> dict[str, Any]:
        return {"error": {"code": self.code, "message": self.message, "field": self.field}}


def too_large(limit: int, size: int | None = None) -> ProtocolError:
    """413 `too_large`: a body past `limit` bytes, with its size when it is known (declared, or
    read whole), worded once for every face and for the decoder."""
    if size is None:
        return ProtocolError(413, "too_large", f"body exceeds {limit} bytes")
    return ProtocolError(413, "too_large", f"body of {size} bytes exceeds {limit}")
