//! The ROS 2 transport's flags (`sea-serve serve --ros2 …`, each with its `SEA_*` twin) and
//! what they resolve to: the Zenoh endpoints, the node, the camera inputs with their output
//! topics and model, and the options every frame is answered with.

use std::time::Duration;

use clap::{Args, ValueEnum};

use crate::engine::{Ask, HeatmapSize};
use crate::error::SeaError;

/// `serve`'s ROS 2 flags.
#[derive(Debug, Clone, Args)]
#[command(next_help_heading = "ROS 2 (over Zenoh, as rmw_zenoh speaks it)")]
pub struct Ros2Args {
    /// Join the ROS 2 graph: subscribe to --ros-input cameras, publish their answers and
    /// serve the query service (needs a build with the `ros2` feature, the default).
    #[arg(long = "ros2", env = "SEA_ROS2", default_value_t = false, action = clap::ArgAction::Set, num_args = 0..=1, default_missing_value = "true")]
    pub enabled: bool,
    /// Zenoh endpoints to connect to (comma-separated; empty: none): rmw_zenoh's router by
    /// default.
    #[arg(
        long,
        env = "SEA_ZENOH_CONNECT",
        value_delimiter = ',',
        default_value = "tcp/127.0.0.1:7447"
    )]
    pub zenoh_connect: Vec<String>,
    /// Zenoh endpoints to listen on (comma-separated; none by default, like rmw_zenoh's nodes).
    #[arg(long, env = "SEA_ZENOH_LISTEN", value_delimiter = ',')]
    pub zenoh_listen: Vec<String>,
    /// The ROS domain (`ROS_DOMAIN_ID`).
    #[arg(long, env = "SEA_ROS_DOMAIN", default_value_t = 0)]
    pub ros_domain: u32,
    /// The node's name.
    #[arg(long, env = "SEA_ROS_NODE_NAME", default_value = "sea_serve")]
    pub ros_node_name: String,
    /// The node's namespace.
    #[arg(long, env = "SEA_ROS_NAMESPACE", default_value = "/")]
    pub ros_namespace: String,
    /// A camera to answer (repeatable, or `;`-separated): `TOPIC[,model=NAME][,output=TOPIC]
    /// [,heatmap=TOPIC]`. A topic ending in `/compressed` carries `sensor_msgs/CompressedImage`,
    /// any other `sensor_msgs/Image`. The output defaults to `<camera>/affordances`
    /// (`<camera>`: the topic without `/compressed`), the heatmap to `<output>/heatmap`.
    #[arg(long = "ros-input", env = "SEA_ROS_INPUT", value_delimiter = ';')]
    pub ros_inputs: Vec<String>,
    /// The intent-query service (`sea_msgs/srv/Query`); empty: none.
    #[arg(
        long,
        env = "SEA_ROS_QUERY_SERVICE",
        default_value = "/sea_serve/query"
    )]
    pub ros_query_service: String,
    /// Intentions per answer (0: the model's default).
    #[arg(long, env = "SEA_ROS_TOP_K", default_value_t = 0)]
    pub ros_top_k: usize,
    /// The heatmap threshold β (unset: the model's own).
    #[arg(long, env = "SEA_ROS_THRESHOLD")]
    pub ros_threshold: Option<f32>,
    /// The top intention's heatmap: a `sensor_msgs/Image` (`mono8`, `32FC1`), a PNG as
    /// image_transport's `compressed` transport sends it (`png`), or `off`.
    #[arg(long, env = "SEA_ROS_HEATMAP", value_enum, default_value_t = HeatmapImage::Mono8)]
    pub ros_heatmap: HeatmapImage,
    /// Also publish each answer as a `vision_msgs/msg/Classification` on
    /// `<output>/classification` (one hypothesis per intention, its class id the pair's index
    /// in the model's vocabulary), with the vocabulary as a transient-local
    /// `vision_msgs/msg/LabelInfo` on `<output>/label_info`: for generic vision tools.
    #[arg(long, env = "SEA_ROS_CLASSIFICATION")]
    pub ros_classification: bool,
    /// The heatmap's size: `image`, `model`, `grid`, `WxH` or `max_side=N`.
    #[arg(long, env = "SEA_ROS_HEATMAP_SIZE", default_value = "image")]
    pub ros_heatmap_size: String,
    /// A frame older than this when a model thread takes it (by its header stamp) is answered
    /// STALE, not computed (0: no limit).
    #[arg(long, env = "SEA_ROS_MAX_AGE_MS", default_value_t = 0)]
    pub ros_max_age_ms: u64,
    /// The priority level of camera frames and queries (0: --default-priority); ROS 2 has
    /// no keys, so nothing caps it.
    #[arg(long, env = "SEA_ROS_PRIORITY", default_value_t = 0)]
    pub ros_priority: u8,
    /// Readiness (/readyz, gRPC health) also waits for a Zenoh router or peer to be
    /// connected (without it, /readyz only reports the link).
    #[arg(long, env = "SEA_ROS_REQUIRE_LINK")]
    pub ros_require_link: bool,
}

/// How the heatmap image is published.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum HeatmapImage {
    /// 8-bit, 0–255 for 0–1.
    Mono8,
    /// The values themselves, 32-bit float.
    #[value(name = "32FC1")]
    Float32,
    /// The `mono8` image as a PNG `sensor_msgs/CompressedImage` on `<heatmap>/compressed`
    /// (image_transport's `compressed` transport): the bytes an HTTP or gRPC answer carries.
    Png,
    /// No heatmap image (and none computed).
    Off,
}

/// What a camera frame's message type is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CameraKind {
    Raw,
    Compressed,
}

