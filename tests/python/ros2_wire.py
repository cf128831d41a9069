"""The ROS 2 wire facts sea-serve's Rust side is tested against, computed independently of
it with rosbags (a pure-Python CDR serializer with ROS 2 Jazzy's standard message types):
the RIHS01 type hashes of the messages sea-serve reads and writes and of its Query service
(`service_hash`), and the CDR bytes of sample messages, including ros/sea_msgs's own types
registered from their .msg and .srv files and the four vision_msgs types sea-serve writes
(not in rosbags' Jazzy store: registered from their fields in vision_msgs 4.1.1, Jazzy's
release, below).

`python tests/python/ros2_wire.py` rewrites tests/fixtures/ros2/wire.json; the test
`test_ros2_wire.py` checks the committed file equals what this computes, and the Rust unit
tests (`api::ros2`) check their encodings and constants against the file.
"""

import json
import sys
from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

REPO = Path(__file__).resolve().parents[2]
MSGS = REPO / "ros" / "sea_msgs"
FIXTURE = REPO / "tests" / "fixtures" / "ros2" / "wire.json"

STANDARD = [
    "std_msgs/msg/Header",
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/CompressedImage",
    "sensor_msgs/msg/RegionOfInterest",
]
OURS = ["sea_msgs/msg/Intention", "sea_msgs/msg/Affordances"]
# vision_msgs 4.1.1 (ros-perception/vision_msgs, Jazzy): the fields of the messages
# `--ros-classification` publishes (a type hash covers names and types only, not comments).
VISION = {
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/Classification": "std_msgs/Header header\nObjectHypothesis[] results\n",
    "vision_msgs/msg/VisionClass": "uint16 class_id\nstring class_name\n",
    "vision_msgs/msg/LabelInfo": "std_msgs/Header header\nvision_msgs/VisionClass[] class_map\nfloat32 threshold\n",
}


