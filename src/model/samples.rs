//! The bundle's example images (`manifest.samples`, the files under `samples/`): read once
//! when the bundle loads, checked, and kept in memory, so serving one reads nothing from
//! disk and no request can name a file.

use std::io::Cursor;
use std::path::Path;

use bytes::Bytes;

use super::manifest::{MAX_SAMPLE_BYTES, Manifest};
use crate::error::{Result, SeaError};

/// One example image, ready to send.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Its path in the bundle, as the manifest gives it.
    pub file: String,
    pub label: String,
    pub action: Option<String>,
    pub object: Option<String>,
    /// `image/jpeg`, `image/png` or `image/webp`, from the bytes.
    pub content_type: &'static str,
    pub width: u32,
    pub height: u32,
    /// The file's bytes, unchanged.
    pub bytes: Bytes,
    /// A strong validator of the bytes (a quoted 64-bit FNV-1a hash).
    pub etag: String,
}

/// Reads every sample the manifest lists, or the bundle error naming the first bad one: a
/// file that is missing, a symbolic link out of the bundle, over [`MAX_SAMPLE_BYTES`], or
/// not a JPEG, PNG or WebP image.
pub fn load(dir: &Path, m: &Manifest) -> Result<Vec<Sample>> {
    if m.samples.is_empty() {
        return Ok(Vec::new());
    }
    let root = dir
        .canonicalize()
        .map_err(|e| SeaError::Bundle(format!("{}: cannot resolve: {e}", dir.display())))?;
    m.samples
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let bad = |why: String| SeaError::Bundle(format!("{} (samples[{i}]): {why}", s.file));
            let path = root
                .join(&s.file)
                .canonicalize()
                .map_err(|e| bad(format!("cannot read: {e}")))?;
            if !path.starts_with(&root) {
                return Err(bad("resolves outside the bundle".into()));
            }
            let meta = std::fs::metadata(&path).map_err(|e| bad(format!("cannot read: {e}")))?;
            if !meta.is_file() {
                return Err(bad("not a file".into()));
            }
            if meta.len() > MAX_SAMPLE_BYTES {
                return Err(bad(format!(
                    "{} bytes, at most {MAX_SAMPLE_BYTES}",
                    meta.len()
                )));
            }
            let bytes = std::fs::read(&path).map_err(|e| bad(format!("cannot read: {e}")))?;
            if bytes.len() as u64 > MAX_SAMPLE_BYTES {
                return Err(bad(format!(
                    "{} bytes, at most {MAX_SAMPLE_BYTES}",
                    bytes.len()
                )));
            }
            let (content_type, format) =
                sniff(&bytes).ok_or_else(|| bad("not a JPEG, PNG or WebP image".into()))?;
            let (width, height) = image::ImageReader::with_format(Cursor::new(&bytes), format)
                .into_dimensions()
                .map_err(|e| bad(format!("unreadable image: {e}")))?;
            Ok(Sample {
                file: s.file.clone(),
                label: s.label.trim().to_string(),
                action: s.action.clone(),
                object: s.object.clone(),
                content_type,
                width,
                height,
                etag: format!("\"{:016x}\"", fnv1a(&bytes)),
                bytes: Bytes::from(bytes),
            })
        })
        .collect()
}

/// The image type of `bytes` by its signature.
fn sniff(bytes: &[u8]) -> Option<(&'static str, image::ImageFormat)> {
    if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some(("image/jpeg", image::ImageFormat::Jpeg))
    } else if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        Some(("image/png", image::ImageFormat::Png))
    } else if bytes.len() >= 12 && &bytes[..4] == b"RIFF" && &bytes[8..12] == b"WEBP" {
        Some(("image/webp", image::ImageFormat::WebP))
    } else {
        None
    }
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signatures() {
        assert_eq!(sniff(&[0xFF, 0xD8, 0xFF, 0xE0]).unwrap().0, "image/jpeg");
        assert_eq!(sniff(b"\x89PNG\r\n\x1a\n....").unwrap().0, "image/png");
        assert_eq!(sniff(b"RIFF\0\0\0\0WEBPVP8 ").unwrap().0, "image/webp");
        assert!(sniff(b"GIF89a").is_none());
        assert!(sniff(b"").is_none());
    }

    #[test]
    fn fnv1a_of_known_strings() {
        assert_eq!(fnv1a(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
    }
}
