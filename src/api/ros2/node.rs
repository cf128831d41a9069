//! sea-serve as one ROS 2 node on a Zenoh session: the session (peer mode, multicast
//! scouting off, rmw_zenoh's router as the default endpoint), the node's liveliness tokens in
//! the ROS graph, and publishers that frame every sample as rmw_zenoh does (CDR payload,
//! 33-byte attachment; a latched one through zenoh-ext's cache, as rmw_zenoh's are). The
//! transport's parts — cameras (`camera`) and the query service (`service`) — declare their
//! entities here.

use std::sync::Arc;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::{Context, anyhow};
use serde::Serialize;
use zenoh::Session;
use zenoh::liveliness::LivelinessToken;
use zenoh::qos::CongestionControl;
use zenoh_ext::{AdvancedPublisherBuilderExt as _, CacheConfig, MissDetectionConfig};

use super::msgs;
use super::settings::Ros2Settings;
use super::wire::{self, Attachment, Entity, EntityKind, Qos};

/// The node: its session, its place in the graph, and the tokens that keep it there.
pub struct Node {
    pub session: Session,
    graph: wire::Node,
    zid: [u8; 16],
    next_entity: AtomicU64,
    tokens: std::sync::Mutex<Vec<LivelinessToken>>,
}

/// Opens the Zenoh session `settings` describe and announces the node.
pub async fn open(settings: &Ros2Settings) -> anyhow::Result<Arc<Node>> {
    let list = |v: &[String]| serde_json::to_string(v).expect("strings serialize");
    let mut config = zenoh::Config::default();
    let entries = [
        ("mode", "\"peer\"".to_string()),
        ("connect/endpoints", list(&settings.connect)),
        ("listen/endpoints", list(&settings.listen)),
        ("scouting/multicast/enabled", "false".into()),
        // rmw_zenoh's setting too: the caches of latched publishers order samples by time.
        ("timestamping/enabled", "true".into()),
        (
            "transport/link/rx/max_message_size",
            settings.max_message_bytes.to_string(),
        ),
    ];
    for (key, value) in entries {
        config
            .insert_json5(key, &value)
            .map_err(|e| anyhow!("Zenoh setting {key} = {value}: {e}"))?;
    }
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow!("cannot open the Zenoh session: {e}"))?;
    let zid = session.zid();
    let mut id = [0u8; 16];
    id.copy_from_slice(&zid.to_le_bytes());
    let node = Arc::new(Node {
        graph: wire::Node {
            domain: settings.domain,
            zid: zid.to_string(),
            id: 0,
            enclave: "/".into(),
            namespace: settings.namespace.clone(),
            name: settings.node_name.clone(),
        },
        session,
        zid: id,
        next_entity: AtomicU64::new(1),
        tokens: std::sync::Mutex::new(Vec::new()),
    });
    node.declare_token(node.graph.token()).await?;
    Ok(node)
}

impl Node {
    /// How many Zenoh routers and peers the session is connected to now.
    pub async fn links(&self) -> (usize, usize) {
        let info = self.session.info();
        (
            info.routers_zid().await.count(),
            info.peers_zid().await.count(),
        )
    }

    /// The node's name in the graph, for log lines.
    pub fn name(&self) -> String {
        format!(
            "{}/{}",
            self.graph.namespace.trim_end_matches('/'),
            self.graph.name
        )
    }

    async fn declare_token(&self, key: String) -> anyhow::Result<()> {
        let token = self
            .session
            .liveliness()
            .declare_token(key.as_str())
            .await
            .map_err(|e| anyhow!("liveliness token {key}: {e}"))?;
        self.tokens.lock().expect("tokens").push(token);
        Ok(())
    }

    /// Announces one entity in the graph and returns its id, GID and key expression.
    pub async fn entity(
        &self,
        kind: EntityKind,
        topic: &str,
        ros_type: &str,
        hash: &str,
        qos: Qos,
    ) -> anyhow::Result<Declared> {
        let id = self.next_entity.fetch_add(1, Ordering::Relaxed);
        let entity = Entity {
            id,
            kind,
            topic,
            ros_type,
            hash,
            qos,
        };
        self.declare_token(self.graph.entity_token(&entity)?)
            .await?;
        // A GID unique to the entity: the session id with the entity id folded in.
        let mut gid = self.zid;
        for (g, b) in gid[8..].iter_mut().zip(id.to_le_bytes()) {
            *g ^= b;
        }
        Ok(Declared {
            key: wire::topic_key(self.graph.domain, topic, ros_type, hash)?,
            gid,
        })
    }

