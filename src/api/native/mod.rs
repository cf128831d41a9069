//! The native `sea.v1` API: `POST /v1/affordance`, `GET /v1/model` and `GET /v1/server` over HTTP (`http`,
//! with its wire types in `types` and `model`, described by `openapi`), the bundle's
//! example images (`samples`), and the `sea.v1.Affordance` gRPC service (`grpc`).

pub mod grpc;
pub mod http;
pub mod model;
pub mod openapi;
pub mod samples;
pub mod types;

/// The server's name, as `GET /v1/server`, `GetServer` and OIP's server metadata give it.
pub const SERVER_NAME: &str = "sea-serve";
/// The server's release (the crate's version).
pub const SERVER_VERSION: &str = env!("CARGO_PKG_VERSION");
/// The native API versions this server speaks; clients check theirs is here on connect.
pub const API_VERSIONS: [&str; 1] = ["sea.v1"];
