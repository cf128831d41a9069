"""sea-client: the Python client of sea-serve.

One image in, ranked intentions out ("I will cut with the knife"), each with the heatmap of
where on the object it happens::

    from sea_client import Client

    with Client("127.0.0.1:50051") as sea:
        answer = sea.predict("scene.jpg", top_k=3)
        print(answer.intentions[0].caption, answer.intentions[0].heatmap.peak)

`Client` (grpcio), `AsyncClient` (grpc.aio) and `HttpClient` (httpx) share the types
below; every failure is a `SeaError` with the server's machine `code`.
"""

from ._errors import IncompatibleServer, SeaError
from ._types import (
    Answer,
    Frame,
    Heatmap,
    Image,
    Intention,
    Label,
    ModelInfo,
    ModelVersion,
    NearestCaption,
    Pair,
    PixelFormat,
    Query,
    RawImage,
    ServerInfo,
    StreamAnswer,
)
from .aio import AsyncClient
from .client import Client
from .http import HttpClient

__version__ = "0.1.0"
API_VERSION = "sea.v1"

__all__ = [
    "API_VERSION", "Answer", "AsyncClient", "Client", "Frame", "Heatmap", "HttpClient", "Image",
    "IncompatibleServer", "Intention", "Label", "ModelInfo", "ModelVersion", "NearestCaption", "Pair",
    "PixelFormat", "Query", "RawImage", "SeaError", "ServerInfo", "StreamAnswer",
]
