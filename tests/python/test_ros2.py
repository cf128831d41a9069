"""The ROS 2 transport against an independent peer: eclipse-zenoh (scouting off, loopback
only) plays the robot's side, as rmw_zenoh would, and rosbags builds and parses every message.
The peer listens like rmw_zenoh's router, on a port the OS picks (read back with psutil), and
sea-serve connects to it. Checked: the graph's liveliness tokens as rmw_zenoh's design
document spells them, answers to rgb8 and compressed frames equal to the HTTP answers for the
same pixels with the frame's header copied, a 30 fps camera for 10 s (every answer carries
its frame's stamp, in order; frames beyond what computes are dropped or superseded and
counted), the query service, answers as vision_msgs with the vocabulary latched beside them,
bad messages refused with an error outcome while the node keeps serving, readiness that waits
for the Zenoh link, and SIGTERM draining the transport."""

import base64
import io
import json
import re
import signal
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import psutil
import pytest
import zenoh
import zenoh.ext
from conftest import REPO, TIMEOUT, metric, status, wait_for
from PIL import Image as PILImage
from ros2_wire import typestore
from support import Server

IMAGE_HASH = "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
COMPRESSED_HASH = "RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a"
AFFORDANCES_HASH = "RIHS01_df29165bb210ea325f0edd26c06a48fe296471c4057b9cf06d349cbd7cd86f55"
QUERY_HASH = "RIHS01_ece20bceb09481e3850ce89d87d1b346745516bf69ecd13d174c12c6a527681f"
CLASSIFICATION_HASH = "RIHS01_f74db28d0eaef3afb78f48bf2161cd709a1383a0309d3454383b25be11345143"
LABEL_INFO_HASH = "RIHS01_3d37df4015cdf660cc851c51897f2acd957e1ca6205ba0a99aebffb9406b0783"
PHOTO = REPO / "models" / "sea-tiny" / "golden" / "case0.jpg"
OK, STALE, SUPERSEDED, ERROR = 0, 1, 2, 3

TS = typestore()
T = TS.types


def key(topic: str, ros_type: str, hash_: str, domain: int = 0) -> str:
    pkg, kind, name = ros_type.split("/")
    return f"{domain}/{topic.strip('/')}/{pkg}::{kind}::dds_::{name}_/{hash_}"


