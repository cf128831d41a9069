//! A client for sea-serve: one camera image in, the robot's ranked intentions out ("I will
//! cut with the knife"), each with a heatmap of where on the object the action happens.
//!
//! ```
//! use sea_client::{Client, Options};
//!
//! # include!(concat!(env!("CARGO_MANIFEST_DIR"), "/doctest/server.rs"));
//! # #[tokio::main(flavor = "current_thread")]
//! # async fn main() -> Result<(), sea_client::Error> {
//! # let server = doc_server(&["--api-key", "secret"]);
//! # let url = server.url.as_str();
//! let client = Client::builder(url).api_key("secret").connect().await?; // http://host:50051
//! let frame = image::RgbImage::new(640, 480); // a camera's pixels: sent raw, not encoded
//! let answer = client.predict(frame, Options::new().top_k(3).action("pour")).await?;
//! let best = &answer.intentions[0];
//! println!("{} ({:.0} %)", best.caption, best.score * 100.0);
//! if let Some(map) = &best.heatmap {
//!     let (x, y) = map.peak.unwrap_or_default();
//!     println!("at {:?} in the image", map.to_image(x, y));
//! }
//! # assert!(answer.intentions.iter().all(|i| i.action == "pour" && i.caption.starts_with("I will ")));
//! # Ok(())
//! # }
//! ```
//!
//! Every call fails with one [`Error`], which carries the server's machine [`Code`]. Unary
//! calls retry on UNAVAILABLE (busy, over budget, not ready) within their deadline, waiting
//! what the server's `retry-after` says; streams answer every frame in order, a frame the
//! server skipped ([`Code::Stale`], [`Code::Superseded`]) as that frame's error.

mod answer;
mod client;
mod error;
mod image;
mod options;

/// The generated `sea.v1` messages and stub, for what the typed API does not cover.
pub mod pb {
    tonic::include_proto!("sea.v1");
}

pub use answer::{
    Answer, Heatmap, Intention, ModelVersion, NearestCaption, Query, ServerInfo, Timing,
};
pub use client::{API_VERSION, Client, ClientBuilder, Frame, StreamAnswer};
pub use error::{Code, Error};
pub use image::{Image, PixelFormat, RawImage};
pub use options::{HeatmapEncoding, HeatmapScope, Options, Ranking, StreamOptions};
pub use pb::ModelInfo;