    /// A publisher of `ros_type` messages on `topic` (announced reliable, keep last 10: ROS's
    /// default). `congestion`: what a full send queue does — `Block` for what must arrive
    /// (answers), `Drop` for what a newer message replaces (heatmap images).
    pub async fn publisher(
        &self,
        topic: &str,
        ros_type: &str,
        hash: &str,
        congestion: CongestionControl,
    ) -> anyhow::Result<Publisher> {
        let declared = self
            .entity(EntityKind::Publisher, topic, ros_type, hash, Qos::DEFAULT)
            .await?;
        let inner = self
            .session
            .declare_publisher(declared.key.clone())
            .congestion_control(congestion)
            .await
            .map_err(|e| anyhow!("publisher on {}: {e}", declared.key))?;
        Ok(Publisher::new(Sender::Plain(inner), declared.gid, topic))
    }

    /// A latched publisher of `ros_type` messages on `topic` ([`Qos::LATCHED`]): its last
    /// message waits in a cache for subscribers that join later, declared as rmw_zenoh
    /// declares reliable transient-local publishers (zenoh-ext's publisher detection, a cache
    /// of the depth, sample-miss detection with a sporadic heartbeat).
    pub async fn latched_publisher(
        &self,
        topic: &str,
        ros_type: &str,
        hash: &str,
    ) -> anyhow::Result<Publisher> {
        let declared = self
            .entity(EntityKind::Publisher, topic, ros_type, hash, Qos::LATCHED)
            .await?;
        let inner = self
            .session
            .declare_publisher(declared.key.clone())
            .congestion_control(CongestionControl::Block)
            .cache(CacheConfig::default().max_samples(1))
            .sample_miss_detection(MissDetectionConfig::default().sporadic_heartbeat(HEARTBEAT))
            .publisher_detection()
            .await
            .map_err(|e| anyhow!("latched publisher on {}: {e}", declared.key))?;
        Ok(Publisher::new(Sender::Latched(inner), declared.gid, topic))
    }

    /// Leaves the graph and closes the session.
    pub async fn close(&self) -> anyhow::Result<()> {
        let tokens = std::mem::take(&mut *self.tokens.lock().expect("tokens"));
        drop(tokens);
        self.session
            .close()
            .await
            .map_err(|e| anyhow!("closing the Zenoh session: {e}"))
            .context("the ROS 2 node")
    }
}

/// An entity announced in the graph.
pub struct Declared {
    /// Where its samples or queries go.
    pub key: String,
    pub gid: [u8; 16],
}

/// rmw_zenoh's heartbeat period for reliable latched publishers
/// (`SAMPLE_MISS_DETECTION_HEARTBEAT_PERIOD`).
const HEARTBEAT: Duration = Duration::from_millis(500);

/// A publisher framing samples as rmw_zenoh does.
pub struct Publisher {
    sender: Sender,
    gid: [u8; 16],
    sequence: AtomicI64,
    pub topic: String,
}

/// What puts a publisher's samples on the wire.
enum Sender {
    Plain(zenoh::pubsub::Publisher<'static>),
    Latched(zenoh_ext::AdvancedPublisher<'static>),
}

impl Publisher {
    fn new(sender: Sender, gid: [u8; 16], topic: &str) -> Publisher {
        Publisher {
            sender,
            gid,
            sequence: AtomicI64::new(0),
            topic: topic.to_string(),
        }
    }

    /// Publishes `message` (CDR) with the next sequence number and the time now.
    pub async fn put<T: Serialize>(&self, message: &T) -> anyhow::Result<()> {
        let payload = msgs::encode(message)?;
        let attachment = Attachment {
            sequence_number: self.sequence.fetch_add(1, Ordering::Relaxed) + 1,
            source_timestamp_ns: now_ns(),
            source_gid: self.gid,
        }
        .encode()
        .to_vec();
        let sent = match &self.sender {
            Sender::Plain(p) => p.put(payload).attachment(attachment).await,
            Sender::Latched(p) => p.put(payload).attachment(attachment).await,
        };
        sent.map_err(|e| anyhow!("publishing on {}: {e}", self.topic))
    }
}

/// Nanoseconds since the UNIX epoch (rmw_zenoh's source timestamp).
pub fn now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}
