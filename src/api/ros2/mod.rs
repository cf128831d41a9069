//! The ROS 2 wire, as robots running `rmw_zenoh_cpp` (Jazzy or later) speak it over Zenoh:
//! `wire` holds the names and framing (key expressions, liveliness tokens for the ROS graph,
//! QoS strings, the per-message attachment, RIHS01 type hashes), `msgs` the messages
//! sea-serve reads and writes (`sensor_msgs` images in, `ros/sea_msgs` out) as CDR, and
//! `translate` turns them into the engine's values and back. `wire` and `msgs` are tested
//! against `tests/fixtures/ros2/wire.json`, which rosbags computes from ROS 2's standard
//! types and the `.msg` files of `ros/sea_msgs` (`tests/python/ros2_wire.py`).
//!
//! The transport that uses them (subscribing to cameras, publishing answers, the query
//! service) is not built yet; nothing here opens a Zenoh session.

pub mod msgs;
pub mod translate;
pub mod wire;