def attachment(seq: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment: sequence number, source timestamp (int64 LE), GID (16 bytes
    after their length)."""
    return seq.to_bytes(8, "little", signed=True) + time.time_ns().to_bytes(8, "little") + bytes([16]) + gid


def header(sec: int, nanosec: int, frame_id: str = "camera_optical"):
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id)


def rgb8(pixels: np.ndarray, h) -> bytes:
    height, width, _ = pixels.shape
    msg = T["sensor_msgs/msg/Image"](header=h, height=height, width=width, encoding="rgb8",
                                     is_bigendian=0, step=width * 3, data=pixels.reshape(-1))
    return bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/Image"))


def yuv422(pixels: np.ndarray, order: str) -> bytes:
    """Packed 4:2:2 of an RGB picture (even width) in BT.601 limited range, from the standard's
    formula (chroma averaged over each pixel pair); `order` "UYVY" (ROS yuv422) or "YUYV"."""
    rgb = pixels.astype(np.float64) / 255.0
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    y = 16 + 65.481 * r + 128.553 * g + 24.966 * b
    u = 128 - 37.797 * r - 74.203 * g + 112.0 * b
    v = 128 + 112.0 * r - 93.786 * g - 18.214 * b
    pair = lambda c: (c[:, 0::2] + c[:, 1::2]) / 2  # noqa: E731
    planes = {"Y0": y[:, 0::2], "Y1": y[:, 1::2], "U": pair(u), "V": pair(v)}
    names = ["U", "Y0", "V", "Y1"] if order == "UYVY" else ["Y0", "U", "Y1", "V"]
    out = np.stack([planes[n] for n in names], axis=-1)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8).tobytes()


def image_msg(encoding: str, width: int, height: int, step: int, data: bytes, h) -> bytes:
    msg = T["sensor_msgs/msg/Image"](header=h, height=height, width=width, encoding=encoding,
                                     is_bigendian=0, step=step, data=np.frombuffer(data, dtype=np.uint8))
    return bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/Image"))


def compressed(data: bytes, h) -> bytes:
    msg = T["sensor_msgs/msg/CompressedImage"](header=h, format="jpeg",
                                               data=np.frombuffer(data, dtype=np.uint8))
    return bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/CompressedImage"))


def affordances(payload: bytes):
    return TS.deserialize_cdr(payload, "sea_msgs/msg/Affordances")


def listening_ports() -> set[int]:
    """This process's TCP ports listening on 127.0.0.1."""
    return {c.laddr.port for c in psutil.Process().net_connections(kind="tcp")
            if c.status == psutil.CONN_LISTEN and c.laddr.ip == "127.0.0.1"}


class Robot:
    """The robot's side: a Zenoh peer listening on a loopback port the OS picks."""

    def __init__(self):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        before = listening_ports()
        self.session = zenoh.open(conf)
        ports = listening_ports() - before
        assert len(ports) == 1, f"expected the Zenoh peer's one new listening port, found {ports}"
        self.endpoint = f"tcp/127.0.0.1:{ports.pop()}"
        self.answers = []  # (Affordances, attachment bytes)
        self.heatmaps = []
        self.lock = threading.Lock()
        self.gid = bytes(range(16))
        self.seq = 0
        self.subs = {}

    def listen(self, output: str):
        """Collects the answers (and heatmaps) published on `output` (once per topic)."""
        if output in self.subs:
            return

        def on_answer(sample):
            with self.lock:
                self.answers.append((affordances(bytes(sample.payload.to_bytes())),
                                     bytes(sample.attachment.to_bytes())))

        def on_heatmap(sample):
            with self.lock:
                self.heatmaps.append(TS.deserialize_cdr(bytes(sample.payload.to_bytes()), "sensor_msgs/msg/Image"))

        self.subs[output] = [
            self.session.declare_subscriber(key(output, "sea_msgs/msg/Affordances", AFFORDANCES_HASH), on_answer),
            self.session.declare_subscriber(key(output + "/heatmap", "sensor_msgs/msg/Image", IMAGE_HASH), on_heatmap),
        ]

    def publisher(self, topic: str, ros_type: str, hash_: str):
        """A camera publisher that never drops a frame itself (Zenoh's default, dropping
        under congestion, would lose frames before sea-serve sees them, and the tests count
        what sea-serve does with every frame)."""
        return self.session.declare_publisher(key(topic, ros_type, hash_),
                                              congestion_control=zenoh.CongestionControl.BLOCK)

    def put(self, publisher, payload: bytes):
        self.seq += 1
        publisher.put(payload, attachment=attachment(self.seq, self.gid))

    def tokens(self) -> list[str]:
        return [str(r.ok.key_expr) for r in self.session.liveliness().get("@ros2_lv/**", timeout=5) if r.ok]

    def wait_answers(self, n: int, what: str) -> list:
        wait_for(lambda: len(self.answers) >= n, what)
        with self.lock:
            return list(self.answers)


@pytest.fixture(scope="module")
def robot():
    r = Robot()
    yield r
    r.session.close()


@pytest.fixture(scope="module")
def ros_server(sea_serve_binary, robot):
    with Server(sea_serve_binary, "--ros2", "--zenoh-connect", robot.endpoint,
                "--ros-input", "/camera/image_raw;/camera/image_raw/compressed,output=/camera/jpeg_answers",
                "--ros-top-k", "3", "--stream-max-inflight", "1") as server:
        yield server


def http_answer(server, body: bytes, content_type: str) -> dict:
    req = urllib.request.Request(f"http://{server.http}/v1/affordance?top_k=3", data=body,
                                 headers={"Content-Type": content_type})
    return json.load(urllib.request.urlopen(req, timeout=TIMEOUT))


def same_answer(msg, http: dict) -> None:
    assert msg.outcome == OK, (msg.error_code, msg.error_message)
    got = [(i.caption, round(i.score, 4)) for i in msg.intentions]
    want = [(p["caption"], round(p["score"], 4)) for p in http["predictions"]]
    assert got == want
    top = http["predictions"][0]["heatmap"]
    assert (msg.intentions[0].peak_x, msg.intentions[0].peak_y) == (top["peak"]["x"], top["peak"]["y"])
    assert (msg.image_width, msg.image_height) == (http["image"]["width"], http["image"]["height"])


def test_the_node_and_its_entities_are_in_the_graph_as_rmw_zenoh_spells_them(ros_server, robot):
    def ours():
        return [t for t in robot.tokens() if "/sea_serve" in t]

    wait_for(lambda: len(ours()) >= 8, "sea-serve's liveliness tokens")
    tokens = ours()
    node = next(t for t in tokens if "/NN/" in t)
    _, domain, zid, nid, eid, kind, enclave, ns, name = node.split("/")
    assert (domain, nid, eid, kind, enclave, ns, name) == ("0", "0", "0", "NN", "%", "%", "sea_serve")
    prefix = f"@ros2_lv/0/{zid}/0/"
    suffixes = {t[len(prefix):].split("/", 1)[1] for t in tokens if t != node}
    assert suffixes == {
        f"MS/%/%/sea_serve/%camera%image_raw/sensor_msgs::msg::dds_::Image_/{IMAGE_HASH}/2::,1:,:,:,,",
        f"MP/%/%/sea_serve/%camera%image_raw%affordances/sea_msgs::msg::dds_::Affordances_/{AFFORDANCES_HASH}/::,10:,:,:,,",
        f"MP/%/%/sea_serve/%camera%image_raw%affordances%heatmap/sensor_msgs::msg::dds_::Image_/{IMAGE_HASH}/::,10:,:,:,,",
        f"MS/%/%/sea_serve/%camera%image_raw%compressed/sensor_msgs::msg::dds_::CompressedImage_/{COMPRESSED_HASH}/2::,1:,:,:,,",
        f"MP/%/%/sea_serve/%camera%jpeg_answers/sea_msgs::msg::dds_::Affordances_/{AFFORDANCES_HASH}/::,10:,:,:,,",
        f"MP/%/%/sea_serve/%camera%jpeg_answers%heatmap/sensor_msgs::msg::dds_::Image_/{IMAGE_HASH}/::,10:,:,:,,",
        f"SS/%/%/sea_serve/%sea_serve%query/sea_msgs::srv::dds_::Query_/{QUERY_HASH}/::,10:,:,:,,",
    }


def test_frames_are_answered_as_http_answers_the_same_pixels_with_the_header_copied(ros_server, robot):
    robot.listen("/camera/image_raw/affordances")
    raw = robot.publisher("/camera/image_raw", "sensor_msgs/msg/Image", IMAGE_HASH)
    wait_for(lambda: raw.matching_status.matching, "sea-serve's camera subscription matching")
    pixels = np.asarray(PILImage.open(PHOTO).convert("RGB"))
    robot.put(raw, rgb8(pixels, header(1_765_000_000, 42)))
    [(msg, att)] = robot.wait_answers(1, "the answer to an rgb8 frame")
    png = io.BytesIO()
    PILImage.fromarray(pixels).save(png, format="PNG")
    http = http_answer(ros_server, png.getvalue(), "image/png")
    same_answer(msg, http)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (1_765_000_000, 42, "camera_optical")
    assert msg.model_name == "sea-tiny"
    assert len(att) == 33 and att[16] == 16 and int.from_bytes(att[:8], "little") == 1
    wait_for(lambda: len(robot.heatmaps) >= 1, "the heatmap image")
    h = robot.heatmaps[0]
    assert (h.encoding, h.width, h.height, h.step) == ("mono8", pixels.shape[1], pixels.shape[0], pixels.shape[1])
    assert h.header.stamp.nanosec == 42 and int(np.asarray(h.data).max()) == 255
    # mono8 carries the very pixels of the HTTP answer's PNG heatmap.
    http_map = PILImage.open(io.BytesIO(base64.b64decode(http["predictions"][0]["heatmap"]["data"])))
    assert np.array_equal(np.asarray(h.data, dtype=np.uint8).reshape(h.height, h.width), np.asarray(http_map))


def readyz(server) -> tuple[int, dict]:
    try:
        r = urllib.request.urlopen(f"http://{server.http}/readyz", timeout=TIMEOUT)
        return r.status, json.load(r)
    except urllib.error.HTTPError as e:
        return e.code, json.load(e)


def test_readyz_reports_the_zenoh_link_and_waits_for_it_when_required(ros_server, sea_serve_binary):
    # Linked, not required: reported (within a poll of 0.5 s), ready.
    up = re.compile(r"up: 0 Zenoh router\(s\), [1-9]\d* peer\(s\)")
    wait_for(lambda: up.fullmatch(readyz(ros_server)[1]["links"]["ros2"]), "the link reported up")
    assert readyz(ros_server)[0] == 200
    peer = Robot()
    try:
        with Server(sea_serve_binary, "--ros2", "--zenoh-connect", peer.endpoint, "--ros-node-name", "sea_serve_link",
                    "--ros-input", "/camera_link/image_raw", "--ros-query-service", "", "--ros-require-link") as server:
            # Ready once linked (Server waited for it); the peer leaves, readiness follows.
            assert up.fullmatch(readyz(server)[1]["links"]["ros2"])
            peer.session.close()
            wait_for(lambda: readyz(server)[0] == 503, "not ready once the only peer has gone")
            code, body = readyz(server)
            assert body["status"] == "not_ready"
            assert body["links"]["ros2"] == (
                f"down: no Zenoh router or peer connected (connect: [{peer.endpoint}], listen: [])")
            # The log says so too: each change of the link, once.
            changes = [json.loads(line)["fields"] for line in server.log().splitlines()
                       if '"link changed"' in line]
            assert [(c["up"], c["required"]) for c in changes][-1] == (False, True), changes
            assert any(c["up"] for c in changes), changes
    finally:
        peer.session.close()


def test_a_png_heatmap_goes_out_as_image_transport_compressed_with_the_bytes_http_sends(sea_serve_binary, robot):
    topic = "/camera_png/image_raw"
    got = []

    def on_heatmap(sample):
        got.append(TS.deserialize_cdr(bytes(sample.payload.to_bytes()), "sensor_msgs/msg/CompressedImage"))

    sub = robot.session.declare_subscriber(
        key(topic + "/affordances/heatmap/compressed", "sensor_msgs/msg/CompressedImage", COMPRESSED_HASH),
        on_heatmap)
    try:
        with Server(sea_serve_binary, "--ros2", "--zenoh-connect", robot.endpoint, "--ros-node-name", "sea_serve_png",
                    "--ros-input", topic, "--ros-query-service", "", "--ros-heatmap", "png") as server:
            raw = robot.publisher(topic, "sensor_msgs/msg/Image", IMAGE_HASH)
            wait_for(lambda: raw.matching_status.matching, "the png server's camera subscription matching")
            pixels = np.asarray(PILImage.open(PHOTO).convert("RGB"))
            robot.put(raw, rgb8(pixels, header(1_765_000_001, 7)))
            wait_for(lambda: len(got) >= 1, "the compressed heatmap")
            png = io.BytesIO()
            PILImage.fromarray(pixels).save(png, format="PNG")
            http = http_answer(server, png.getvalue(), "image/png")
            h = got[0]
            assert h.format == "mono8; png compressed "
            assert (h.header.stamp.sec, h.header.stamp.nanosec) == (1_765_000_001, 7)
            assert bytes(h.data) == base64.b64decode(http["predictions"][0]["heatmap"]["data"])
            raw.undeclare()
    finally:
        sub.undeclare()


def test_answers_go_out_as_vision_msgs_beside_a_latched_label_info_of_the_model(sea_serve_binary, robot):
    topic = "/camera_vision/image_raw"
    out = topic + "/affordances"
    answers, classes, labels = [], [], []

    def collect(into, ros_type):
        return lambda sample: into.append(TS.deserialize_cdr(bytes(sample.payload.to_bytes()), ros_type))

    subs = [
        robot.session.declare_subscriber(key(out, "sea_msgs/msg/Affordances", AFFORDANCES_HASH),
                                         collect(answers, "sea_msgs/msg/Affordances")),
        robot.session.declare_subscriber(key(out + "/classification", "vision_msgs/msg/Classification",
                                             CLASSIFICATION_HASH), collect(classes, "vision_msgs/msg/Classification")),
    ]
    try:
        with Server(sea_serve_binary, "--ros2", "--zenoh-connect", robot.endpoint, "--ros-node-name", "sea_serve_vision",
                    "--ros-input", topic, "--ros-query-service", "", "--ros-top-k", "5",
                    "--ros-classification") as server:
            wanted = {
                f"%camera_vision%image_raw%affordances%classification/vision_msgs::msg::dds_::Classification_/"
                f"{CLASSIFICATION_HASH}/::,10:,:,:,,",
                # Latched, as rclcpp::QoS(1).transient_local() announces it.
                f"%camera_vision%image_raw%affordances%label_info/vision_msgs::msg::dds_::LabelInfo_/"
                f"{LABEL_INFO_HASH}/:1:,1:,:,:,,",
            }
            wait_for(lambda: wanted <= {t.split("/sea_serve_vision/", 1)[1] for t in robot.tokens()
                                        if "/sea_serve_vision/" in t}, "the vision_msgs publishers in the graph")
            raw = robot.publisher(topic, "sensor_msgs/msg/Image", IMAGE_HASH)
            wait_for(lambda: raw.matching_status.matching, "the vision server's camera subscription matching")
            pixels = np.asarray(PILImage.open(PHOTO).convert("RGB"))
            robot.put(raw, rgb8(pixels, header(1_765_000_002, 9)))
            wait_for(lambda: answers and classes, "the answer and its classification")
            [answer], [c] = answers, classes
            assert (c.header.stamp.sec, c.header.stamp.nanosec, c.header.frame_id) == (1_765_000_002, 9, "camera_optical")
            # A subscriber that joins now, after the labels went out, still gets them (transient
            # local: zenoh-ext's history from the publisher's cache, as rmw_zenoh's subscribers ask).
            late = zenoh.ext.declare_advanced_subscriber(
                robot.session, key(out + "/label_info", "vision_msgs/msg/LabelInfo", LABEL_INFO_HASH),
                collect(labels, "vision_msgs/msg/LabelInfo"),
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True))
            wait_for(lambda: labels, "the latched labels for a late subscriber")
            model = json.load(urllib.request.urlopen(f"http://{server.http}/v1/models/sea-tiny", timeout=TIMEOUT))
            names = [f"{p['action']} {p['object']}" for p in model["pairs"]]
            assert [(v.class_id, v.class_name) for v in labels[0].class_map] == list(enumerate(names))
            assert len(labels) == 1
            # One hypothesis per intention of a listed pair, in rank order, with its score.
            got = [(names[int(h.class_id)], h.score) for h in c.results]
            want = [(f"{i.action} {i.object}", i.score) for i in answer.intentions if i.known_pair]
            assert got == want and len(got) >= 1
            late.undeclare()
            raw.undeclare()
    finally:
        for sub in subs:
            sub.undeclare()