/// One camera input and where its answers go.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Input {
    pub topic: String,
    pub kind: CameraKind,
    /// The model answering it (empty: the server's default).
    pub model: String,
    pub output: String,
    pub heatmap: String,
}

impl std::str::FromStr for Input {
    type Err = SeaError;

    fn from_str(spec: &str) -> Result<Input, SeaError> {
        let bad = |why: &str| SeaError::BadOptions(format!("--ros-input {spec:?}: {why}"));
        let mut parts = spec.split(',').map(str::trim);
        let topic = absolute(parts.next().unwrap_or_default());
        if topic == "/" {
            return Err(bad("no topic"));
        }
        let (kind, camera) = match topic.strip_suffix("/compressed") {
            Some(base) if !base.is_empty() => (CameraKind::Compressed, base.to_string()),
            _ => (CameraKind::Raw, topic.clone()),
        };
        let mut input = Input {
            kind,
            model: String::new(),
            output: format!("{camera}/affordances"),
            heatmap: String::new(),
            topic,
        };
        for part in parts {
            match part.split_once('=') {
                Some(("model", v)) => input.model = v.to_string(),
                Some(("output", v)) if !v.is_empty() => input.output = absolute(v),
                Some(("heatmap", v)) if !v.is_empty() => input.heatmap = absolute(v),
                _ => {
                    return Err(bad(&format!(
                        "{part:?}: expected model=, output= or heatmap="
                    )));
                }
            }
        }
        if input.heatmap.is_empty() {
            input.heatmap = format!("{}/heatmap", input.output);
        }
        Ok(input)
    }
}

/// The endpoints a list flag names (an empty value names none).
fn endpoints(list: &[String]) -> Vec<String> {
    list.iter()
        .map(|e| e.trim())
        .filter(|e| !e.is_empty())
        .map(str::to_string)
        .collect()
}

/// A topic name with one leading `/` and no trailing one.
fn absolute(topic: &str) -> String {
    format!("/{}", topic.trim().trim_matches('/'))
}

/// The transport's settings, checked.
#[derive(Debug, Clone)]
pub struct Ros2Settings {
    pub connect: Vec<String>,
    pub listen: Vec<String>,
    pub domain: u32,
    pub node_name: String,
    pub namespace: String,
    pub inputs: Vec<Input>,
    /// Empty: no service.
    pub query_service: String,
    pub top_k: Option<usize>,
    pub threshold: Option<f32>,
    pub heatmap: HeatmapImage,
    /// Whether answers also go out as `vision_msgs` (with the vocabulary beside them).
    pub classification: bool,
    pub heatmap_size: HeatmapSize,
    pub max_age: Option<Duration>,
    /// The level every frame and query asks.
    pub priority: Ask,
    /// Frames of one camera computed at once (`--stream-max-inflight`).
    pub max_inflight: usize,
    /// Largest message Zenoh reassembles (`--grpc-max-message-bytes`: one limit for frames).
    pub max_message_bytes: usize,
    /// Whether readiness waits for a router or peer.
    pub require_link: bool,
}

impl Ros2Args {
    /// The settings, or why the flags do not make sense (None: the transport is off).
    pub fn settings(
        &self,
        max_inflight: usize,
        max_message_bytes: usize,
    ) -> Result<Option<Ros2Settings>, SeaError> {
        if !self.enabled {
            return Ok(None);
        }
        let name = self.ros_node_name.trim();
        if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return Err(SeaError::BadOptions(format!(
                "--ros-node-name {name:?}: letters, digits and _ only"
            )));
        }
        let inputs = self
            .ros_inputs
            .iter()
            .filter(|s| !s.trim().is_empty())
            .map(|s| s.parse())
            .collect::<Result<Vec<Input>, _>>()?;
        let query_service = match self.ros_query_service.trim() {
            "" => String::new(),
            s => absolute(s),
        };
        Ok(Some(Ros2Settings {
            connect: endpoints(&self.zenoh_connect),
            listen: endpoints(&self.zenoh_listen),
            domain: self.ros_domain,
            node_name: name.to_string(),
            namespace: absolute(&self.ros_namespace),
            inputs,
            query_service,
            top_k: (self.ros_top_k > 0).then_some(self.ros_top_k),
            threshold: self.ros_threshold,
            heatmap: self.ros_heatmap,
            classification: self.ros_classification,
            heatmap_size: self.ros_heatmap_size.parse()?,
            max_age: (self.ros_max_age_ms > 0).then(|| Duration::from_millis(self.ros_max_age_ms)),
            priority: Ask::level(Some(u64::from(self.ros_priority)))?,
            max_inflight: max_inflight.max(1),
            max_message_bytes,
            require_link: self.ros_require_link,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inputs_name_their_outputs_after_the_camera_and_compressed_topics_are_compressed() {
        let raw: Input = "/camera/image_raw".parse().unwrap();
        assert_eq!(raw.kind, CameraKind::Raw);
        assert_eq!(raw.output, "/camera/image_raw/affordances");
        assert_eq!(raw.heatmap, "/camera/image_raw/affordances/heatmap");
        let c: Input = "camera/image_raw/compressed/,model=sea-tiny,output=/sea/out"
            .parse()
            .unwrap();
        assert_eq!(c.topic, "/camera/image_raw/compressed");
        assert_eq!(c.kind, CameraKind::Compressed);
        assert_eq!(c.model, "sea-tiny");
        assert_eq!(c.output, "/sea/out");
        assert_eq!(c.heatmap, "/sea/out/heatmap");
        for bad in ["", "/", "/cam,colour=red", "/cam,model"] {
            assert!(bad.parse::<Input>().is_err(), "{bad}");
        }
    }
}
