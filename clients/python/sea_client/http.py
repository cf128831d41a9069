"""The HTTP client (httpx), for networks where gRPC does not pass: the same answers over
POST /v1/affordance."""

from __future__ import annotations

import time
from typing import Any

import httpx

from . import _convert as conv
from ._errors import SeaError, from_http
from ._transport import check_server, remaining, retry_delay
from ._types import Answer, Image, ModelInfo, ModelVersion, PixelFormat, ServerInfo


class HttpClient:
    """A sea-serve HTTP client. On construction it checks GET /v1/server (IncompatibleServer
    without sea.v1). `timeout` is each call's budget in seconds (sent as x-sea-deadline-ms
    too), covering retries of 503 answers (up to `retries`, after their Retry-After).
    `verify` and `cert` are httpx's (TLS trust, client certificate)."""

    def __init__(self, base_url: str = "http://127.0.0.1:8080", *, api_key: str | None = None,
                 timeout: float | None = 10.0, retries: int = 3, verify: Any = True, cert: Any = None):
        headers = {"authorization": f"Bearer {api_key}"} if api_key else {}
        self.timeout = timeout
        self.retries = retries
        self._http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout,
                                  verify=verify, cert=cert)
        try:
            self.server_info = self.server()
        except BaseException:
            self._http.close()
            raise

    def predict(self, image: Image, *, pixel_format: PixelFormat | None = None, timeout: float | None = None,
                top_k: int | None = None, threshold: float | None = None, heatmap: str | None = None,
                heatmaps: str | None = None, heatmap_size: str | None = None, action: str | None = None,
                object: str | None = None, text: str | None = None, ranking: str | None = None,
                model: str | None = None, version: str | None = None,
                priority: int | None = None) -> Answer:
        """As Client.predict (raw frames go as application/octet-stream with their layout)."""
        opts = conv.Options.of(dict(
            top_k=top_k, threshold=threshold, heatmap=heatmap, heatmaps=heatmaps, heatmap_size=heatmap_size,
            action=action, object=object, text=text, ranking=ranking, model=model, version=version,
            priority=priority))
        body, frame_params = conv.http_body(image, pixel_format)
        params = {**opts.http_params, **frame_params}
        answer = self._call("POST", conv.http_predict_path(opts), timeout, params=params, content=body,
                            content_type="application/octet-stream")
        return conv.answer_from_json(answer)

    def model(self, name: str | None = None, version: str | None = None, *, timeout: float | None = None) -> ModelInfo:
        path = "/v1/model"
        if name:
            path = f"/v1/models/{conv._segment(name)}" + (f"/versions/{conv._segment(version)}" if version else "")
        return conv.model_from_json(self._call("GET", path, timeout))

    def models(self, *, timeout: float | None = None) -> list[ModelVersion]:
        return conv.models_from_json(self._call("GET", "/v1/models", timeout))

    def server(self, *, timeout: float | None = None) -> ServerInfo:
        return check_server(conv.server_from_json(self._call("GET", "/v1/server", timeout)))

    def _call(self, method: str, path: str, timeout: float | None, *, params: dict[str, str] | None = None,
              content: bytes | None = None, content_type: str | None = None) -> Any:
        t = self.timeout if timeout is None else timeout
        deadline = None if t is None else time.monotonic() + t
        attempt = 0
        while True:
            left = remaining(deadline)
            # The server answers 504 by the deadline; the transport's own timeout is a backstop.
            headers = {"content-type": content_type} if content_type else {}
            if left is not None:
                headers["x-sea-deadline-ms"] = str(max(int(left * 1000), 1))
            try:
                r = self._http.request(method, path, params=params, content=content, headers=headers,
                                       timeout=None if left is None else left + 0.5)
            except httpx.TimeoutException as e:
                err = SeaError("deadline_exceeded", str(e) or "timed out")
            except httpx.TransportError as e:
                err = SeaError("transport", str(e) or type(e).__name__, 503)
            else:
                if r.is_success:
                    return r.json()
                try:
                    body = r.json()
                except ValueError:
                    body = None
                err = from_http(r.status_code, body, r.headers.get("retry-after"))
            delay = retry_delay(err, attempt, self.retries, deadline)
            if delay is None:
                raise err
            time.sleep(delay)
            attempt += 1

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> HttpClient:
        return self

    def __exit__(self, *_: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"HttpClient({str(self._http.base_url)!r})"

