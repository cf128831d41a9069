"""The ROS 2 wire fixture the Rust side is tested against (tests/fixtures/ros2/wire.json)
is what rosbags computes from ROS 2 Jazzy's types and ros/sea_msgs's files: change a .msg
file and this fails until the fixture is regenerated (`python tests/python/ros2_wire.py`),
after which the Rust tests (`api::ros2`) fail until its types follow."""

import json

import ros2_wire


def test_the_committed_fixture_is_what_rosbags_computes_from_the_msg_files():
    committed = json.loads(ros2_wire.FIXTURE.read_text())
    assert committed == ros2_wire.compute(), (
        "tests/fixtures/ros2/wire.json is stale: run `python tests/python/ros2_wire.py`"
    )


def test_the_standard_type_hashes_are_jazzys():
    # As `ros2 topic info -v` prints them on Jazzy (and as rmw_zenoh puts them in keys).
    hashes = ros2_wire.compute()["hashes"]
    assert hashes["sensor_msgs/msg/Image"] == (
        "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
    )
    assert hashes["std_msgs/msg/Header"] == (
        "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01"
    )
    # vision_msgs is not in rosbags' store: registered from its 4.1.1 fields, it hashes as
    # published lists of Jazzy's hashes give it.
    assert hashes["vision_msgs/msg/Classification"] == (
        "RIHS01_f74db28d0eaef3afb78f48bf2161cd709a1383a0309d3454383b25be11345143"
    )


def test_the_query_service_parses_and_answers_with_affordances():
    ts = ros2_wire.typestore()
    request = [name for name, _ in ts.fielddefs["sea_msgs/msg/Query_Request"][1]]
    assert request[:3] == ["image", "compressed_image", "action"]
    ((name, (_, type_name)),) = ts.fielddefs["sea_msgs/msg/Query_Response"][1]
    assert (name, type_name) == ("affordances", "sea_msgs/msg/Affordances")


def test_service_hashes_are_computed_as_rosidl_does():
    # rmw_zenoh's design document: `2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/RIHS01_e118…`.
    assert ros2_wire.service_hash("example_interfaces/srv/AddTwoInts", "int64 a\nint64 b\n", "int64 sum\n") == (
        "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"
    )
