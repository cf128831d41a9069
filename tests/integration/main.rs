//! The integration tests: one binary (one link of ort, tonic and axum), a module per area.
//! Servers run in this process on port 0 (`common::start`) or as spawned `sea-serve`
//! processes that report the ports they bound (`common::Spawned`).

mod common;

mod auth;
mod bundle_errors;
mod cli;
mod client;
mod deadlines;
mod edges;
mod eval_cli;
mod flags;
mod fuzz_regressions;
mod golden;
mod grpc_api;
mod http_api;
mod instances;
mod intents;
mod jpeg_decode;
mod keys;
mod memory_budget;
mod observability;
mod oip;
mod openapi;
mod priority;
mod raw_frames;
mod readme;
mod record;
mod reload;
mod repository;
mod repository_memory;
mod samples;
mod traces;
