"""The client's value types: what goes in (RawImage, Frame) and what comes back (Answer, ...)."""

from __future__ import annotations

import io
import os
from dataclasses import dataclass, field
from datetime import datetime
from functools import cached_property
from typing import TYPE_CHECKING, Any, Literal, Mapping, Union

import numpy as np

if TYPE_CHECKING:
    from PIL import Image as PILImage

    from ._errors import SeaError

PixelFormat = Literal["rgb8", "bgr8", "rgba8", "bgra8", "mono8", "yuv422", "yuv422_yuy2"]
HeatmapEncoding = Literal["png", "raw", "u8", "none"]


@dataclass(frozen=True)
class RawImage:
    """A raw camera frame: `height` rows of `row_stride` bytes (0: packed), each starting with
    `width` pixels of `pixel_format`; `data` holds exactly row_stride x height bytes."""

    data: bytes | bytearray | memoryview
    width: int
    height: int
    pixel_format: PixelFormat = "rgb8"
    row_stride: int = 0

    def __repr__(self) -> str:
        return (f"RawImage({self.width}x{self.height} {self.pixel_format}, row_stride={self.row_stride}, "
                f"{len(self.data)} bytes)")


# Encoded bytes, a file path, a PIL image, a numpy uint8 array (HxW, HxWx3, HxWx4) or a RawImage.
Image = Union[bytes, bytearray, memoryview, str, os.PathLike, RawImage, np.ndarray, "PILImage.Image"]


@dataclass
class Frame:
    """One frame of a stream: the image and what is particular to it.

    `frame_id` defaults to the frame's index in the stream; `capture_time` (seconds since the
    epoch, or a datetime) lets the server drop it once older than `max_age_ms`; `options`
    overrides the stream's predict options for this frame (e.g. ``{"action": "pour"}``)."""

    image: Image
    frame_id: int | None = None
    capture_time: float | datetime | None = None
    pixel_format: PixelFormat | None = None
    max_age_ms: int | None = None
    latest_only: bool | None = None
    options: Mapping[str, Any] | None = None


@dataclass(frozen=True)
class Heatmap:
    """Where on the image an action happens: `width` x `height` values in [0, 1], 0 below
    `threshold` (β), encoded as `encoding` in `data`. `peak` and `bbox` (x0, y0, x1, y1,
    inclusive) are in heatmap pixels; `scale_x`/`scale_y` are image pixels per heatmap pixel."""

    width: int
    height: int
    threshold: float
    encoding: str
    data: bytes = field(repr=False)
    peak: tuple[int, int]
    bbox: tuple[int, int, int, int] | None
    coverage: float
    scale_x: float
    scale_y: float

    @cached_property
    def values(self) -> np.ndarray:
        """The map as float32, shape (height, width), in [0, 1] (read-only)."""
        if self.encoding == "raw":
            v = np.frombuffer(self.data, dtype="<f4")
        elif self.encoding == "u8":
            v = np.frombuffer(self.data, dtype=np.uint8).astype(np.float32) / np.float32(255)
        elif self.encoding == "png":
            v = np.asarray(self.image(), dtype=np.float32) / np.float32(255)
        else:
            raise ValueError(f"heatmap encoding {self.encoding!r} carries no values")
        v = v.reshape(self.height, self.width).astype(np.float32, copy=False)
        v.flags.writeable = False
        return v

    def image(self) -> PILImage.Image:
        """The map as an 8-bit grayscale PIL image (the PNG's pixels)."""
        from PIL import Image as PILImage

        if self.encoding == "png":
            with PILImage.open(io.BytesIO(self.data)) as im:
                return im.convert("L")
        if self.encoding == "u8":
            return PILImage.frombytes("L", (self.width, self.height), bytes(self.data))
        levels = np.floor(np.clip(self.values, 0, 1) * 255 + 0.5).astype(np.uint8)
        return PILImage.fromarray(levels, mode="L")

    def to_image_coords(self, x: float, y: float) -> tuple[float, float]:
        """Heatmap pixel (x, y) -> image pixel coordinates of its centre."""
        return ((x + 0.5) * self.scale_x - 0.5, (y + 0.5) * self.scale_y - 0.5)


@dataclass(frozen=True)
class Intention:
    """One ranked intention: "I will <action> the <object>", its scores and heatmap."""

    rank: int
    action: str
    object: str
    caption: str
    score: float
    action_score: float
    object_score: float
    known_pair: bool
    heatmap: Heatmap | None = None

    def __repr__(self) -> str:
        extra = "" if self.known_pair else ", known_pair=False"
        return f"Intention({self.rank}: {self.caption!r}, score={self.score:.3f}{extra})"


@dataclass(frozen=True)
class NearestCaption:
    """A known caption close to a free-text query (cosine similarity of text embeddings)."""

    action: str
    object: str
    caption: str
    similarity: float


@dataclass(frozen=True)
class Query:
    """The answer to a free-text intent: where it happens, and the nearest known captions."""

    text: str
    heatmap: Heatmap | None
    nearest: list[NearestCaption]


@dataclass(frozen=True)
class Answer:
    """The server's answer for one image. `timing` is milliseconds per stage (queue,
    preprocess, inference, postprocess); the *_time_us fields are gRPC-only (0 over HTTP)."""

    model_name: str
    model_version: str
    width: int
    height: int
    intentions: list[Intention]
    query: Query | None = None
    timing: dict[str, float] = field(default_factory=dict)
    batch_size: int = 0
    frame_id: int = 0
    capture_time_us: int = 0
    received_time_us: int = 0
    reply_time_us: int = 0

    @property
    def top(self) -> Intention | None:
        """The best intention (None when there is none)."""
        return self.intentions[0] if self.intentions else None


@dataclass(frozen=True)
class StreamAnswer:
    """One stream frame's outcome: `answer`, or `error` when the server refused the frame."""

    frame_id: int
    answer: Answer | None
    error: SeaError | None = None

    @property
    def ok(self) -> bool:
        return self.error is None

    @property
    def stale(self) -> bool:
        """Dropped because it was older than max_age_ms."""
        return self.error is not None and self.error.code == "stale"

    @property
    def superseded(self) -> bool:
        """Replaced by a newer latest_only frame before it was computed."""
        return self.error is not None and self.error.code == "superseded"


@dataclass(frozen=True)
class Label:
    label: str
    phrase: str


@dataclass(frozen=True)
class Pair:
    action: str
    object: str
    caption: str


@dataclass(frozen=True)
class ModelInfo:
    """A served model: vocabularies, valid pairs, input size, default β, provenance."""

    name: str
    version: str
    description: str
    actions: list[Label]
    objects: list[Label]
    pairs: list[Pair]
    input_width: int
    input_height: int
    default_threshold: float
    provenance: dict[str, Any]
    text_queries: bool
    device: str


@dataclass(frozen=True)
class ModelVersion:
    """A model version in the server's repository and its state (READY, LOADING, ...)."""

    name: str
    version: str
    state: str
    reason: str = ""
    default: bool = False


@dataclass(frozen=True)
class ServerInfo:
    name: str
    version: str
    api_versions: list[str]
