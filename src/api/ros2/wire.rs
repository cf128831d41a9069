//! rmw_zenoh's names and framing (its `docs/design.md`, ROS 2 Jazzy and later): the key
//! expression a topic's samples are put on, the liveliness tokens that make an entity part of
//! the ROS graph (`ros2 node list`, `ros2 topic list`), the QoS string inside them, the
//! per-message attachment (sequence number, source timestamp, source GID) and the RIHS01
//! type hashes (REP-2011) that keys and tokens carry.

use std::fmt::Write as _;

use crate::error::SeaError;

/// RIHS01 hashes of the message types sea-serve reads and writes (ROS 2 Jazzy's standard
/// types; `ros/sea_msgs` for its own), as rosbags computes them (tested).
pub mod hash {
    pub const IMAGE: &str =
        "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47";
    pub const COMPRESSED_IMAGE: &str =
        "RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a";
    pub const AFFORDANCES: &str =
        "RIHS01_df29165bb210ea325f0edd26c06a48fe296471c4057b9cf06d349cbd7cd86f55";
    /// vision_msgs 4.1.1 (Jazzy), from its field definitions.
    pub const CLASSIFICATION: &str =
        "RIHS01_f74db28d0eaef3afb78f48bf2161cd709a1383a0309d3454383b25be11345143";
    pub const LABEL_INFO: &str =
        "RIHS01_3d37df4015cdf660cc851c51897f2acd957e1ca6205ba0a99aebffb9406b0783";
    /// `sea_msgs/srv/Query` (a service's hash covers its request, response and event types).
    pub const QUERY: &str =
        "RIHS01_ece20bceb09481e3850ce89d87d1b346745516bf69ecd13d174c12c6a527681f";
}

/// A ROS 2 type as keys name it: `sensor_msgs/msg/Image` → `sensor_msgs::msg::dds_::Image_`.
pub fn dds_type(ros_type: &str) -> Result<String, SeaError> {
    match ros_type.split('/').collect::<Vec<_>>()[..] {
        [package, kind @ ("msg" | "srv"), name] if !package.is_empty() && !name.is_empty() => {
            Ok(format!("{package}::{kind}::dds_::{name}_"))
        }
        _ => Err(SeaError::BadOptions(format!(
            "ROS 2 type {ros_type:?}: expected package/msg/Name"
        ))),
    }
}

/// The key expression of a topic's samples: `<domain>/<topic>/<type>/<hash>`, the topic's
/// leading and trailing `/` removed (inner ones stay, as key chunks).
pub fn topic_key(domain: u32, topic: &str, ros_type: &str, hash: &str) -> Result<String, SeaError> {
    let topic = topic.trim_matches('/');
    if topic.is_empty() || topic.contains("//") {
        return Err(SeaError::BadOptions(format!(
            "ROS 2 topic {topic:?} is not a valid name"
        )));
    }
    Ok(format!("{domain}/{topic}/{}/{hash}", dds_type(ros_type)?))
}

/// A name inside a liveliness token: every `/` as `%`, and an empty name as `%`.
pub fn mangle(name: &str) -> String {
    if name.is_empty() {
        "%".into()
    } else {
        name.replace('/', "%")
    }
}

/// What a liveliness token announces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EntityKind {
    Node,
    Publisher,
    Subscription,
    Service,
    Client,
}

impl EntityKind {
    fn code(self) -> &'static str {
        match self {
            EntityKind::Node => "NN",
            EntityKind::Publisher => "MP",
            EntityKind::Subscription => "MS",
            EntityKind::Service => "SS",
            EntityKind::Client => "SC",
        }
    }
}

/// A node of the ROS graph: its domain, the Zenoh session it lives in, its id within that
/// session, and its names.
#[derive(Debug, Clone)]
pub struct Node {
    pub domain: u32,
    /// The Zenoh session id (lowercase hex, as Zenoh prints it).
    pub zid: String,
    pub id: u64,
    pub enclave: String,
    pub namespace: String,
    pub name: String,
}

/// One topic or service endpoint of a node.
#[derive(Debug, Clone)]
pub struct Entity<'a> {
    pub id: u64,
    pub kind: EntityKind,
    pub topic: &'a str,
    pub ros_type: &'a str,
    pub hash: &'a str,
    pub qos: Qos,
}

