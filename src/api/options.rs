//! Request options from key/value pairs (query string, multipart fields or JSON members),
//! parsed once for every transport that speaks text.

use crate::engine::{HeatmapEncoding, HeatmapScope, PredictOptions};
use crate::error::{Result, SeaError};

/// Options plus the optional per-request deadline in milliseconds.
#[derive(Debug, Default)]
pub struct ParsedOptions {
    pub options: PredictOptions,
    pub deadline_ms: Option<u64>,
}

fn bad(key: &str, value: &str, want: &str) -> SeaError {
    SeaError::BadOptions(format!("{key}={value:?}: expected {want}"))
}

impl ParsedOptions {
    /// Applies one option; unknown keys are an error so typos do not pass silently.
    pub fn set(&mut self, key: &str, value: &str) -> Result<()> {
        let o = &mut self.options;
        match key {
            "top_k" => {
                o.top_k = Some(
                    value
                        .parse()
                        .map_err(|_| bad(key, value, "a positive integer"))?,
                )
            }
            "threshold" => {
                let t: f32 = value
                    .parse()
                    .map_err(|_| bad(key, value, "a number in [0, 1]"))?;
                if !t.is_finite() {
                    return Err(bad(key, value, "a number in [0, 1]"));
                }
                o.threshold = Some(t);
            }
            "heatmap" => {
                o.heatmap = match value {
                    "png" => HeatmapEncoding::Png,
                    "raw" | "raw_f32" => HeatmapEncoding::Raw,
                    "none" => HeatmapEncoding::None,
                    _ => return Err(bad(key, value, "png, raw or none")),
                }
            }
            "heatmaps" => {
                o.heatmaps = match value {
                    "top1" => HeatmapScope::Top1,
                    "all" => HeatmapScope::All,
                    _ => return Err(bad(key, value, "top1 or all")),
                }
            }
            "deadline_ms" => {
                self.deadline_ms = Some(value.parse().map_err(|_| bad(key, value, "milliseconds"))?)
            }
            _ => {
                return Err(SeaError::BadOptions(format!(
                    "unknown option {key:?} (known: top_k, threshold, heatmap, heatmaps, deadline_ms)"
                )));
            }
        }
        Ok(())
    }

    /// Applies a JSON member (numbers and strings accepted).
    pub fn set_json(&mut self, key: &str, value: &serde_json::Value) -> Result<()> {
        match value {
            serde_json::Value::String(s) => self.set(key, s),
            serde_json::Value::Number(n) => self.set(key, &n.to_string()),
            serde_json::Value::Null => Ok(()),
            other => Err(bad(key, &other.to_string(), "a string or a number")),
        }
    }
}
