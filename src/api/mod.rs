//! Transport edges: each turns a wire request into an [`crate::engine::PredictRequest`] and an
//! [`crate::engine::Prediction`] back into wire form, and maps [`crate::SeaError`] once.

pub mod auth;
pub mod grpc;
pub mod http;
pub mod listener;
pub mod oip;
pub mod openapi;
pub mod options;
pub mod state;
pub mod tls;
