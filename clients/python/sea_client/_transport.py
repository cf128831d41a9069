"""What the sync and async gRPC clients share: channel settings, credentials, the retry
policy and the server check."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Sequence

import grpc

from ._convert import API_VERSION
from ._errors import IncompatibleServer, SeaError
from ._types import ServerInfo

Pem = bytes | str | os.PathLike | None

# Heatmaps at the image size (`heatmap=raw`, `heatmaps=all`) exceed grpcio's 4 MiB default
# (64 MiB, as the Rust client; the server's own limit, --grpc-max-message-bytes, is 16 MiB
# by default). Pings every 30 s find a server
# that vanished under an open stream, which has no deadline.
CHANNEL_OPTIONS: list[tuple[str, Any]] = [
    ("grpc.max_receive_message_length", 64 * 1024 * 1024),
    ("grpc.max_send_message_length", 64 * 1024 * 1024),
    ("grpc.keepalive_time_ms", 30_000),
    ("grpc.keepalive_timeout_ms", 10_000),
]


def _pem(value: Pem) -> bytes | None:
    """PEM bytes as given, or read from a path."""
    if value is None or isinstance(value, bytes):
        return value
    return Path(value).read_bytes()


class Settings:
    """The constructor arguments of Client and AsyncClient, checked."""

    def __init__(self, target: str, *, api_key: str | None, tls: bool, root_certificates: Pem,
                 certificate_chain: Pem, private_key: Pem, timeout: float | None, retries: int,
                 channel_options: Sequence[tuple[str, Any]]):
        for scheme, secure in (("https://", True), ("http://", False), ("grpc://", False), ("grpcs://", True)):
            if target.startswith(scheme):
                target, tls = target[len(scheme):], tls or secure
                break
        self.target = target.rstrip("/")
        if (certificate_chain is None) != (private_key is None):
            raise ValueError("certificate_chain and private_key go together (the client certificate of mTLS)")
        self.tls = tls or root_certificates is not None or certificate_chain is not None
        self.credentials = grpc.ssl_channel_credentials(
            root_certificates=_pem(root_certificates), private_key=_pem(private_key),
            certificate_chain=_pem(certificate_chain)) if self.tls else None
        self.metadata: tuple[tuple[str, str], ...] = (("authorization", f"Bearer {api_key}"),) if api_key else ()
        if retries < 0:
            raise ValueError("retries must be >= 0")
        self.timeout = timeout
        self.retries = retries
        self.options = CHANNEL_OPTIONS + list(channel_options)

    def deadline(self, timeout: float | None) -> float | None:
        """The monotonic deadline of a call given `timeout` (None: the client's)."""
        t = self.timeout if timeout is None else timeout
        return None if t is None else time.monotonic() + t

    def retry_delay(self, err: SeaError, attempt: int, deadline: float | None) -> float | None:
        return retry_delay(err, attempt, self.retries, deadline)


def retry_delay(err: SeaError, attempt: int, retries: int, deadline: float | None) -> float | None:
    """Seconds to wait before retrying after `err` on attempt `attempt` (0-based), or None to
    give up: only UNAVAILABLE (HTTP 503) is retried, after the server's retry-after (else
    0.1 s · 2^attempt up to 2 s), and never when the wait would pass the deadline."""
    if err.status not in ("UNAVAILABLE", 503) or attempt >= retries:
        return None
    delay = err.retry_after if err.retry_after is not None else min(0.1 * 2 ** attempt, 2.0)
    if deadline is not None and time.monotonic() + delay >= deadline:
        return None
    return delay


def remaining(deadline: float | None) -> float | None:
    return None if deadline is None else max(deadline - time.monotonic(), 0.0)


def check_server(info: ServerInfo) -> ServerInfo:
    """`info`, or IncompatibleServer when it does not speak sea.v1."""
    if API_VERSION not in info.api_versions:
        speaks = ", ".join(info.api_versions) or "no API version"
        raise IncompatibleServer(
            "incompatible",
            f"{info.name or 'the server'} {info.version} speaks {speaks}; this client speaks {API_VERSION}")
    return info


def unimplemented(err: SeaError) -> IncompatibleServer:
    return IncompatibleServer(
        "incompatible",
        f"the server does not implement GetServer ({err.message}); this client speaks {API_VERSION}",
        err.status)
