//! One camera: its images (a subscription with sensor-data QoS) become the engine's frames,
//! `latest_only` and aged from their header stamp, and every frame's answer is published with
//! that header: `sea_msgs/Affordances`, and the top intention's heatmap as a
//! `sensor_msgs/Image` or, with `--ros-heatmap png`, a PNG `CompressedImage` on
//! `<heatmap>/compressed`; with `--ros-classification`, a `vision_msgs/Classification` on
//! `<output>/classification` beside a latched `LabelInfo` of the model on
//! `<output>/label_info`. Translation only: the stream's rules are `engine::stream`'s.
//!
//! A frame waits in a one-slot inbox while the camera's frames in flight compute (keep last 1:
//! the subscription's QoS); a newer one replaces it, counted as dropped. Nothing else queues.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use futures::StreamExt as _;
use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;
use zenoh::bytes::ZBytes;
use zenoh::qos::CongestionControl;

use super::msgs::{self, Affordances, CompressedImage, Header, Image, Time, outcome};
use super::node::{Node, Publisher, now_ns};
use super::settings::{CameraKind, HeatmapImage, Input, Ros2Settings};
use super::translate::{self, HeatmapMessage, Labels};
use super::wire::{EntityKind, Qos, hash};
use crate::api::edge::grpc::code_label;
use crate::api::state::AppState;
use crate::engine::stream::{Frame, Stream, Work};
use crate::engine::{HeatmapData, HeatmapFormat, HeatmapScope, ModelInfo, PredictOptions};
use crate::telemetry::request::RequestScope;

/// The label of this transport in `sea_stream_frames_total`.
pub const TRANSPORT: &str = "ros2";

/// Frames read from the subscription and not yet taken: at most `capacity`, oldest dropped.
struct Inbox {
    frames: Mutex<VecDeque<ZBytes>>,
    capacity: usize,
    ready: Notify,
}

impl Inbox {
    /// Keeps `payload`; returns whether an older frame made room for it.
    fn push(&self, payload: ZBytes) -> bool {
        let dropped = {
            let mut frames = self.frames.lock().expect("inbox");
            let dropped = frames.len() >= self.capacity && frames.pop_front().is_some();
            frames.push_back(payload);
            dropped
        };
        self.ready.notify_one();
        dropped
    }

    async fn pop(&self, stop: &CancellationToken) -> Option<ZBytes> {
        loop {
            if stop.is_cancelled() {
                return None;
            }
            let ready = self.ready.notified();
            if let Some(p) = self.frames.lock().expect("inbox").pop_front() {
                return Some(p);
            }
            tokio::select! {
                _ = stop.cancelled() => return None,
                _ = ready => {}
            }
        }
    }
}

/// The camera's answer channels.
struct Outputs {
    affordances: Publisher,
    heatmap: Option<Publisher>,
    vision: Option<VisionOutputs>,
}

/// `--ros-classification`'s two topics, and the labels last published on the latched one.
struct VisionOutputs {
    classification: Publisher,
    label_info: Publisher,
    labels: Mutex<Option<Arc<Labels>>>,
}

/// What a frame's answer is published with: its header, and the model answering it (its
/// name and version; its metadata, when it is loaded).
struct Tag {
    header: Header,
    model: (String, String),
    info: Option<Arc<ModelInfo>>,
}

