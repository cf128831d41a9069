//! A robot controller loop: streams every image of a folder to sea-serve over gRPC (as a
//! camera would send frames) and prints each frame's intentions and heatmap peak. With an
//! ACTION the controller states its goal and asks which object, and where (an intent query).
//!
//!     cargo run --example robot_client -- [FOLDER] [http://127.0.0.1:50051] [ACTION]

use std::time::Duration;

use sea_serve::api::native::grpc::pb::{self, affordance_client::AffordanceClient};
use tokio_stream::StreamExt;

#[tokio::main]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let folder = args
        .next()
        .unwrap_or_else(|| "models/sea-tiny/golden".into());
    let addr = args
        .next()
        .unwrap_or_else(|| "http://127.0.0.1:50051".into());
    // e.g. "pour": every frame answers "which object would I pour, and where on it?"
    let intent = args.next().map(|action| pb::Intent {
        action,
        ..Default::default()
    });
    let mut paths: Vec<_> = std::fs::read_dir(&folder)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            matches!(
                p.extension().and_then(|e| e.to_str()),
                Some("jpg" | "jpeg" | "png")
            )
        })
        .collect();
    paths.sort();
    let mut client = AffordanceClient::connect(addr).await?;
    let frames: Vec<pb::PredictRequest> = paths
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let image = std::fs::read(p).unwrap_or_default();
            pb::PredictRequest {
                image,
                frame_id: i as u64,
                top_k: 3,
                intent: intent.clone(),
                ..Default::default()
            }
        })
        .collect();
    // A camera at ~30 fps: one frame every 33 ms.
    let camera = tokio_stream::iter(frames).throttle(Duration::from_millis(33));
    let mut answers = client.predict_stream(camera).await?.into_inner();
    while let Some(answer) = answers.next().await {
        let a = answer?;
        let name = paths
            .get(a.frame_id as usize)
            .map(|p| p.display().to_string())
            .unwrap_or_default();
        if let Some(e) = a.error {
            println!(
                "frame {} {name}: error {}: {}",
                a.frame_id, e.code, e.message
            );
            continue;
        }
        println!("frame {} {name}", a.frame_id);
        for p in &a.predictions {
            let peak = p
                .heatmap
                .as_ref()
                .and_then(|h| h.peak.as_ref())
                .map(|q| format!(" at ({}, {})", q.x, q.y))
                .unwrap_or_default();
            println!("  {}. {} ({:.3}){peak}", p.rank, p.caption, p.score);
        }
    }
    Ok(())
}
