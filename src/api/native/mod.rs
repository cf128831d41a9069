//! The native `sea.v1` API: `POST /v1/affordance` and `GET /v1/model` over HTTP (`http`,
//! with its wire types in `types` and `model`, described by `openapi`), the bundle's
//! example images (`samples`), and the `sea.v1.Affordance` gRPC service (`grpc`).

pub mod grpc;
pub mod http;
pub mod model;
pub mod openapi;
pub mod samples;
pub mod types;