def typestore():
    """Jazzy's types plus sea_msgs from its files (a service as its _Request/_Response) and
    vision_msgs's four."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, fields in VISION.items():
        types.update(get_types_from_msg(fields, name))
    for path in sorted((MSGS / "msg").glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"sea_msgs/msg/{path.stem}"))
    request, response = (MSGS / "srv" / "Query.srv").read_text().split("\n---\n")
    # (Registered as the package's messages, so that names resolve as rosidl resolves them;
    # `service_hash` hashes the service itself.)
    types.update(get_types_from_msg(request, "sea_msgs/msg/Query_Request"))
    types.update(get_types_from_msg(response, "sea_msgs/msg/Query_Response"))
    ts.register(types)
    return ts


def service_hash(name: str, request: str, response: str, ts=None) -> str:
    """A service's RIHS01 hash (REP-2011), which rosbags computes for messages only: the hash
    of the type `pkg/srv/Name` with fields request_message, response_message and
    event_message, the event being `service_msgs/ServiceEventInfo info` plus the request and
    the response as bounded sequences of at most one. Two details rosidl has: the types keep
    `srv` in their names, and ServiceEventInfo's `char[16] client_gid` is `uint8[16]` in its
    description (rosidl's .msg adapter reads `char` as `uint8`). Checked against
    `example_interfaces/srv/AddTwoInts`'s published hash (test_ros2_wire.py)."""
    ts = ts or typestore()
    event_info = "service_msgs/msg/ServiceEventInfo"
    consts, _ = ts.fielddefs[event_info]
    info = get_types_from_msg(
        "uint8 event_type\nbuiltin_interfaces/Time stamp\nuint8[16] client_gid\nint64 sequence_number\n",
        event_info,
    )
    ts.fielddefs[event_info] = (consts, info[event_info][1])
    pkg, _, short = name.split("/")
    staged = f"{pkg}/msg/{short}Staged"  # parsed as a message, then renamed to pkg/srv/...
    types = {}
    types.update(get_types_from_msg(request, f"{staged}_Request"))
    types.update(get_types_from_msg(response, f"{staged}_Response"))
    types.update(get_types_from_msg(
        f"{event_info} info\n{staged}_Request[<=1] request\n{staged}_Response[<=1] response\n",
        f"{staged}_Event",
    ))
    types.update(get_types_from_msg(
        f"{staged}_Request request_message\n{staged}_Response response_message\n"
        f"{staged}_Event event_message\n",
        staged,
    ))

    def renamed(x):
        if isinstance(x, str):
            return x.replace(staged, name)
        if isinstance(x, (tuple, list)):
            return type(x)(renamed(i) for i in x)
        return x

    ts.register({renamed(k): renamed(v) for k, v in types.items()})
    return ts.hash_rihs01(name)


def samples(ts):
    """Sample messages (the Rust tests build the same values)."""
    t = ts.types
    Time = t["builtin_interfaces/msg/Time"]
    Header = t["std_msgs/msg/Header"]
    header = Header(stamp=Time(sec=1_765_000_000, nanosec=123_456_789), frame_id="camera_optical")
    image = t["sensor_msgs/msg/Image"](
        header=header,
        height=2,
        width=3,
        encoding="rgb8",
        is_bigendian=0,
        step=9,
        data=np.arange(18, dtype=np.uint8),
    )
    compressed = t["sensor_msgs/msg/CompressedImage"](
        header=header, format="jpeg", data=np.array([0xFF, 0xD8, 0xFF, 0xD9], dtype=np.uint8)
    )
    roi = t["sensor_msgs/msg/RegionOfInterest"]
    intention = t["sea_msgs/msg/Intention"](
        rank=1,
        action="cut_with",
        object="knife",
        caption="I will cut with the knife",
        score=0.75,
        action_score=0.5,
        object_score=0.875,
        known_pair=True,
        has_heatmap=True,
        peak_x=10,
        peak_y=20,
        bbox=roi(x_offset=4, y_offset=8, height=16, width=12, do_rectify=False),
        coverage=0.25,
        scale_x=2.0,
        scale_y=1.5,
    )
    affordances = t["sea_msgs/msg/Affordances"](
        header=header,
        model_name="sea-tiny",
        model_version="0.3.0",
        outcome=0,
        error_code="",
        error_message="",
        intentions=[intention],
        image_width=640,
        image_height=480,
        queue_ms=0.5,
        preprocess_ms=1.25,
        inference_ms=6.0,
        postprocess_ms=0.75,
    )
    empty = t["sensor_msgs/msg/Image"](
        header=Header(stamp=Time(sec=0, nanosec=0), frame_id=""),
        height=0,
        width=0,
        encoding="",
        is_bigendian=0,
        step=0,
        data=np.zeros(0, dtype=np.uint8),
    )
    query = t["sea_msgs/msg/Query_Request"](
        image=empty,
        compressed_image=compressed,
        action="pour",
        object="",
        text="hold the cup by its handle",
        top_k=3,
        threshold=-1.0,
    )
    hypothesis = t["vision_msgs/msg/ObjectHypothesis"]
    classification = t["vision_msgs/msg/Classification"](
        header=header,
        results=[hypothesis(class_id="7", score=0.75), hypothesis(class_id="12", score=0.125)],
    )
    vision_class = t["vision_msgs/msg/VisionClass"]
    label_info = t["vision_msgs/msg/LabelInfo"](
        header=Header(stamp=Time(sec=1_765_000_000, nanosec=5), frame_id=""),
        class_map=[vision_class(class_id=0, class_name="beat drum"),
                   vision_class(class_id=1, class_name="cut_with knife")],
        threshold=0.0,
    )
    return {
        "vision_msgs/msg/Classification": classification,
        "vision_msgs/msg/LabelInfo": label_info,
        "sensor_msgs/msg/Image": image,
        "sensor_msgs/msg/CompressedImage": compressed,
        "sea_msgs/msg/Affordances": affordances,
        "sea_msgs/srv/Query_Request": query,
        "sea_msgs/srv/Query_Response": t["sea_msgs/msg/Query_Response"](affordances=affordances),
    }


def compute():
    ts = typestore()
    hashes = {name: ts.hash_rihs01(name) for name in STANDARD + OURS + list(VISION)}
    request, response = (MSGS / "srv" / "Query.srv").read_text().split("\n---\n")
    hashes["sea_msgs/srv/Query"] = service_hash("sea_msgs/srv/Query", request, response)
    messages = {
        name: bytes(ts.serialize_cdr(msg, name.replace("/srv/", "/msg/"))).hex()
        for name, msg in samples(ts).items()
    }
    return {"hashes": hashes, "messages": messages}


def main():
    FIXTURE.write_text(json.dumps(compute(), indent=2, sort_keys=True) + "\n")
    print(f"wrote {FIXTURE}", file=sys.stderr)


if __name__ == "__main__":
    main()
