"""The synchronous gRPC client (grpcio)."""

from __future__ import annotations

import time
from typing import Any, Iterable, Iterator, Sequence

import grpc

from . import _convert as conv
from ._errors import SeaError, from_rpc_error
from ._transport import Pem, Settings, check_server, remaining, unimplemented
from ._types import Answer, Frame, Image, ModelInfo, ModelVersion, PixelFormat, ServerInfo, StreamAnswer


class Client:
    """A sea-serve gRPC client. On construction it asks the server what it speaks
    (GetServer) and raises IncompatibleServer unless that includes sea.v1.

    `timeout` is the default deadline of each unary call in seconds, covering its retries
    (None: no deadline); unary calls retry UNAVAILABLE up to `retries` times. `tls` (or any
    certificate) makes the channel secure: `root_certificates` to trust, and
    `certificate_chain` + `private_key` for a client certificate (mTLS), as PEM bytes or
    file paths. `api_key` is sent as `authorization: Bearer <key>`."""

    def __init__(self, target: str = "127.0.0.1:50051", *, api_key: str | None = None, tls: bool = False,
                 root_certificates: Pem = None, certificate_chain: Pem = None, private_key: Pem = None,
                 timeout: float | None = 10.0, retries: int = 3,
                 channel_options: Sequence[tuple[str, Any]] = ()):
        self._s = Settings(target, api_key=api_key, tls=tls, root_certificates=root_certificates,
                           certificate_chain=certificate_chain, private_key=private_key, timeout=timeout,
                           retries=retries, channel_options=channel_options)
        if self._s.credentials is not None:
            self.channel = grpc.secure_channel(self._s.target, self._s.credentials, options=self._s.options)
        else:
            self.channel = grpc.insecure_channel(self._s.target, options=self._s.options)
        self._stub = conv.pb_grpc.AffordanceStub(self.channel)
        try:
            self.server_info = self.server()
        except BaseException:
            self.channel.close()
            raise

    # -- calls -------------------------------------------------------------------------

    def predict(self, image: Image, *, pixel_format: PixelFormat | None = None, timeout: float | None = None,
                top_k: int | None = None, threshold: float | None = None, heatmap: str | None = None,
                heatmaps: str | None = None, heatmap_size: str | None = None, action: str | None = None,
                object: str | None = None, text: str | None = None, ranking: str | None = None,
                model: str | None = None, version: str | None = None,
                priority: int | None = None) -> Answer:
        """Ranked intentions and heatmaps for one image (encoded bytes, a path, a PIL image, a
        numpy uint8 array — `pixel_format="bgr8"` for OpenCV frames — or a RawImage)."""
        opts = conv.Options.of(dict(
            top_k=top_k, threshold=threshold, heatmap=heatmap, heatmaps=heatmaps, heatmap_size=heatmap_size,
            action=action, object=object, text=text, ranking=ranking, model=model, version=version,
            priority=priority))
        request = conv.predict_request(image, opts, pixel_format=pixel_format)
        return conv.answer_from_pb(self._unary(self._stub.Predict, request, timeout))

    def stream(self, frames: Iterable[Image | Frame], *, latest_only: bool = False, max_age_ms: int | None = None,
               pixel_format: PixelFormat | None = None, timeout: float | None = None,
               **options: Any) -> Iterator[StreamAnswer]:
        """Streams `frames` (images or Frames) on one PredictStream call and yields their
        answers in order. A frame the server refuses comes back with `error` set (`stale`,
        `superseded`, ...); the stream goes on. `options` are predict's; `timeout` bounds the
        whole stream (default: none). Closing the iterator cancels the call."""
        opts = conv.Options.of(options)
        requests = _Requests(conv.stream_request(i, f, opts, pixel_format=pixel_format, latest_only=latest_only,
                                                 max_age_ms=max_age_ms) for i, f in enumerate(frames))
        # A generator: the call starts when the answers are first asked for, and leaving the
        # loop (or dropping the iterator) cancels it.
        call = self._stub.PredictStream(requests, timeout=timeout, metadata=self._s.metadata)
        yield from self._answers(call, requests)

    @staticmethod
    def _answers(call: Any, requests: _Requests) -> Iterator[StreamAnswer]:
        try:
            for r in call:
                yield conv.stream_answer(r)
        except grpc.RpcError as e:
            if requests.error is not None:
                raise requests.error from None
            raise from_rpc_error(e) from None
        finally:
            call.cancel()
        if requests.error is not None:
            raise requests.error

    def model(self, name: str | None = None, version: str | None = None, *, timeout: float | None = None) -> ModelInfo:
        """The model `name` (default: the server's default model) and its vocabularies."""
        request = conv.pb.GetModelRequest(model_name=name or "", model_version=version or "")
        return conv.model_from_pb(self._unary(self._stub.GetModel, request, timeout))

    def models(self, *, timeout: float | None = None) -> list[ModelVersion]:
        """Every model version the server has, with its state."""
        return conv.models_from_pb(self._unary(self._stub.ListModels, conv.pb.ListModelsRequest(), timeout))

    def server(self, *, timeout: float | None = None) -> ServerInfo:
        """The server's name, version and API versions (IncompatibleServer without sea.v1)."""
        try:
            info = self._unary(self._stub.GetServer, conv.pb.GetServerRequest(), timeout)
        except SeaError as e:
            if e.status == "UNIMPLEMENTED":
                raise unimplemented(e) from None
            raise
        return check_server(conv.server_from_pb(info))

    def _unary(self, rpc: Any, request: Any, timeout: float | None) -> Any:
        deadline = self._s.deadline(timeout)
        attempt = 0
        while True:
            try:
                return rpc(request, timeout=remaining(deadline), metadata=self._s.metadata)
            except grpc.RpcError as e:
                err = from_rpc_error(e)
            delay = self._s.retry_delay(err, attempt, deadline)
            if delay is None:
                raise err
            time.sleep(delay)
            attempt += 1

    # -- lifetime ------------------------------------------------------------------------

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client({self._s.target!r})"


class _Requests:
    """The request iterator of a stream: an exception raised while reading or converting the
    caller's frames ends the request side and is re-raised to the caller after the answers of
    the frames before it (instead of grpcio logging it and cancelling the call)."""

    def __init__(self, requests: Iterator[Any]):
        self._requests = requests
        self.error: BaseException | None = None

    def __iter__(self) -> _Requests:
        return self

    def __next__(self) -> Any:
        if self.error is not None:
            raise StopIteration
        try:
            return next(self._requests)
        except StopIteration:
            raise
        except BaseException as e:  # noqa: BLE001 - handed back to the caller's thread
            self.error = e
            raise StopIteration from None
