//! Fuzz target: see `harness::grpc_request`.
#![no_main]

#[path = "../harness.rs"]
mod harness;

libfuzzer_sys::fuzz_target!(|data: &[u8]| harness::grpc_request(data));
