"""`serve --record`: a mixed workload (native HTTP, encoded and raw; a gRPC stream of raw
frames; OIP REST; an undecodable image) read back with the MCAP project's own reader and
ROS 2's CDR (rosbags), independent of the server's writer, every field checked; then
`sea-serve replay` against the same model (no differences, exit 0) and against the int8
network (differences reported, exit 1)."""

import base64
import io
import json
import signal
import subprocess
import urllib.error
import urllib.request

import numpy as np
from conftest import BUNDLE, TIMEOUT, metric, wait_for
from mcap.reader import make_reader
from PIL import Image
from rosbags.typesys import Stores, get_typestore
from support import Server

JPEG = BUNDLE / "golden" / "case0.jpg"


def post(url: str, body: bytes, ctype: str, headers: dict | None = None) -> tuple[int, dict]:
    req = urllib.request.Request(url, data=body, headers={"content-type": ctype, **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=TIMEOUT) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def rgb() -> np.ndarray:
    with Image.open(JPEG) as im:
        return np.asarray(im.convert("RGB"))


def read(folder) -> tuple[list[dict], dict]:
    """Every message of the folder's recordings: (records in order, {topic: schema})."""
    files = sorted(folder.glob("sea-*.mcap"))
    assert files, "no recording written"
    records: dict[tuple[str, int], dict] = {}
    schemas = {}
    for path in files:
        with open(path, "rb") as f:
            reader = make_reader(f)
            assert reader.get_summary() is not None, f"{path.name} was not finished"
            for schema, channel, message in reader.iter_messages():
                schemas[channel.topic] = (schema.name, schema.encoding, channel.message_encoding, schema.data)
                entry = records.setdefault((path.name, message.sequence), {"log_time": message.log_time})
                assert entry["log_time"] == message.log_time, "one record, one log time"
                entry[channel.topic] = message.data
    return [records[k] for k in sorted(records)], schemas


def test_a_mixed_workload_is_recorded_read_back_and_replayed(sea_serve_binary, sea_client_pkg, tmp_path):
    folder = tmp_path / "record"
    server = Server(sea_serve_binary, "--record", str(folder))
    base = f"http://{server.http}"
    jpeg = JPEG.read_bytes()
    frame = rgb()
    h, w, _ = frame.shape
    # 1. Native HTTP, encoded, with options and our own request id.
    status, png_answer = post(f"{base}/v1/affordance?top_k=3&priority=2", jpeg, "image/jpeg",
                              {"x-request-id": "rec-http-1"})
    assert status == 200
    # 2. Native HTTP, a raw frame.
    status, raw_answer = post(f"{base}/v1/affordance?pixel_format=rgb8&width={w}&height={h}&heatmap=none",
                              frame.tobytes(), "application/octet-stream", {"x-request-id": "rec-http-2"})
    assert status == 200
    # 3. A gRPC stream of three raw frames.
    client = sea_client_pkg.Client(server.grpc, timeout=TIMEOUT)
    streamed = list(client.stream([frame, frame, frame], top_k=2, heatmap="u8"))
    assert [a.ok for a in streamed] == [True] * 3
    # 4. OIP REST.
    oip = {"id": "rec-oip", "inputs": [{"name": "image", "shape": [1], "datatype": "BYTES",
                                        "data": [base64.b64encode(jpeg).decode()]}]}
    status, _ = post(f"{base}/v2/models/sea-tiny/infer", json.dumps(oip).encode(), "application/json",
                     {"x-request-id": "rec-oip-1"})
    assert status == 200
    # 5. Not an image.
    status, refused = post(f"{base}/v1/affordance", b"not an image", "image/jpeg", {"x-request-id": "rec-bad"})
    assert (status, refused["error"]["code"]) == (400, "undecodable_image")
    wait_for(lambda: metric(server.http, 'sea_records_total{result="written"}') == 7, "seven records written")
    assert metric(server.http, 'sea_records_total{result="dropped"}') == 0
    server.proc.send_signal(signal.SIGTERM)
    assert server.proc.wait(timeout=TIMEOUT) == 0
    server.stop()

    records, schemas = read(folder)
    assert len(records) == 7
    ts = get_typestore(Stores.ROS2_HUMBLE)
    assert schemas["/sea/request"][:3] == ("sea_serve/Request", "jsonschema", "json")
    assert json.loads(schemas["/sea/request"][3])["title"] == "sea_serve/Request"
    for topic, name in [("/sea/image/compressed", "sensor_msgs/msg/CompressedImage"),
                        ("/sea/image", "sensor_msgs/msg/Image"),
                        ("/sea/heatmap/compressed", "sensor_msgs/msg/CompressedImage")]:
        assert schemas[topic][:3] == (name, "ros2msg", "cdr"), topic
        assert schemas[topic][3].decode().startswith("std_msgs/Header header\n"), topic
    req = [json.loads(r["/sea/request"]) for r in records]

    def image(r, topic, kind):
        return ts.deserialize_cdr(r[topic], kind)

    # 1: every field of the encoded HTTP request, its input byte for byte, its heatmap as served.
    one = req[0]
    assert (one["request_id"], one["transport"], one["client"], one["priority"]) == ("rec-http-1", "http", None, 2)
    assert one["model"]["name"] == "sea-tiny" and one["model"]["version"] == png_answer["model"]["version"]
    assert one["input"] == {"kind": "encoded", "bytes": len(jpeg), "pixel_format": None, "width": None,
                            "height": None, "row_stride": None}
    assert one["options"]["top_k"] == 3 and one["options"]["heatmap"] == "png" and one["options"]["priority"] == 2
    assert one["outcome"] == "ok" and one["error"] is None and one["duration_ms"] > 0
    answer = one["answer"]
    assert [(p["caption"], round(p["score"], 9)) for p in answer["predictions"]] == \
        [(p["caption"], round(p["score"], 9)) for p in png_answer["predictions"]]
    assert (answer["width"], answer["height"]) == (png_answer["image"]["width"], png_answer["image"]["height"])
    compressed = image(records[0], "/sea/image/compressed", "sensor_msgs/msg/CompressedImage")
    assert compressed.format == "jpeg" and bytes(compressed.data) == jpeg
    assert compressed.header.frame_id == "rec-http-1"
    stamp = compressed.header.stamp.sec * 10**9 + compressed.header.stamp.nanosec
    assert stamp == records[0]["log_time"] == one["received_unix_ns"]
    heatmap = image(records[0], "/sea/heatmap/compressed", "sensor_msgs/msg/CompressedImage")
    served = base64.b64decode(png_answer["predictions"][0]["heatmap"]["data"])
    assert heatmap.format == "png" and bytes(heatmap.data) == served
    assert answer["heatmap"]["width"] == png_answer["predictions"][0]["heatmap"]["width"]
    # 2: the raw frame as sent; no heatmap asked, none recorded.
    two = req[1]
    assert two["input"] == {"kind": "raw", "bytes": frame.nbytes, "pixel_format": "rgb8", "width": w,
                            "height": h, "row_stride": 0}
    raw = image(records[1], "/sea/image", "sensor_msgs/msg/Image")
    assert (raw.width, raw.height, raw.encoding, raw.step) == (w, h, "rgb8", 3 * w)
    assert bytes(raw.data) == frame.tobytes()
    assert "/sea/heatmap/compressed" not in records[1] and two["answer"]["heatmap"] is None
    assert [p["caption"] for p in two["answer"]["predictions"]] == [p["caption"] for p in raw_answer["predictions"]]
    # 3: the stream's frames, one scope (request id) for the call, u8 heatmaps recorded as PNG.
    stream = req[2:5]
    assert {r["transport"] for r in stream} == {"grpc"} and len({r["request_id"] for r in stream}) == 1
    for r, rec, a in zip(stream, records[2:5], streamed):
        assert r["options"]["top_k"] == 2 and r["options"]["heatmap"] == "u8" and r["priority"] == 1
        assert [p["caption"] for p in r["answer"]["predictions"]] == [i.caption for i in a.answer.intentions]
        png = image(rec, "/sea/heatmap/compressed", "sensor_msgs/msg/CompressedImage")
        levels = np.asarray(Image.open(io.BytesIO(bytes(png.data))))
        served = a.answer.intentions[0].heatmap
        assert served.encoding == "u8"
        assert np.array_equal(levels, np.frombuffer(served.data, np.uint8).reshape(served.height, served.width))
    # 4: OIP REST.
    four = req[5]
    assert (four["request_id"], four["transport"]) == ("rec-oip-1", "oip-http")
    assert four["options"]["heatmap"] == "raw" and four["options"]["heatmap_size"] == "model"
    # 5: the refused image: its bytes and its error.
    five = req[6]
    assert (five["outcome"], five["error"]["code"], five["answer"]) == ("error", "undecodable_image", None)
    assert bytes(image(records[6], "/sea/image/compressed", "sensor_msgs/msg/CompressedImage").data) == b"not an image"

    files = [str(p) for p in sorted(folder.glob("sea-*.mcap"))]
    same = subprocess.run([str(sea_serve_binary), "replay", "--model", str(BUNDLE), *files],
                          capture_output=True, text=True, timeout=300)
    assert same.returncode == 0, same.stdout + same.stderr
    assert "replayed 7, skipped 0" in same.stdout and "differ 0" in same.stdout, same.stdout
    # The int8 network moves every score, though not always past the default tolerance
    # (0.001, which some bundles' int8 files stay within on these requests): ask for 1e-6.
    int8 = subprocess.run([str(sea_serve_binary), "replay", "--model", str(BUNDLE), "--vision-file", "vision_int8",
                           "--tolerance", "0.000001", *files], capture_output=True, text=True, timeout=300)
    assert int8.returncode == 1, int8.stdout + int8.stderr
    assert "score of" in int8.stdout and "replayed requests differ" in int8.stderr, int8.stdout + int8.stderr