def zenoh_port(server) -> int:
    """The one TCP port `server` listens on besides its HTTP and gRPC ones."""
    ours = {int(server.http.rsplit(":", 1)[1]), int(server.grpc.rsplit(":", 1)[1])}
    ports = {c.laddr.port for c in psutil.Process(server.proc.pid).net_connections(kind="tcp")
             if c.status == psutil.CONN_LISTEN} - ours
    assert len(ports) == 1, f"expected one Zenoh listening port, found {ports}"
    return ports.pop()


def test_readiness_held_for_the_link_is_logged_when_the_link_comes_up(sea_serve_binary):
    # No router to connect to: sea-serve listens, and a peer connects to it once it is warm.
    with Server(sea_serve_binary, "--ros2", "--zenoh-connect", "", "--zenoh-listen", "tcp/127.0.0.1:0",
                "--ros-node-name", "sea_serve_late", "--ros-input", "/camera_late/image_raw",
                "--ros-query-service", "", "--ros-require-link", ready=False) as server:
        wait_for(lambda: "not ready until the required links are up" in server.log(), "the warm models, held back")
        assert readyz(server)[0] == 503 and "models warm, ready" not in server.log()
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{zenoh_port(server)}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        peer = zenoh.open(conf)
        try:
            wait_for(lambda: readyz(server)[0] == 200, "ready once a peer is linked")
            wait_for(lambda: "models warm, ready" in server.log(), "the start-up line, once the link is up")
            [line] = [json.loads(line) for line in server.log().splitlines() if '"models warm, ready"' in line]
            assert line["fields"]["links"] == '["ros2"]'
        finally:
            peer.close()


