//! A robot controller loop: streams every image of a folder to sea-serve (as a camera sends
//! frames, ~30 fps, only the latest frame computed when the server falls behind) and prints
//! each frame's intentions and where the best one happens. With an ACTION the controller
//! states its goal and asks which object, and where (an intent query).
//!
//!     cargo run -p sea-client --example robot_client -- [FOLDER] [http://127.0.0.1:50051] [ACTION]

use std::path::PathBuf;
use std::time::Duration;

use futures::StreamExt;
use sea_client::{Client, Frame, Image, Options, StreamOptions};

#[tokio::main]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let folder = args
        .next()
        .unwrap_or_else(|| "models/sea-tiny/golden".into());
    let url = args
        .next()
        .unwrap_or_else(|| "http://127.0.0.1:50051".into());
    for line in run(&folder, &url, args.next()).await? {
        println!("{line}");
    }
    Ok(())
}

/// One line per frame and per intention.
pub async fn run(
    folder: &str,
    url: &str,
    action: Option<String>,
) -> Result<Vec<String>, Box<dyn std::error::Error>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(folder)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            matches!(
                p.extension().and_then(|e| e.to_str()),
                Some("jpg" | "jpeg" | "png")
            )
        })
        .collect();
    paths.sort();
    let client = Client::connect(url).await?;
    let mut images = Vec::new();
    for path in &paths {
        images.push(Image::open(path)?);
    }
    // A camera at ~30 fps: one frame every 33 ms, each stamped when "captured".
    let camera = futures::stream::iter(images).then(|image| async move {
        tokio::time::sleep(Duration::from_millis(33)).await;
        Frame::now(image)
    });
    let mut options = Options::new().top_k(3);
    options.action = action; // e.g. "pour": which object would I pour, and where on it?
    let stream = StreamOptions {
        latest_only: true,
        options,
        ..Default::default()
    };
    let mut answers = client.stream(camera, stream).await?;
    let mut lines = Vec::new();
    while let Some(frame) = answers.next().await {
        let frame = frame?;
        let name = paths
            .get(frame.frame_id as usize)
            .map(|p| p.display().to_string())
            .unwrap_or_default();
        let answer = match frame.result {
            Ok(answer) => answer,
            Err(e) => {
                lines.push(format!("frame {} {name}: {}", frame.frame_id, e));
                continue;
            }
        };
        lines.push(format!("frame {} {name}", frame.frame_id));
        for i in &answer.intentions {
            let at = i
                .heatmap
                .as_ref()
                .and_then(|h| h.peak.map(|(x, y)| h.to_image(x, y)))
                .map(|(x, y)| format!(" at ({x:.0}, {y:.0})"))
                .unwrap_or_default();
            lines.push(format!("  {}. {} ({:.3}){at}", i.rank, i.caption, i.score));
        }
    }
    Ok(lines)
}
