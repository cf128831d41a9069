"""Conversions shared by every client: images and options into requests (gRPC messages or
HTTP parts), answers (messages or JSON) into the client's dataclasses."""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import sys
from datetime import datetime
from functools import cached_property
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ._errors import SeaError
from ._types import (
    Answer,
    Frame,
    Heatmap,
    Intention,
    Label,
    ModelInfo,
    ModelVersion,
    NearestCaption,
    Pair,
    Query,
    RawImage,
    ServerInfo,
    StreamAnswer,
)

try:
    from ._pb import affordance_pb2 as pb
    from ._pb import affordance_pb2_grpc as pb_grpc
except ImportError as e:  # a source checkout: the stubs are generated when the package is built
    raise ImportError("sea_client's gRPC stubs (sea_client._pb) are missing: they are generated when the "
                      "package is built; install it with `pip install clients/python`") from e

API_VERSION = "sea.v1"

_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
_DEFAULT_FORMAT = {1: "mono8", 3: "rgb8", 4: "rgba8"}
_PIL_FORMAT = {"RGB": "rgb8", "L": "mono8", "RGBA": "rgba8"}
_PIXEL_PB = {
    "rgb8": pb.PIXEL_FORMAT_RGB8, "bgr8": pb.PIXEL_FORMAT_BGR8, "rgba8": pb.PIXEL_FORMAT_RGBA8,
    "bgra8": pb.PIXEL_FORMAT_BGRA8, "mono8": pb.PIXEL_FORMAT_MONO8,
    "yuv422": pb.PIXEL_FORMAT_YUV422, "yuv422_yuy2": pb.PIXEL_FORMAT_YUV422_YUY2,
}
_HEATMAP_PB = {"png": pb.HEATMAP_ENCODING_PNG, "raw": pb.HEATMAP_ENCODING_RAW_F32,
               "u8": pb.HEATMAP_ENCODING_U8, "none": pb.HEATMAP_ENCODING_NONE}
_ENCODING_NAME = {v: k for k, v in _HEATMAP_PB.items()}
_SCOPE_PB = {"top1": pb.HEATMAP_SCOPE_TOP1, "all": pb.HEATMAP_SCOPE_ALL}
_RANKING_PB = {"joint": pb.RANKING_JOINT, "heads": pb.RANKING_HEADS}
# The gRPC status of each server code (README's table), for stream frames' errors.
_CODE_STATUS = {
    "undecodable_image": "INVALID_ARGUMENT", "bad_request": "INVALID_ARGUMENT",
    "invalid_options": "INVALID_ARGUMENT", "unknown_label": "INVALID_ARGUMENT",
    "unknown_pair": "INVALID_ARGUMENT", "invalid_text": "INVALID_ARGUMENT",
    "unknown_words": "INVALID_ARGUMENT", "unsupported_media_type": "INVALID_ARGUMENT",
    "no_text_encoder": "FAILED_PRECONDITION", "bad_bundle": "FAILED_PRECONDITION",
    "model_control_disabled": "FAILED_PRECONDITION", "too_large": "RESOURCE_EXHAUSTED",
    "overloaded": "UNAVAILABLE", "over_budget": "UNAVAILABLE", "not_ready": "UNAVAILABLE",
    "deadline_exceeded": "DEADLINE_EXCEEDED", "stale": "DEADLINE_EXCEEDED",
    "request_timeout": "DEADLINE_EXCEEDED", "superseded": "ABORTED", "not_found": "NOT_FOUND",
    "unauthorized": "UNAUTHENTICATED", "forbidden": "PERMISSION_DENIED",
    "rate_limited": "RESOURCE_EXHAUSTED", "internal": "INTERNAL", "inference_failed": "INTERNAL",
    "runtime_unavailable": "INTERNAL",
}


def _choice(name: str, value: str, allowed: Mapping[str, Any]) -> str:
    v = value.lower()
    if v not in allowed:
        raise ValueError(f"{name}={value!r}: expected one of {', '.join(allowed)}")
    return v