def test_yuv422_frames_in_both_byte_orders_are_answered_as_http_answers_the_same_frame(ros_server, robot):
    robot.listen("/camera/image_raw/affordances")
    before = len(robot.answers)
    raw = robot.publisher("/camera/image_raw", "sensor_msgs/msg/Image", IMAGE_HASH)
    wait_for(lambda: raw.matching_status.matching, "sea-serve's camera subscription matching")
    pixels = np.asarray(PILImage.open(PHOTO).convert("RGB"))
    height, width, _ = pixels.shape
    assert width % 2 == 0
    frames = {"yuv422": yuv422(pixels, "UYVY"), "yuv422_yuy2": yuv422(pixels, "YUYV")}
    for n, (encoding, data) in enumerate(frames.items()):
        robot.put(raw, image_msg(encoding, width, height, 2 * width, data, header(300 + n, 0)))
        answers = robot.wait_answers(before + n + 1, f"the answer to a {encoding} frame")
        msg = answers[before + n][0]
        assert msg.header.stamp.sec == 300 + n
        req = urllib.request.Request(
            f"http://{ros_server.http}/v1/affordance?top_k=3&pixel_format={encoding}&width={width}&height={height}",
            data=data, headers={"Content-Type": "application/octet-stream"})
        same_answer(msg, json.load(urllib.request.urlopen(req, timeout=TIMEOUT)))
    # Both byte orders carry the same samples, so they are read as the same picture, and it is
    # the photograph's: the same top intention as its RGB pixels, scores within rounding.
    [uyvy, yuyv] = [m for m, _ in robot.answers[before:before + 2]]
    assert [(i.caption, i.score) for i in uyvy.intentions] == [(i.caption, i.score) for i in yuyv.intentions]
    png = io.BytesIO()
    PILImage.fromarray(pixels).save(png, format="PNG")
    rgb = http_answer(ros_server, png.getvalue(), "image/png")["predictions"][0]
    assert uyvy.intentions[0].caption == rgb["caption"]
    assert abs(uyvy.intentions[0].score - rgb["score"]) < 0.02, (uyvy.intentions[0].score, rgb["score"])


