"""The asyncio gRPC client (grpc.aio): Client's API, awaited."""

from __future__ import annotations

import asyncio
from typing import Any, AsyncIterable, AsyncIterator, Iterable, Sequence

import grpc
import grpc.aio

from . import _convert as conv
from ._errors import SeaError, from_rpc_error
from ._transport import Pem, Settings, check_server, remaining, unimplemented
from ._types import Answer, Frame, Image, ModelInfo, ModelVersion, PixelFormat, ServerInfo, StreamAnswer


class AsyncClient:
    """Client on grpc.aio. Create it inside a running event loop; the server check
    (GetServer, IncompatibleServer without sea.v1) runs on `async with`, `await connect()`
    or the first call. Arguments as Client's."""

    def __init__(self, target: str = "127.0.0.1:50051", *, api_key: str | None = None, tls: bool = False,
                 root_certificates: Pem = None, certificate_chain: Pem = None, private_key: Pem = None,
                 timeout: float | None = 10.0, retries: int = 3,
                 channel_options: Sequence[tuple[str, Any]] = ()):
        self._s = Settings(target, api_key=api_key, tls=tls, root_certificates=root_certificates,
                           certificate_chain=certificate_chain, private_key=private_key, timeout=timeout,
                           retries=retries, channel_options=channel_options)
        if self._s.credentials is not None:
            self.channel = grpc.aio.secure_channel(self._s.target, self._s.credentials, options=self._s.options)
        else:
            self.channel = grpc.aio.insecure_channel(self._s.target, options=self._s.options)
        self._stub = conv.pb_grpc.AffordanceStub(self.channel)
        self.server_info: ServerInfo | None = None
        self._checked: asyncio.Lock | None = None

    async def connect(self, timeout: float | None = None) -> ServerInfo:
        """Checks the server once (later calls return what it said); `timeout` as a call's."""
        if self.server_info is None:
            if self._checked is None:
                self._checked = asyncio.Lock()
            async with self._checked:
                if self.server_info is None:
                    self.server_info = await self._server(timeout)
        return self.server_info

    # -- calls -------------------------------------------------------------------------

    async def predict(self, image: Image, *, pixel_format: PixelFormat | None = None,
                      timeout: float | None = None, top_k: int | None = None, threshold: float | None = None,
                      heatmap: str | None = None, heatmaps: str | None = None, heatmap_size: str | None = None,
                      action: str | None = None, object: str | None = None, text: str | None = None,
                      ranking: str | None = None, model: str | None = None, version: str | None = None,
                      priority: int | None = None) -> Answer:
        """As Client.predict."""
        opts = conv.Options.of(dict(
            top_k=top_k, threshold=threshold, heatmap=heatmap, heatmaps=heatmaps, heatmap_size=heatmap_size,
            action=action, object=object, text=text, ranking=ranking, model=model, version=version,
            priority=priority))
        request = conv.predict_request(image, opts, pixel_format=pixel_format)
        await self.connect(timeout)
        return conv.answer_from_pb(await self._unary(self._stub.Predict, request, timeout))

    async def stream(self, frames: AsyncIterable[Image | Frame] | Iterable[Image | Frame], *,
                     latest_only: bool = False, max_age_ms: int | None = None,
                     pixel_format: PixelFormat | None = None, timeout: float | None = None,
                     **options: Any) -> AsyncIterator[StreamAnswer]:
        """As Client.stream, for `async for`; `frames` may be a sync or an async iterable."""
        opts = conv.Options.of(options)
        await self.connect(timeout)
        failed: list[BaseException] = []

        async def requests() -> AsyncIterator[Any]:
            i = 0
            try:
                if hasattr(frames, "__aiter__"):
                    async for f in frames:  # type: ignore[union-attr]
                        yield conv.stream_request(i, f, opts, pixel_format=pixel_format, latest_only=latest_only,
                                                  max_age_ms=max_age_ms)
                        i += 1
                else:
                    for f in frames:  # type: ignore[union-attr]
                        yield conv.stream_request(i, f, opts, pixel_format=pixel_format, latest_only=latest_only,
                                                  max_age_ms=max_age_ms)
                        i += 1
            except Exception as e:  # noqa: BLE001 - re-raised to the caller after the answers before it
                failed.append(e)

        call = self._stub.PredictStream(requests(), timeout=timeout, metadata=self._s.metadata)
        try:
            async for r in call:
                yield conv.stream_answer(r)
        except grpc.RpcError as e:
            if failed:
                raise failed[0] from None
            raise from_rpc_error(e) from None
        finally:
            call.cancel()
        if failed:
            raise failed[0]

    async def model(self, name: str | None = None, version: str | None = None, *,
                    timeout: float | None = None) -> ModelInfo:
        await self.connect(timeout)
        request = conv.pb.GetModelRequest(model_name=name or "", model_version=version or "")
        return conv.model_from_pb(await self._unary(self._stub.GetModel, request, timeout))

    async def models(self, *, timeout: float | None = None) -> list[ModelVersion]:
        await self.connect(timeout)
        return conv.models_from_pb(await self._unary(self._stub.ListModels, conv.pb.ListModelsRequest(), timeout))

    async def server(self, *, timeout: float | None = None) -> ServerInfo:
        return await self._server(timeout)

    async def _server(self, timeout: float | None) -> ServerInfo:
        try:
            info = await self._unary(self._stub.GetServer, conv.pb.GetServerRequest(), timeout)
        except SeaError as e:
            if e.status == "UNIMPLEMENTED":
                raise unimplemented(e) from None
            raise
        return check_server(conv.server_from_pb(info))

    async def _unary(self, rpc: Any, request: Any, timeout: float | None) -> Any:
        deadline = self._s.deadline(timeout)
        attempt = 0
        while True:
            try:
                return await rpc(request, timeout=remaining(deadline), metadata=self._s.metadata)
            except grpc.RpcError as e:
                err = from_rpc_error(e)
            delay = self._s.retry_delay(err, attempt, deadline)
            if delay is None:
                raise err
            await asyncio.sleep(delay)
            attempt += 1

    # -- lifetime ------------------------------------------------------------------------

    async def close(self) -> None:
        await self.channel.close()

    async def __aenter__(self) -> AsyncClient:
        try:
            await self.connect()
        except BaseException:
            await self.close()
            raise
        return self

    async def __aexit__(self, *_: Any) -> None:
        await self.close()

    def __repr__(self) -> str:
        return f"AsyncClient({self._s.target!r})"
