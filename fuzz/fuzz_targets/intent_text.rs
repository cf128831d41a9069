//! Fuzz target: see `harness::intent_text`.
#![no_main]

#[path = "../harness.rs"]
mod harness;

libfuzzer_sys::fuzz_target!(|data: &[u8]| harness::intent_text(data));
