"""A camera on ROS 2: a Zenoh peer (as rmw_zenoh's router listens, on a loopback port the OS
picks) publishes one photograph at a fixed rate (30 fps by default) as a `sensor_msgs/Image`
(rgb8) or a `CompressedImage` (its JPEG bytes), each stamped with the time it leaves, and
measures camera stamp → `sea_msgs/Affordances` received (p50 / p99 ms after 10 warm-up frames),
and frames without an OK answer (dropped unread, superseded, or errors). It also subscribes to
the heatmap topic, whatever its type (`Image`, or `CompressedImage` on `.../compressed`), and
receives every map's bytes, as a robot that shows them does.
    python bench/ros2.py IMAGE --raw|--compressed --serve "sea-serve serve ..." [--frames 150]
The peer starts first; `--serve` is started with `--zenoh-connect` pointing at it, and its
pid is printed on stderr for CPU accounting."""

import argparse
import shlex
import statistics
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import zenoh
from PIL import Image as PILImage

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "python"))
from ros2_wire import typestore  # noqa: E402

IMAGE = "sensor_msgs::msg::dds_::Image_/RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
COMPRESSED = "sensor_msgs::msg::dds_::CompressedImage_/RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a"
AFFORDANCES = "sea_msgs::msg::dds_::Affordances_/*"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("image", type=Path)
    kind = p.add_mutually_exclusive_group(required=True)
    kind.add_argument("--raw", action="store_true")
    kind.add_argument("--compressed", action="store_true")
    p.add_argument("--serve", required=True, help="the sea-serve command, without --zenoh-connect")
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--label", default="")
    p.add_argument("--header", action="store_true")
    a = p.parse_args()
    ts = typestore()
    t = ts.types
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    [port] = {c.laddr.port for c in psutil.Process().net_connections(kind="tcp") if c.status == psutil.CONN_LISTEN}
    topic = "camera/image_raw" + ("/compressed" if a.compressed else "")
    server = subprocess.Popen(
        shlex.split(a.serve) + ["--ros2", "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--ros-input", "/" + topic,
                                "--ros-query-service", ""],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        run(a, session, ts, t, topic, server)
    finally:
        server.terminate()
        server.wait(timeout=60)
        session.close()


def run(a, session, ts, t, topic, server) -> None:
    received: dict[int, tuple[float, int]] = {}
    lock = threading.Lock()

    def on_answer(sample):
        m = ts.deserialize_cdr(bytes(sample.payload.to_bytes()), "sea_msgs/msg/Affordances")
        with lock:
            received[m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec] = (
                time.time(), m.outcome, m.queue_ms + m.preprocess_ms + m.inference_ms, m.postprocess_ms)

    maps = [0, 0]  # heatmaps received, their bytes

    def on_heatmap(sample):
        n = len(sample.payload.to_bytes())
        with lock:
            maps[0] += 1
            maps[1] += n

    sub = session.declare_subscriber(f"0/camera/image_raw/affordances/{AFFORDANCES}", on_answer)
    heat = session.declare_subscriber("0/camera/image_raw/affordances/heatmap/**", on_heatmap)
    pub = session.declare_publisher(f"0/{topic}/{COMPRESSED if a.compressed else IMAGE}")
    deadline = time.monotonic() + 120
    while not pub.matching_status.matching:  # sea-serve's subscription has reached the peer
        assert server.poll() is None and time.monotonic() < deadline, "sea-serve did not subscribe"
        time.sleep(0.05)
    while not received:  # until the model answers (NOT_READY answers while it loads)
        assert server.poll() is None and time.monotonic() < deadline, "sea-serve did not answer"
        send(a, ts, t, pub, time.time_ns())
        time.sleep(0.2)
    time.sleep(0.5)
    with lock:
        received.clear()
    proc = psutil.Process(server.pid)
    cpu0 = sum(proc.cpu_times()[:2])
    stamps = []
    start = time.perf_counter() + 0.1
    for i in range(a.frames):
        time.sleep(max(0.0, start + i / a.fps - time.perf_counter()))
        stamp = time.time_ns()
        stamps.append(stamp)
        send(a, ts, t, pub, stamp)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        with lock:
            if stamps[-1] in received:
                break
        time.sleep(0.01)
    time.sleep(0.2)
    cpu = sum(proc.cpu_times()[:2]) - cpu0
    with lock:
        got = dict(received)
    latencies = sorted((got[s][0] - s / 1e9) * 1000 for s in stamps[10:] if s in got and got[s][1] == 0)
    lost = sum(1 for s in stamps if s not in got or got[s][1] != 0)
    ok = [got[s] for s in stamps[10:] if s in got and got[s][1] == 0]
    engine_ms = statistics.mean(o[2] for o in ok)
    post_ms = statistics.mean(o[3] for o in ok)
    p99 = latencies[min(len(latencies) - 1, round(0.99 * (len(latencies) - 1)))]
    if a.header:
        print("label,image,transport,fps,frames,not_ok,p50_ms,p99_ms,server_cpu_ms_per_frame,engine_ms,postprocess_ms")
    kind = "ros2-compressed" if a.compressed else "ros2-rgb8"
    print(f"{a.label},{a.image.stem},{kind},{a.fps:g},{a.frames},{lost},{statistics.median(latencies):.2f},"
          f"{p99:.2f},{cpu * 1000 / a.frames:.2f},{engine_ms:.2f},{post_ms:.2f}")
    print(f"{a.label}: {maps[0]} heatmaps received, {maps[1] / max(maps[0], 1) / 1e3:.0f} KB each", file=sys.stderr)
    del sub, heat


_payloads: dict = {}


def send(a, ts, t, pub, stamp_ns: int) -> None:
    """Publishes the photograph stamped `stamp_ns`. The message is serialized once and only its
    stamp (the header's first 8 bytes, after the 4-byte encapsulation header) is rewritten per
    frame: a camera driver's serialization is not the server's cost, and rosbags' pure-Python
    serializer would add milliseconds that a C++ driver does not."""
    key = (a.image, a.compressed)
    if key not in _payloads:
        _payloads[key] = bytearray(serialize(a, ts, t, 0))
    buf = _payloads[key]
    struct.pack_into("<iI", buf, 4, stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
    pub.put(bytes(buf))


def serialize(a, ts, t, stamp_ns: int) -> bytes:
    header = t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000),
        frame_id="camera")
    if a.compressed:
        msg = t["sensor_msgs/msg/CompressedImage"](header=header, format="jpeg",
                                                   data=np.frombuffer(a.image.read_bytes(), dtype=np.uint8))
        return bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/CompressedImage"))
    px = np.asarray(PILImage.open(a.image).convert("RGB"))
    msg = t["sensor_msgs/msg/Image"](header=header, height=px.shape[0], width=px.shape[1], encoding="rgb8",
                                     is_bigendian=0, step=px.shape[1] * 3, data=px.reshape(-1))
    return bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/Image"))


if __name__ == "__main__":
    main()
