//! Protocol translation: each surface turns a wire request into an engine request and the
//! engine's answer back into wire form. `edge` holds what every surface of one transport
//! shares (the one error mapping, body limits, the client's time budget from
//! `x-sea-deadline-ms` or `grpc-timeout`); `native` is the `sea.v1` API over HTTP and gRPC,
//! `oip` the Open Inference Protocol v2, `admin` the operators' routes, `ros2` the ROS 2 wire
//! (rmw_zenoh's key expressions, liveliness tokens and attachments; CDR messages). Router
//! and service assembly is `server`'s.

pub mod admin;
pub mod auth;
pub mod edge;
pub mod fair;
pub mod native;
pub mod oip;
pub mod ros2;
pub mod state;
