"""A camera on gRPC: one PredictStream that sends the same JPEG as frames at a fixed rate
(30 fps by default), as a robot's camera does, and measures each frame's latency from
leaving the client to its answer (p50 / p99 ms, after 10 warm-up frames).
With --raw the frames are the photograph's RGB pixels (`raw`, RGB8) instead of its JPEG bytes;
--priority asks a level for every frame. Frames answered with an error count as `errors`.
    python bench/stream.py ADDR IMAGE [--frames 150] [--fps 30] [--heatmap-size grid] [--raw] [--priority N] [--label L]"""

import argparse
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stubs import load_stubs  # noqa: E402


def main() -> None:
    import grpc

    p = argparse.ArgumentParser()
    p.add_argument("addr")
    p.add_argument("image", type=Path)
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--heatmap-size", default="")
    p.add_argument("--label", default="")
    p.add_argument("--header", action="store_true")
    p.add_argument("--raw", action="store_true")
    p.add_argument("--priority", type=int, default=0)
    a = p.parse_args()
    pb, rpc = load_stubs()
    stub = rpc.AffordanceStub(grpc.insecure_channel(a.addr))
    data = a.image.read_bytes()
    raw = None
    if a.raw:
        from PIL import Image

        px = Image.open(a.image).convert("RGB")
        raw = pb.RawImage(width=px.width, height=px.height, pixel_format=pb.PixelFormat.Value("PIXEL_FORMAT_RGB8"),
                          row_stride=px.width * 3, data=px.tobytes())
        data = b""
    sent: dict[int, float] = {}
    lock = threading.Lock()
    start = time.perf_counter() + 0.1

    def frames():
        for i in range(a.frames):
            time.sleep(max(0.0, start + i / a.fps - time.perf_counter()))
            with lock:
                sent[i] = time.perf_counter()
            yield pb.PredictRequest(image=data, raw=raw, frame_id=i, heatmap_size=a.heatmap_size,
                                    priority=a.priority)

    latencies, errors = [], 0
    for r in stub.PredictStream(frames(), timeout=a.frames / a.fps + 60):
        now = time.perf_counter()
        with lock:
            t = sent.pop(r.frame_id)
        if r.HasField("error"):
            errors += 1
        elif r.frame_id >= 10:
            latencies.append((now - t) * 1000)
    latencies.sort()
    p99 = latencies[min(len(latencies) - 1, round(0.99 * (len(latencies) - 1)))]
    if a.header:
        print("label,image,fps,frames,errors,p50_ms,p99_ms")
    print(f"{a.label},{a.image.stem},{a.fps:g},{a.frames},{errors},{statistics.median(latencies):.2f},{p99:.2f}")


if __name__ == "__main__":
    main()