def test_compressed_frames_are_answered_as_http_answers_the_same_jpeg(ros_server, robot):
    robot.listen("/camera/jpeg_answers")
    before = len(robot.answers)
    jpeg = robot.publisher("/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage", COMPRESSED_HASH)
    wait_for(lambda: jpeg.matching_status.matching, "sea-serve's compressed subscription matching")
    data = PHOTO.read_bytes()
    robot.put(jpeg, compressed(data, header(7, 8, "front")))
    answers = robot.wait_answers(before + 1, "the answer to a compressed frame")
    msg = answers[before][0]
    same_answer(msg, http_answer(ros_server, data, "image/jpeg"))
    assert (msg.header.stamp.sec, msg.header.frame_id) == (7, "front")


def test_a_30_fps_camera_for_10_s_gets_every_answer_in_order_with_its_stamp(ros_server, robot):
    robot.listen("/camera/image_raw/affordances")
    raw = robot.publisher("/camera/image_raw", "sensor_msgs/msg/Image", IMAGE_HASH)
    wait_for(lambda: raw.matching_status.matching, "sea-serve's camera subscription matching")
    pixels = np.asarray(PILImage.open(PHOTO).convert("RGB"))
    with robot.lock:
        robot.answers.clear()
    frames = 'sea_stream_frames_total{transport="ros2"}'
    dropped_series = 'sea_stream_frames_total{transport="ros2",status="DROPPED"}'
    before, dropped_before = metric(ros_server.http, frames), metric(ros_server.http, dropped_series)
    start = time.monotonic()
    for n in range(300):
        robot.put(raw, rgb8(pixels, header(1000 + n, 0, "camera_optical")))
        time.sleep(max(0.0, start + (n + 1) / 30 - time.monotonic()))  # the camera's own clock
    # Every frame is accounted for: answered (the answers reach the robot after they are
    # counted), superseded, or dropped unread; the newest is always answered.
    wait_for(lambda: metric(ros_server.http, frames) >= before + 300, "all 300 frames counted")
    dropped = metric(ros_server.http, dropped_series) - dropped_before
    wait_for(lambda: len(robot.answers) + dropped >= 300, "every frame not dropped answered")
    stamps = [m.header.stamp.sec for m, _ in robot.answers if m.outcome in (OK, SUPERSEDED)]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps), "answers in frame order"
    assert set(stamps) <= set(range(1000, 1300))
    ok = sum(m.outcome == OK for m, _ in robot.answers)
    assert ok >= 1 and stamps[-1] == 1299, "the last frame is answered"
    assert len(robot.answers) + dropped == 300