impl Node {
    fn prefix(&self, entity: u64, kind: EntityKind) -> String {
        format!(
            "@ros2_lv/{}/{}/{}/{entity}/{}/{}/{}/{}",
            self.domain,
            self.zid,
            self.id,
            kind.code(),
            mangle(self.enclave.trim_end_matches('/')),
            mangle(self.namespace.trim_end_matches('/')),
            mangle(&self.name),
        )
    }

    /// The node's own liveliness token (its entity id is its node id).
    pub fn token(&self) -> String {
        self.prefix(self.id, EntityKind::Node)
    }

    /// The liveliness token of one of the node's publishers, subscriptions, services or
    /// clients.
    pub fn entity_token(&self, e: &Entity<'_>) -> Result<String, SeaError> {
        let topic = format!("/{}", e.topic.trim_matches('/'));
        Ok(format!(
            "{}/{}/{}/{}/{}",
            self.prefix(e.id, e.kind),
            mangle(&topic),
            dds_type(e.ros_type)?,
            e.hash,
            e.qos.key()
        ))
    }
}

/// Reliability (rmw's values: 1 reliable, 2 best effort).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reliability {
    Reliable = 1,
    BestEffort = 2,
}

/// Durability (rmw's values: 1 transient local, 2 volatile).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Durability {
    TransientLocal = 1,
    Volatile = 2,
}

/// History (rmw's values: 1 keep last `depth`, 2 keep all).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum History {
    KeepLast(u32),
    KeepAll,
}

/// The QoS an entity announces; deadline, lifespan and liveliness are ROS's defaults.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    pub reliability: Reliability,
    pub durability: Durability,
    pub history: History,
}

/// rmw_zenoh's default depth: a depth equal to it is left out of the QoS string.
const DEFAULT_DEPTH: u32 = 42;

impl Qos {
    /// Sensor data (`rclcpp::SensorDataQoS`): best effort, volatile, keep last 5.
    pub const SENSOR_DATA: Qos = Qos {
        reliability: Reliability::BestEffort,
        durability: Durability::Volatile,
        history: History::KeepLast(5),
    };

    /// What a camera subscription asks for: best effort, volatile, keep last 1.
    pub const SENSOR_LAST_1: Qos = Qos {
        reliability: Reliability::BestEffort,
        durability: Durability::Volatile,
        history: History::KeepLast(1),
    };

    /// ROS's default (`rclcpp::QoS(10)`): reliable, volatile, keep last 10.
    pub const DEFAULT: Qos = Qos {
        reliability: Reliability::Reliable,
        durability: Durability::Volatile,
        history: History::KeepLast(10),
    };

    /// Latched (`rclcpp::QoS(1).transient_local()`): reliable, transient local, keep last 1;
    /// a subscriber that joins later still gets the last message.
    pub const LATCHED: Qos = Qos {
        reliability: Reliability::Reliable,
        durability: Durability::TransientLocal,
        history: History::KeepLast(1),
    };

    /// rmw_zenoh's QoS string, `REL:DUR:HIST,DEPTH:DL_S,DL_NS:LS_S,LS_NS:LIV,LEASE_S,LEASE_NS`,
    /// every field equal to rmw_zenoh's default left empty.
    pub fn key(&self) -> String {
        let mut s = String::new();
        if self.reliability != Reliability::Reliable {
            let _ = write!(s, "{}", self.reliability as u8);
        }
        s.push(':');
        if self.durability != Durability::Volatile {
            let _ = write!(s, "{}", self.durability as u8);
        }
        s.push(':');
        match self.history {
            History::KeepLast(DEFAULT_DEPTH) => s.push(','),
            History::KeepLast(depth) => {
                let _ = write!(s, ",{depth}");
            }
            History::KeepAll => s.push_str("2,"),
        }
        s.push_str(":,:,:,,");
        s
    }
}

/// The attachment every rmw_zenoh sample and query carries, in Zenoh's serialization: the
/// sequence number (int64 LE, from 1 per publisher), the source timestamp (int64 LE,
/// nanoseconds since the UNIX epoch) and the source GID (a 16-byte array, written as a
/// sequence: its length 16 as one LEB128 byte, then the bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attachment {
    pub sequence_number: i64,
    pub source_timestamp_ns: i64,
    pub source_gid: [u8; 16],
}

/// The attachment's length on the wire.
pub const ATTACHMENT_LEN: usize = 33;

impl Attachment {
    pub fn encode(&self) -> [u8; ATTACHMENT_LEN] {
        let mut out = [0u8; ATTACHMENT_LEN];
        out[..8].copy_from_slice(&self.sequence_number.to_le_bytes());
        out[8..16].copy_from_slice(&self.source_timestamp_ns.to_le_bytes());
        out[16] = 16;
        out[17..].copy_from_slice(&self.source_gid);
        out
    }