/// A camera, subscribed and with its publishers declared.
pub struct Camera {
    input: Input,
    settings: Arc<Ros2Settings>,
    state: Arc<AppState>,
    inbox: Arc<Inbox>,
    outputs: Outputs,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl Camera {
    /// Subscribes to `input` and declares its outputs.
    pub async fn declare(
        node: &Node,
        input: Input,
        settings: Arc<Ros2Settings>,
        state: Arc<AppState>,
    ) -> anyhow::Result<Camera> {
        let (ros_type, type_hash) = match input.kind {
            CameraKind::Raw => ("sensor_msgs/msg/Image", hash::IMAGE),
            CameraKind::Compressed => ("sensor_msgs/msg/CompressedImage", hash::COMPRESSED_IMAGE),
        };
        let declared = node
            .entity(
                EntityKind::Subscription,
                &input.topic,
                ros_type,
                type_hash,
                Qos::SENSOR_LAST_1,
            )
            .await?;
        let inbox = Arc::new(Inbox {
            frames: Mutex::new(VecDeque::new()),
            capacity: 1,
            ready: Notify::new(),
        });
        let metrics = state.metrics.clone();
        let push = inbox.clone();
        let subscriber = node
            .session
            .declare_subscriber(declared.key.clone())
            .callback(move |sample| {
                if push.push(sample.payload().clone()) {
                    metrics
                        .stream_frames
                        .with_label_values(&[TRANSPORT, "DROPPED"])
                        .inc();
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscription to {}: {e}", declared.key))?;
        let outputs = Outputs {
            affordances: node
                .publisher(
                    &input.output,
                    "sea_msgs/msg/Affordances",
                    hash::AFFORDANCES,
                    CongestionControl::Block,
                )
                .await?,
            heatmap: match settings.heatmap {
                HeatmapImage::Off => None,
                HeatmapImage::Png => Some(
                    node.publisher(
                        &format!("{}/compressed", input.heatmap),
                        "sensor_msgs/msg/CompressedImage",
                        hash::COMPRESSED_IMAGE,
                        CongestionControl::Drop,
                    )
                    .await?,
                ),
                HeatmapImage::Mono8 | HeatmapImage::Float32 => Some(
                    node.publisher(
                        &input.heatmap,
                        "sensor_msgs/msg/Image",
                        hash::IMAGE,
                        CongestionControl::Drop,
                    )
                    .await?,
                ),
            },
            vision: match settings.classification {
                false => None,
                true => Some(VisionOutputs {
                    classification: node
                        .publisher(
                            &format!("{}/classification", input.output),
                            "vision_msgs/msg/Classification",
                            hash::CLASSIFICATION,
                            CongestionControl::Block,
                        )
                        .await?,
                    label_info: node
                        .latched_publisher(
                            &format!("{}/label_info", input.output),
                            "vision_msgs/msg/LabelInfo",
                            hash::LABEL_INFO,
                        )
                        .await?,
                    labels: Mutex::new(None),
                }),
            },
        };
        tracing::info!(topic = %input.topic, output = %input.output, model = %input.model, "ROS 2 camera subscribed");
        Ok(Camera {
            input,
            settings,
            state,
            inbox,
            outputs,
            _subscriber: subscriber,
        })
    }

    /// Answers the camera's frames until `stop`, then finishes the frames in flight (their
    /// answers are published) and returns.
    pub async fn serve(self, stop: CancellationToken) -> anyhow::Result<()> {
        let Camera {
            input,
            settings,
            state,
            inbox,
            outputs,
            _subscriber,
        } = self;
        let stop_labels = stop.clone();
        let frames = futures::stream::unfold(inbox, move |inbox| {
            let stop = stop.clone();
            async move {
                let payload = inbox.pop(&stop).await?;
                Some((Ok::<_, std::convert::Infallible>(payload), inbox))
            }
        })
        .map(|payload| payload.map(|p| frame(&state, &settings, &input, &p)));
        let stream = Stream {
            deadline: None,
            max_inflight: settings.max_inflight,
        };
        // One scope for the camera's stream, as a gRPC stream's frames share their call's.
        let scope = RequestScope::new(TRANSPORT, None);
        let answer = scope.run(async {
            let answers = stream.answers(frames);
            futures::pin_mut!(answers);
            while let Some(Ok(a)) = answers.next().await {
                state
                    .metrics
                    .stream_frames
                    .with_label_values(&[TRANSPORT, &code_label(&a.result)])
                    .inc();
                if let Err(e) = &a.result {
                    tracing::debug!(topic = %input.topic, error = %e, "ROS 2 frame answered with an error");
                }
                if let Err(e) = outputs.publish(a.tag, a.result).await {
                    tracing::warn!(topic = %input.output, error = %e, "ROS 2 answer not published");
                }
                // `a.reservation` is released here, with the messages sent.
            }
        });
        futures::join!(
            answer,
            outputs.announce_labels(&state, &input.model, &stop_labels)
        );
        Ok(())
    }
}

impl Outputs {
    async fn publish(
        &self,
        tag: Tag,
        result: crate::error::Result<crate::engine::Prediction>,
    ) -> anyhow::Result<()> {
        let Tag {
            header,
            model,
            info,
        } = tag;
        let mut result = result;
        let heat = match &mut result {
            Ok(p) => p
                .predictions
                .first_mut()
                .and_then(|q| q.heatmap.as_mut())
                .map(|h| {
                    let data = std::mem::replace(&mut h.data, HeatmapData::Raw(Vec::new()));
                    (h.width, h.height, data)
                }),
            Err(_) => None,
        };
        let message = translate::affordances(header.clone(), (&model.0, &model.1), result);
        self.affordances.put(&message).await?;
        if let (Some(publisher), Some((width, height, data))) = (&self.heatmap, heat) {
            match translate::heatmap_message(header, width, height, data) {
                HeatmapMessage::Image(image) => publisher.put(&image).await?,
                HeatmapMessage::Compressed(png) => publisher.put(&png).await?,
            }
        }
        // Last: the generic tools' copy never holds back what a robot reads.
        if let (Some(vision), Some(info), outcome::OK) = (&self.vision, &info, message.outcome) {
            vision.publish(&message, info).await?;
        }
        Ok(())
    }

    /// Publishes the labels of the camera's model as soon as it is loaded, so that tools
    /// that subscribe before the first frame have them (a later version's labels go out with
    /// its first answer); returns at once without `--ros-classification`.
    async fn announce_labels(&self, state: &AppState, model: &str, stop: &CancellationToken) {
        let Some(vision) = &self.vision else { return };
        let mut changes = state.watch_ready();
        loop {
            if let Ok(engine) = state.engine(model, "") {
                if let Err(e) = vision.labels_for(engine.info()).await {
                    tracing::warn!(topic = %vision.label_info.topic, error = %e, "ROS 2 labels not published");
                }
                return;
            }
            tokio::select! {
                _ = stop.cancelled() => return,
                changed = changes.changed() => if changed.is_err() { return },
            }
        }
    }
}

impl VisionOutputs {
    /// An answer as a classification, after the labels of its model if they are new.
    async fn publish(&self, answer: &Affordances, info: &ModelInfo) -> anyhow::Result<()> {
        let labels = self.labels_for(info).await?;
        self.classification
            .put(&labels.classification(answer))
            .await
    }

    /// The labels of `info`, published (latched) first if they are not the last published.
    async fn labels_for(&self, info: &ModelInfo) -> anyhow::Result<Arc<Labels>> {
        let fresh = {
            let mut last = self.labels.lock().expect("labels");
            match &*last {
                Some(labels) if labels.are_of(info) => return Ok(labels.clone()),
                _ => {
                    let labels = Arc::new(Labels::of(info, time_now()));
                    *last = Some(labels.clone());
                    labels
                }
            }
        };
        self.label_info.put(&fresh.info).await?;
        Ok(fresh)
    }
}

/// The time now as a ROS stamp.
fn time_now() -> Time {
    let ns = now_ns();
    Time {
        sec: (ns / 1_000_000_000) as i32,
        nanosec: (ns % 1_000_000_000) as u32,
    }
}

/// The options every camera frame is answered with.
fn options(settings: &Ros2Settings) -> PredictOptions {
    PredictOptions {
        top_k: settings.top_k,
        threshold: settings.threshold,
        heatmap: match settings.heatmap {
            HeatmapImage::Mono8 => HeatmapFormat::U8,
            HeatmapImage::Float32 => HeatmapFormat::Raw,
            HeatmapImage::Png => HeatmapFormat::Png,
            HeatmapImage::Off => HeatmapFormat::None,
        },
        heatmaps: HeatmapScope::Top1,
        heatmap_size: settings.heatmap_size,
        intent: Default::default(),
        priority: settings.priority,
    }
}

/// The capture time a header's stamp gives (none when it is zero).
pub fn captured(header: &Header) -> Option<SystemTime> {
    let t = header.stamp;
    (t.sec > 0 || t.nanosec > 0)
        .then(|| {
            UNIX_EPOCH.checked_add(Duration::new(
                u64::try_from(t.sec).ok()?,
                t.nanosec.min(999_999_999),
            ))
        })
        .flatten()
}

/// One received payload as the engine's frame, tagged with its header and the model that
/// answers it (a payload that does not decode is answered with why, under an empty header).
fn frame(state: &AppState, settings: &Ros2Settings, input: &Input, payload: &ZBytes) -> Frame<Tag> {
    let bytes = payload.to_bytes();
    let decoded = match input.kind {
        CameraKind::Raw => msgs::decode::<Image>(&bytes, &input.topic)
            .map(|m| (m.header.clone(), translate::image_input(m))),
        CameraKind::Compressed => msgs::decode::<CompressedImage>(&bytes, &input.topic)
            .map(|m| (m.header.clone(), translate::compressed_input(m))),
    };
    let (header, image) = match decoded {
        Ok((header, image)) => (header, image),
        Err(e) => (Header::default(), Err(e)),
    };
    if let Err(e) = &image {
        tracing::warn!(topic = %input.topic, error = %e, "ROS 2 frame refused");
    }
    let engine = state.engine(&input.model, "");
    let (model, info) = match &engine {
        Ok(e) => (
            (e.info().name.clone(), e.info().version.clone()),
            Some(e.info().clone()),
        ),
        Err(_) => ((input.model.clone(), String::new()), None),
    };
    let work = image.and_then(|image| {
        Ok(Work {
            engine: engine?,
            image,
            options: options(settings),
        })
    });
    Frame {
        captured: captured(&header),
        tag: Tag {
            header,
            model,
            info,
        },
        work,
        latest_only: true,
        max_age: settings.max_age,
    }
}