def test_a_burst_faster_than_the_model_keeps_the_newest_frames_and_counts_the_rest(ros_server, robot):
    robot.listen("/camera/image_raw/affordances")
    raw = robot.publisher("/camera/image_raw", "sensor_msgs/msg/Image", IMAGE_HASH)
    wait_for(lambda: raw.matching_status.matching, "sea-serve's camera subscription matching")
    big = np.asarray(PILImage.open(PHOTO).convert("RGB").resize((1920, 1080)))
    with robot.lock:
        robot.answers.clear()
    frames = 'sea_stream_frames_total{transport="ros2"}'
    before = {s: metric(ros_server.http, f'sea_stream_frames_total{{transport="ros2",status="{s}"}}')
              for s in ("DROPPED", "OK")}
    total = metric(ros_server.http, frames)
    payloads = [rgb8(big, header(5000 + n, 0)) for n in range(30)]
    for p in payloads:  # back to back: far faster than one model thread answers 1080p frames
        robot.put(raw, p)
    wait_for(lambda: metric(ros_server.http, frames) >= total + 30, "all 30 frames counted")
    dropped = metric(ros_server.http, 'sea_stream_frames_total{transport="ros2",status="DROPPED"}') - before["DROPPED"]
    # Answers reach the robot after they are counted: wait for all of them.
    wait_for(lambda: len(robot.answers) + dropped >= 30, "every frame not dropped answered")
    answers = [m for m, _ in robot.answers]
    stamps = [m.header.stamp.sec for m in answers]
    assert stamps == sorted(stamps) and stamps[-1] == 5029, "answers in order, the newest frame answered"
    assert answers[-1].outcome == OK
    superseded = sum(m.outcome == SUPERSEDED for m in answers)
    assert dropped + superseded >= 1, "a burst of 30 1080p frames outpaces one frame in flight"
    assert len(answers) + dropped == 30, "every frame answered or counted as dropped"