    pub fn decode(bytes: &[u8]) -> Result<Attachment, SeaError> {
        let bad = |why: String| SeaError::BadRequest(format!("rmw_zenoh attachment: {why}"));
        if bytes.len() != ATTACHMENT_LEN {
            return Err(bad(format!(
                "{} bytes, expected {ATTACHMENT_LEN}",
                bytes.len()
            )));
        }
        if bytes[16] != 16 {
            return Err(bad(format!("GID length {}, expected 16", bytes[16])));
        }
        let i64_at = |at: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&bytes[at..at + 8]);
            i64::from_le_bytes(b)
        };
        let mut source_gid = [0u8; 16];
        source_gid.copy_from_slice(&bytes[17..]);
        Ok(Attachment {
            sequence_number: i64_at(0),
            source_timestamp_ns: i64_at(8),
            source_gid,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `std_msgs/msg/String`'s hash, as rmw_zenoh's design document quotes it.
    const STRING: &str = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18";

    #[test]
    fn keys_and_tokens_are_spelled_as_rmw_zenohs_design_document_shows() {
        assert_eq!(
            topic_key(0, "/robot1/chatter", "std_msgs/msg/String", STRING).unwrap(),
            format!("0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING}")
        );
        let node = Node {
            domain: 2,
            zid: "8b20917502ee955ac4476e0266340d5c".into(),
            id: 0,
            enclave: "/".into(),
            namespace: "/".into(),
            name: "talker".into(),
        };
        let publisher = Entity {
            id: 10,
            kind: EntityKind::Publisher,
            topic: "/chatter",
            ros_type: "std_msgs/msg/String",
            hash: STRING,
            qos: Qos::DEFAULT,
        };
        assert_eq!(
            node.entity_token(&publisher).unwrap(),
            format!(
                "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/{STRING}/::,10:,:,:,,"
            )
        );
        assert_eq!(
            node.token(),
            "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/0/NN/%/%/talker"
        );
        let namespaced = Node {
            namespace: "/robot1/".into(),
            ..node
        };
        assert!(namespaced.token().ends_with("/NN/%/%robot1/talker"));
        assert_eq!(Qos::SENSOR_DATA.key(), "2::,5:,:,:,,");
        assert_eq!(Qos::SENSOR_LAST_1.key(), "2::,1:,:,:,,");
        assert_eq!(Qos::LATCHED.key(), ":1:,1:,:,:,,");
        for bad in ["", "/", "a//b"] {
            assert!(topic_key(0, bad, "std_msgs/msg/String", STRING).is_err());
        }
        for bad in [
            "Image",
            "sensor_msgs/Image",
            "sensor_msgs/action/X",
            "/msg/X",
        ] {
            assert!(dds_type(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn type_hashes_are_rosbags_ones() {
        let wire: serde_json::Value =
            serde_json::from_str(include_str!("../../../tests/fixtures/ros2/wire.json")).unwrap();
        let h = &wire["hashes"];
        assert_eq!(h["sensor_msgs/msg/Image"], hash::IMAGE);
        assert_eq!(h["sensor_msgs/msg/CompressedImage"], hash::COMPRESSED_IMAGE);
        assert_eq!(h["sea_msgs/msg/Affordances"], hash::AFFORDANCES);
        assert_eq!(h["sea_msgs/srv/Query"], hash::QUERY);
        assert_eq!(h["vision_msgs/msg/Classification"], hash::CLASSIFICATION);
        assert_eq!(h["vision_msgs/msg/LabelInfo"], hash::LABEL_INFO);
    }

    #[test]
    fn attachments_round_trip_in_33_bytes_and_bad_ones_are_refused() {
        let a = Attachment {
            sequence_number: 7,
            source_timestamp_ns: 1_765_000_000_123_456_789,
            source_gid: *b"0123456789abcdef",
        };
        let bytes = a.encode();
        assert_eq!(&bytes[..8], &7i64.to_le_bytes());
        assert_eq!(bytes[16], 16);
        assert_eq!(Attachment::decode(&bytes).unwrap(), a);
        assert!(Attachment::decode(&bytes[..32]).is_err());
        let mut wrong = bytes;
        wrong[16] = 15;
        assert!(Attachment::decode(&wrong).is_err());
    }
}
