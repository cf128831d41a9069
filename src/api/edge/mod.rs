//! What every surface of one transport shares: the one mapping of [`crate::SeaError`] per
//! transport, reading HTTP bodies within limits, the client's time budget (`grpc-timeout`,
//! `x-sea-deadline-ms`), answers that hold their memory reservation until sent, and wire
//! encodings of engine values.

pub mod grpc;
pub mod held;
pub mod http;

/// Heatmap values as the wire's raw form: float32 little-endian, row-major.
pub fn f32_le_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}
