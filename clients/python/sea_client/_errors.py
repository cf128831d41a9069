"""The one exception of the client, and how gRPC and HTTP failures become it."""

from __future__ import annotations

import math
from typing import Any, Iterable

import grpc

# gRPC statuses without a `sea-error-code` (from the transport, a proxy or the client's own
# deadline): their client-side codes, the Rust client's too; any other is "transport".
_TRANSPORT_CODES = {
    grpc.StatusCode.DEADLINE_EXCEEDED: "deadline_exceeded",
    grpc.StatusCode.UNAUTHENTICATED: "unauthorized",
    grpc.StatusCode.UNIMPLEMENTED: "unimplemented",
}


class SeaError(Exception):
    """A failed call. `code` is the server's machine code (`undecodable_image`,
    `unknown_label`, `overloaded`, `unauthorized`, `stale`, ...) or, when the server gave
    none, "transport" (connection, proxy or protocol failure), "deadline_exceeded",
    "unauthorized" or "unimplemented" by the gRPC status; `status` is the gRPC status
    name ("INVALID_ARGUMENT") or the HTTP status (400); `retry_after` the seconds the server
    asked to wait before retrying."""

    def __init__(self, code: str, message: str, status: str | int | None = None,
                 retry_after: float | None = None):
        super().__init__(f"{code}: {message}" if message else code)
        self.code = code
        self.message = message
        self.status = status
        self.retry_after = retry_after

    def __repr__(self) -> str:
        return f"{type(self).__name__}(code={self.code!r}, status={self.status!r}, message={self.message!r})"

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (self.code, self.message, self.status, self.retry_after))


class IncompatibleServer(SeaError):
    """The server does not speak the API version this client does (sea.v1)."""


def _seconds(value: str | bytes | None) -> float | None:
    if value is None:
        return None
    try:
        s = float(value.decode() if isinstance(value, bytes) else value)
    except ValueError:
        return None
    return s if math.isfinite(s) and s >= 0 else None


def _metadata(pairs: Iterable[tuple[str, Any]] | None) -> dict[str, Any]:
    return {k.lower(): v for k, v in (pairs or ())}


def from_grpc(code: grpc.StatusCode | None, details: str | None,
              trailing: Iterable[tuple[str, Any]] | None) -> SeaError:
    """A SeaError of a failed gRPC call (its status, details and trailing metadata)."""
    md = _metadata(trailing)
    sea_code = md.get("sea-error-code")
    if isinstance(sea_code, bytes):
        sea_code = sea_code.decode()
    if not sea_code:
        sea_code = _TRANSPORT_CODES.get(code, "transport") if code is not None else "transport"
    return SeaError(sea_code, details or "", code.name if code is not None else None, _seconds(md.get("retry-after")))


def from_rpc_error(e: grpc.RpcError) -> SeaError:
    """A SeaError of a grpc.RpcError (sync or aio call)."""
    code = e.code() if hasattr(e, "code") else None
    details = e.details() if hasattr(e, "details") else str(e)
    trailing = e.trailing_metadata() if hasattr(e, "trailing_metadata") else None
    return from_grpc(code, details, trailing)


def from_http(status: int, body: Any, retry_after: str | None) -> SeaError:
    """A SeaError of a failed HTTP answer: the JSON `error.code`, the status and Retry-After."""
    err = body.get("error") if isinstance(body, dict) else None
    if isinstance(err, dict):
        code, message = str(err.get("code") or "transport"), str(err.get("message") or "")
    else:
        code, message = "transport", f"HTTP {status}" + (f": {err}" if err else "")
    return SeaError(code, message, status, _seconds(retry_after))