@dataclasses.dataclass(frozen=True)
class Options:
    """The predict options, checked once; `pb_fields` and `http_params` are their wire forms."""

    top_k: int | None = None
    threshold: float | None = None
    heatmap: str = "png"
    heatmaps: str = "top1"
    heatmap_size: str | None = None
    action: str | None = None
    object: str | None = None
    text: str | None = None
    ranking: str = "joint"
    model: str | None = None
    version: str | None = None
    priority: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "heatmap", _choice("heatmap", self.heatmap, _HEATMAP_PB))
        object.__setattr__(self, "heatmaps", _choice("heatmaps", self.heatmaps, _SCOPE_PB))
        object.__setattr__(self, "ranking", _choice("ranking", self.ranking, _RANKING_PB))
        if self.top_k is not None and self.top_k < 0:
            raise ValueError(f"top_k={self.top_k}: must be >= 0")
        if self.priority is not None and not 0 <= self.priority <= 255:
            raise ValueError(f"priority={self.priority}: a level, 1 (highest) to the server's levels")

    @classmethod
    def of(cls, options: Mapping[str, Any]) -> Options:
        """From keyword arguments; None values mean the default, unknown names are refused."""
        unknown = set(options) - _OPTION_NAMES
        if unknown:
            raise TypeError(f"unknown predict option(s): {', '.join(sorted(unknown))}")
        return cls(**{k: v for k, v in options.items() if v is not None})

    def merged(self, overrides: Mapping[str, Any] | None) -> Options:
        if not overrides:
            return self
        unknown = set(overrides) - _OPTION_NAMES
        if unknown:
            raise TypeError(f"unknown predict option(s): {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, **{k: v for k, v in overrides.items() if v is not None})

    @cached_property
    def pb_fields(self) -> dict[str, Any]:
        """PredictRequest constructor arguments (the image and per-frame fields aside)."""
        f: dict[str, Any] = {"heatmap": _HEATMAP_PB[self.heatmap], "heatmaps": _SCOPE_PB[self.heatmaps]}
        if self.top_k:
            f["top_k"] = self.top_k
        if self.threshold is not None:
            f["threshold"] = float(self.threshold)
        if self.heatmap_size:
            f["heatmap_size"] = self.heatmap_size
        if self.action or self.object or self.text or self.ranking != "joint":
            f["intent"] = pb.Intent(action=self.action or "", object=self.object or "", text=self.text or "",
                                    ranking=_RANKING_PB[self.ranking])
        if self.model:
            f["model_name"] = self.model
        if self.version:
            f["model_version"] = self.version
        if self.priority:
            f["priority"] = self.priority
        return f

    @cached_property
    def http_params(self) -> dict[str, str]:
        """Query-string options of POST /v1/affordance."""
        p: dict[str, str] = {}
        if self.top_k:
            p["top_k"] = str(self.top_k)
        if self.threshold is not None:
            p["threshold"] = repr(float(self.threshold))
        if self.heatmap != "png":
            p["heatmap"] = self.heatmap
        if self.heatmaps != "top1":
            p["heatmaps"] = self.heatmaps
        if self.heatmap_size:
            p["heatmap_size"] = self.heatmap_size
        for name in ("action", "object", "text"):
            if getattr(self, name):
                p[name] = getattr(self, name)
        if self.ranking != "joint":
            p["ranking"] = self.ranking
        if self.priority:
            p["priority"] = str(self.priority)
        return p


_OPTION_NAMES = {f.name for f in dataclasses.fields(Options)}


# --- images -----------------------------------------------------------------------------


def image_input(image: Any, pixel_format: str | None = None) -> bytes | RawImage:
    """Encoded bytes or a RawImage, from any accepted image (see `sea_client.Image`)."""
    if isinstance(image, bytes):
        return image
    if isinstance(image, RawImage):
        return image
    if isinstance(image, np.ndarray):
        return _from_array(image, pixel_format)
    if isinstance(image, (bytearray, memoryview)):
        return bytes(image)
    if isinstance(image, (str, os.PathLike)):
        return Path(image).read_bytes()
    pil = sys.modules.get("PIL.Image")
    if pil is not None and isinstance(image, pil.Image):
        return _from_pil(image)
    raise TypeError(f"not an image: {type(image).__name__} (expected encoded bytes, a path, a numpy uint8 "
                    "array, a PIL image or a RawImage)")


def _from_pil(im: Any) -> RawImage:
    """A PIL image's pixels as they are (RGB, L, RGBA; other modes converted to RGB)."""
    if im.mode not in _PIL_FORMAT:
        im = im.convert("RGB")
    return RawImage(im.tobytes(), im.width, im.height, _PIL_FORMAT[im.mode])  # type: ignore[arg-type]


def _from_array(a: np.ndarray, pixel_format: str | None) -> RawImage:
    """HxW (mono8), HxWx3 (rgb8, or bgr8 with pixel_format), HxWx4 (rgba8 / bgra8) uint8."""
    if a.dtype != np.uint8:
        raise TypeError(f"image arrays must be uint8 (got {a.dtype})")
    if a.ndim == 2:
        channels = 1
    elif a.ndim == 3 and a.shape[2] in (1, 3, 4):
        channels = a.shape[2]
    else:
        raise ValueError(f"image arrays are HxW, HxWx3 or HxWx4 (got shape {a.shape})")
    fmt = _choice("pixel_format", pixel_format, _CHANNELS) if pixel_format else _DEFAULT_FORMAT[channels]
    if _CHANNELS[fmt] != channels:
        raise ValueError(f"pixel_format {fmt!r} has {_CHANNELS[fmt]} channels, the array {channels}")
    h, w = a.shape[0], a.shape[1]
    if a.flags.c_contiguous:
        return RawImage(a.tobytes(), w, h, fmt)  # type: ignore[arg-type]
    row = w * channels
    stride = a.strides[0]
    pixels_packed = a.strides[1] == channels and (a.ndim == 2 or a.strides[2] == 1)
    # Rows packed but spaced (a crop, an aligned camera buffer): send them as they lie, with
    # their stride, when the padding is small and the buffer holds the last row's padding too.
    if pixels_packed and h > 0 and row < stride <= 2 * row:
        span = _span(a, h * stride)
        if span is not None:
            return RawImage(span, w, h, fmt, stride)  # type: ignore[arg-type]
    return RawImage(a.tobytes(), w, h, fmt)  # type: ignore[arg-type]


def _span(a: np.ndarray, n: int) -> bytes | None:
    """`n` bytes of `a`'s buffer from its first element, when its base array holds them."""
    base = a
    while isinstance(base.base, np.ndarray):
        base = base.base
    if not base.flags.c_contiguous:
        return None
    offset = a.__array_interface__["data"][0] - base.__array_interface__["data"][0]
    if offset < 0 or offset + n > base.nbytes:
        return None
    return memoryview(base).cast("B")[offset:offset + n].tobytes()


def capture_time_us(t: float | datetime | None) -> int:
    if t is None:
        return 0
    seconds = t.timestamp() if isinstance(t, datetime) else float(t)
    return max(int(round(seconds * 1e6)), 0)


# --- gRPC requests ----------------------------------------------------------------------


def predict_request(image: Any, opts: Options, *, pixel_format: str | None = None, frame_id: int = 0,
                    capture_time: float | datetime | None = None, max_age_ms: int | None = None,
                    latest_only: bool = False) -> Any:
    """A sea.v1.PredictRequest."""
    img = image_input(image, pixel_format)
    req = pb.PredictRequest(**opts.pb_fields)
    if isinstance(img, RawImage):
        raw = req.raw
        raw.width, raw.height, raw.row_stride = img.width, img.height, img.row_stride
        raw.pixel_format = _PIXEL_PB[_choice("pixel_format", img.pixel_format, _PIXEL_PB)]
        raw.data = bytes(img.data)
    else:
        req.image = img
    if frame_id:
        req.frame_id = frame_id
    if capture_time is not None:
        req.capture_time_us = capture_time_us(capture_time)
    if max_age_ms:
        req.max_age_ms = max_age_ms
    if latest_only:
        req.latest_only = True
    return req


def stream_request(index: int, item: Any, opts: Options, *, pixel_format: str | None, latest_only: bool,
                   max_age_ms: int | None) -> Any:
    """The PredictRequest of a stream's `index`-th item (an image or a Frame)."""
    if not isinstance(item, Frame):
        return predict_request(item, opts, pixel_format=pixel_format, frame_id=index,
                               latest_only=latest_only, max_age_ms=max_age_ms)
    return predict_request(
        item.image, opts.merged(item.options),
        pixel_format=item.pixel_format or pixel_format,
        frame_id=index if item.frame_id is None else item.frame_id,
        capture_time=item.capture_time,
        max_age_ms=max_age_ms if item.max_age_ms is None else item.max_age_ms,
        latest_only=latest_only if item.latest_only is None else item.latest_only)


# --- gRPC answers -----------------------------------------------------------------------


def _heatmap_pb(h: Any) -> Heatmap:
    bbox = tuple(h.bbox)
    return Heatmap(
        width=h.width, height=h.height, threshold=h.threshold,
        encoding=_ENCODING_NAME.get(h.encoding, str(h.encoding)), data=h.data,
        peak=(h.peak.x, h.peak.y), bbox=bbox if len(bbox) == 4 else None,  # type: ignore[arg-type]
        coverage=h.coverage, scale_x=h.scale_x, scale_y=h.scale_y)


def _intention_pb(p: Any) -> Intention:
    return Intention(
        rank=p.rank, action=p.action, object=p.object, caption=p.caption, score=p.score,
        action_score=p.action_score, object_score=p.object_score, known_pair=p.known_pair,
        heatmap=_heatmap_pb(p.heatmap) if p.HasField("heatmap") else None)


def answer_from_pb(r: Any) -> Answer:
    """An Answer from a sea.v1.PredictResponse."""
    t = r.timing
    query = None
    if r.HasField("query"):
        q = r.query
        query = Query(text=q.text, heatmap=_heatmap_pb(q.heatmap) if q.HasField("heatmap") else None,
                      nearest=[NearestCaption(n.action, n.object, n.caption, n.similarity) for n in q.nearest])
    return Answer(
        model_name=r.model_name, model_version=r.model_version, width=r.width, height=r.height,
        intentions=[_intention_pb(p) for p in r.predictions], query=query,
        timing={"queue": t.queue_ms, "preprocess": t.preprocess_ms, "inference": t.inference_ms,
                "postprocess": t.postprocess_ms},
        batch_size=r.batch_size, frame_id=r.frame_id, capture_time_us=r.capture_time_us,
        received_time_us=r.received_time_us, reply_time_us=r.reply_time_us)


def stream_answer(r: Any) -> StreamAnswer:
    """A StreamAnswer from a PredictStream response: its answer, or its frame's error."""
    if r.HasField("error"):
        code = r.error.code or "transport"
        return StreamAnswer(r.frame_id, None, SeaError(code, r.error.message, _CODE_STATUS.get(code)))
    return StreamAnswer(r.frame_id, answer_from_pb(r))


def _provenance(text: str) -> dict[str, Any]:
    try:
        v = json.loads(text) if text else {}
    except ValueError:
        return {"raw": text}
    return v if isinstance(v, dict) else {"value": v}


def model_from_pb(m: Any) -> ModelInfo:
    return ModelInfo(
        name=m.name, version=m.version, description=m.description,
        actions=[Label(a.label, a.phrase) for a in m.actions], objects=[Label(o.label, o.phrase) for o in m.objects],
        pairs=[Pair(p.action, p.object, p.caption) for p in m.pairs],
        input_width=m.input_width, input_height=m.input_height, default_threshold=m.default_threshold,
        provenance=_provenance(m.provenance_json), text_queries=m.text_queries, device=m.device)


def models_from_pb(ml: Any) -> list[ModelVersion]:
    return [ModelVersion(m.name, m.version, m.state, m.reason, m.name == ml.default_model) for m in ml.models]


def server_from_pb(s: Any) -> ServerInfo:
    return ServerInfo(s.name, s.version, list(s.api_versions))


# --- HTTP -------------------------------------------------------------------------------


def http_predict_path(opts: Options) -> str:
    if not opts.model:
        if opts.version:
            raise ValueError("version needs model over HTTP")
        return "/v1/affordance"
    path = f"/v1/models/{_segment(opts.model)}"
    if opts.version:
        path += f"/versions/{_segment(opts.version)}"
    return path + "/affordance"


def _segment(s: str) -> str:
    from urllib.parse import quote

    return quote(s, safe="")


def http_body(image: Any, pixel_format: str | None = None) -> tuple[bytes, dict[str, str]]:
    """The body of POST /v1/affordance and the query parameters a raw frame adds."""
    img = image_input(image, pixel_format)
    if isinstance(img, RawImage):
        params = {"pixel_format": _choice("pixel_format", img.pixel_format, _PIXEL_PB),
                  "width": str(img.width), "height": str(img.height)}
        if img.row_stride:
            params["row_stride"] = str(img.row_stride)
        return bytes(img.data), params
    return img, {}


def _heatmap_json(h: Mapping[str, Any] | None) -> Heatmap | None:
    if not h:
        return None
    bbox = h.get("bbox") or ()
    scale = h.get("scale") or (1.0, 1.0)
    return Heatmap(
        width=h["width"], height=h["height"], threshold=h["threshold"], encoding=h["encoding"],
        data=base64.b64decode(h["data"]), peak=(h["peak"]["x"], h["peak"]["y"]),
        bbox=tuple(bbox) if len(bbox) == 4 else None,  # type: ignore[arg-type]
        coverage=h["coverage"], scale_x=scale[0], scale_y=scale[1])


def answer_from_json(d: Mapping[str, Any]) -> Answer:
    """An Answer from the JSON of POST /v1/affordance."""
    q = d.get("query")
    query = None
    if q:
        query = Query(text=q["text"], heatmap=_heatmap_json(q.get("heatmap")),
                      nearest=[NearestCaption(n["action"], n["object"], n["caption"], n["similarity"])
                               for n in q.get("nearest", ())])
    return Answer(
        model_name=d["model"]["name"], model_version=d["model"]["version"],
        width=d["image"]["width"], height=d["image"]["height"],
        intentions=[Intention(
            rank=p["rank"], action=p["action"], object=p["object"], caption=p["caption"], score=p["score"],
            action_score=p["action_score"], object_score=p["object_score"], known_pair=p["known_pair"],
            heatmap=_heatmap_json(p.get("heatmap"))) for p in d["predictions"]],
        query=query, timing={k: float(v) for k, v in d.get("timing_ms", {}).items()},
        batch_size=d.get("batch_size", 0))


def model_from_json(m: Mapping[str, Any]) -> ModelInfo:
    pre = m.get("preprocess", {})
    return ModelInfo(
        name=m["name"], version=m["version"], description=m.get("description", ""),
        actions=[Label(a["label"], a["phrase"]) for a in m.get("actions", ())],
        objects=[Label(o["label"], o["phrase"]) for o in m.get("objects", ())],
        pairs=[Pair(p["action"], p["object"], p["caption"]) for p in m.get("pairs", ())],
        input_width=pre.get("width", 0), input_height=pre.get("height", 0),
        default_threshold=m.get("heatmap", {}).get("beta", 0.0), provenance=dict(m.get("provenance") or {}),
        text_queries=bool(m.get("text_queries")), device=m.get("device", ""))


def models_from_json(d: Mapping[str, Any]) -> list[ModelVersion]:
    default = d.get("default")
    return [ModelVersion(m["name"], m["version"], m["state"], m.get("reason", ""), m["name"] == default)
            for m in d.get("models", ())]


def server_from_json(d: Mapping[str, Any]) -> ServerInfo:
    return ServerInfo(d.get("name", ""), d.get("version", ""), list(d.get("api_versions", ())))


__all__ = ["API_VERSION", "Options", "pb", "pb_grpc"]