SERVICE = key("/sea_serve/query", "sea_msgs/srv/Query", QUERY_HASH)


def query_payload() -> bytes:
    """A Query request: "where would I pour?" on the photograph's JPEG."""
    request = T["sea_msgs/msg/Query_Request"](
        image=T["sensor_msgs/msg/Image"](header=header(0, 0, ""), height=0, width=0, encoding="", is_bigendian=0,
                                         step=0, data=np.zeros(0, dtype=np.uint8)),
        compressed_image=T["sensor_msgs/msg/CompressedImage"](
            header=header(5, 6, "wrist"), format="jpeg", data=np.frombuffer(PHOTO.read_bytes(), dtype=np.uint8)),
        action="pour", object="", text="", top_k=5, threshold=-1.0)
    return bytes(TS.serialize_cdr(request, "sea_msgs/msg/Query_Request"))


def test_the_query_service_answers_intent_queries(ros_server, robot):
    service = SERVICE
    payload = query_payload()

    def ask(body: bytes, seq: int):
        replies = list(robot.session.get(service, payload=body, attachment=attachment(seq, robot.gid), timeout=TIMEOUT))
        assert len(replies) == 1 and replies[0].ok, replies
        r = replies[0].ok
        return (TS.deserialize_cdr(bytes(r.payload.to_bytes()), "sea_msgs/msg/Query_Response").affordances,
                bytes(r.attachment.to_bytes()))

    wait_for(lambda: any("/SS/" in t for t in robot.tokens()), "the service in the graph")
    answer, att = ask(payload, 41)
    assert answer.outcome == OK, (answer.error_code, answer.error_message)
    assert {i.action for i in answer.intentions} == {"pour"} and answer.intentions
    assert answer.intentions[0].has_heatmap
    assert (answer.header.stamp.sec, answer.header.frame_id) == (5, "wrist")
    assert int.from_bytes(att[:8], "little") == 41 and att[17:] == robot.gid, "the client's sequence and GID echoed"
    assert metric(ros_server.http, 'sea_requests_total{route="ros2:Query",status="OK"}') >= 1
    bad, _ = ask(payload[: len(payload) // 2], 42)
    assert (bad.outcome, bad.error_code) == (ERROR, "bad_request") and "not a valid message" in bad.error_message


@pytest.mark.parametrize("make, code, says", [
    (lambda good: good[:40], "bad_request", "not a valid message"),
    (lambda good: rgb8_with(width=3, height=2, step=7, data=bytes(18)), "undecodable_image", "row_stride"),
    (lambda good: rgb8_with(width=3, height=2, step=9, data=bytes(18), encoding="bayer_rggb8"), "invalid_options", "Bayer"),
    (lambda good: rgb8_with(width=3, height=2, step=6, data=bytes(12), encoding="mono16"), "invalid_options", "8-bit"),
    (lambda good: rgb8_with(width=3, height=2, step=6, data=bytes(12), encoding="yuv422"), "undecodable_image", "even"),
    (lambda good: rgb8_with(width=4, height=2, step=4, data=bytes(12), encoding="nv12"), "invalid_options", "4:2:2"),
    (lambda good: rgb8_with(width=100_000, height=1, step=300_000, data=bytes(300_000)), "too_large", ""),
])
def test_bad_frames_are_refused_by_name_and_the_node_keeps_serving(ros_server, robot, make, code, says):
    robot.listen("/camera/image_raw/affordances")
    raw = robot.publisher("/camera/image_raw", "sensor_msgs/msg/Image", IMAGE_HASH)
    wait_for(lambda: raw.matching_status.matching, "sea-serve's camera subscription matching")
    pixels = np.asarray(PILImage.open(PHOTO).convert("RGB"))
    good = rgb8(pixels, header(77, 0))
    with robot.lock:
        robot.answers.clear()
    robot.put(raw, make(good))
    [(bad, _)] = robot.wait_answers(1, "the error outcome")
    assert bad.outcome == ERROR and bad.error_code == code and says in bad.error_message, (bad.error_code, bad.error_message)
    robot.put(raw, good)
    answers = robot.wait_answers(2, "the next good frame answered")
    assert answers[1][0].outcome == OK and answers[1][0].header.stamp.sec == 77


def rgb8_with(width, height, step, data, encoding="rgb8") -> bytes:
    msg = T["sensor_msgs/msg/Image"](header=header(1, 2), height=height, width=width, encoding=encoding,
                                     is_bigendian=0, step=step, data=np.frombuffer(data, dtype=np.uint8))
    return bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/Image"))


def test_sigterm_drains_the_transport_and_leaves_the_graph(ros_server, robot):
    # Queries in flight, queued and beyond the queue when SIGTERM comes: each still gets its
    # one reply (an answer, or why not: the queue was full, the server is shutting down).
    payload = query_payload()
    pending = [robot.session.get(SERVICE, payload=payload, attachment=attachment(100 + i, robot.gid), timeout=TIMEOUT)
               for i in range(12)]
    # The last query's first reply (refused at once beyond the queue, or answered): one session
    # delivers in order, so every query has reached the server; then SIGTERM.
    last = pending[-1].recv()
    ros_server.proc.send_signal(signal.SIGTERM)
    for i, replies in enumerate(pending):
        replies = [r for r in ([last] if i == len(pending) - 1 else []) + list(replies) if r.ok]
        assert len(replies) == 1, f"query {i}: {len(replies)} replies"
        answer = TS.deserialize_cdr(bytes(replies[0].ok.payload.to_bytes()), "sea_msgs/msg/Query_Response").affordances
        assert answer.outcome == OK or answer.error_code in ("not_ready", "overloaded"), answer.error_message
    assert ros_server.proc.wait(timeout=TIMEOUT) == 0, ros_server.log()
    assert status(f"http://{ros_server.http}/readyz", timeout=2) is None
    wait_for(lambda: not [t for t in robot.tokens() if "/sea_serve" in t], "sea-serve's tokens gone from the graph")
