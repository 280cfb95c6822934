//! The MCAP writer of a session: ROS 2 profile, CDR messages, `ros2msg` schemas, zstd chunks.

use crate::schema;
use mcap::records::{MessageHeader, Metadata};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error(transparent)]
    Schema(#[from] schema::UnknownType),
    #[error("{topic}: {message}")]
    Message { topic: String, message: String },
    #[error("{path}: topic `{topic}` was not added")]
    UnknownTopic { path: PathBuf, topic: String },
}

/// A channel: topic, ROS type (`package/msg/Type`) and the QoS its publisher offers.
#[derive(Clone, Debug)]
pub struct ChannelSpec {
    pub topic: String,
    pub ros_type: String,
    /// rosbag2's `offered_qos_profiles` YAML.
    pub qos: String,
}

/// rosbag2's YAML for one offered QoS profile (Humble+: durations as sec/nsec; the
/// enums as numbers: history 1 keep_last, reliability 1 reliable / 2 best effort, durability 2
/// volatile, liveliness 1 automatic).
pub fn qos_yaml(reliable: bool, depth: u32) -> String {
    let inf = "\n    sec: 2147483647\n    nsec: 4294967295";
    format!(
        "- history: 1\n  depth: {depth}\n  reliability: {}\n  durability: 2\n  deadline:{inf}\n  lifespan:{inf}\n  liveliness: 1\n  liveliness_lease_duration:{inf}\n  avoid_ros_namespace_conventions: false",
        if reliable { 1 } else { 2 }
    )
}

/// The writer. Chunks close at least every `flush_every_ns` of log time (and at 1 MiB), so
/// everything but the open chunk is on disk: a killed recorder loses at most that much.
pub struct BagWriter {
    path: PathBuf,
    w: mcap::Writer<BufWriter<File>>,
    channels: BTreeMap<String, u16>,
    sequence: BTreeMap<u16, u32>,
    pub counts: BTreeMap<String, u64>,
    last_flush_ns: u64,
    pub flush_every_ns: u64,
}

impl BagWriter {
    pub fn create(path: &Path) -> Result<Self, BagError> {
        let mut w = Self::create_as(
            path,
            "ros2",
            &format!("incise {}", env!("CARGO_PKG_VERSION")),
        )?;
        // what rosbag2's MCAP storage plugin writes (rosbag2_storage_mcap/src/mcap_storage.cpp,
        // update_metadata): the distribution whose message layouts the bag uses — Humble's
        // and later's (visualization_msgs/Marker has their texture and mesh-file fields)
        w.metadata(
            "rosbag2",
            BTreeMap::from([("ROS_DISTRO".to_string(), "humble".to_string())]),
        )?;
        Ok(w)
    }

    /// A bag with another profile and library (a rewrite keeps its input's profile).
    pub fn create_as(path: &Path, profile: &str, library: &str) -> Result<Self, BagError> {
        let io = |e: &dyn std::fmt::Display| BagError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let f = File::create(path).map_err(|e| io(&e))?;
        let w = mcap::WriteOptions::new()
            .profile(profile)
            .library(library)
            .compression(Some(mcap::Compression::Zstd))
            // zstd's level 1, not its default 3: on a session's surfaces (float triangles) 3×
            // the speed (224 vs 75 MB/s on one core of this project's VM) for a 25 % larger
            // file; at level 3 a brain session's surfaces alone took most of a core beside the
            // graph they record
            .compression_level(1)
            .chunk_size(Some(1 << 20))
            .create(BufWriter::new(f))
            .map_err(|e| io(&e))?;
        Ok(Self {
            path: path.to_path_buf(),
            w,
            channels: BTreeMap::new(),
            sequence: BTreeMap::new(),
            counts: BTreeMap::new(),
            last_flush_ns: 0,
            flush_every_ns: 1_000_000_000,
        })
    }

    fn io(&self, e: impl std::fmt::Display) -> BagError {
        BagError::Io {
            path: self.path.clone(),
            message: e.to_string(),
        }
    }

    pub fn add_channel(&mut self, c: &ChannelSpec) -> Result<(), BagError> {
        let data = schema::ros2msg(&c.ros_type)?;
        let meta = BTreeMap::from([("offered_qos_profiles".to_string(), c.qos.clone())]);
        self.add_raw_channel(
            &c.topic,
            &c.ros_type,
            "ros2msg",
            data.as_bytes(),
            "cdr",
            &meta,
        )
    }

    /// A channel with its schema as another file has it (a rewrite copies them as they are).
    pub fn add_raw_channel(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema_encoding: &str,
        schema_data: &[u8],
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<(), BagError> {
        let sid = self
            .w
            .add_schema(schema_name, schema_encoding, schema_data)
            .map_err(|e| self.io(e))?;
        let id = self
            .w
            .add_channel(sid, topic, message_encoding, metadata)
            .map_err(|e| self.io(e))?;
        self.channels.insert(topic.to_string(), id);
        self.counts.insert(topic.to_string(), 0);
        Ok(())
    }

    /// Whether `topic` has a channel.
    pub fn has_channel(&self, topic: &str) -> bool {
        self.channels.contains_key(topic)
    }

    /// A metadata record (e.g. `incise` → scene, versions, command line).
    pub fn metadata(
        &mut self,
        name: &str,
        values: BTreeMap<String, String>,
    ) -> Result<(), BagError> {
        self.w
            .write_metadata(&Metadata {
                name: name.into(),
                metadata: values,
            })
            .map_err(|e| self.io(e))
    }

    /// One message: `log_ns` when it was received, `publish_ns` its own stamp (ROS time, ns).
    pub fn write(
        &mut self,
        topic: &str,
        log_ns: u64,
        publish_ns: u64,
        data: &[u8],
    ) -> Result<(), BagError> {
        self.write_numbered(topic, None, log_ns, publish_ns, data)
    }

    /// [`write`](Self::write) with the message's own sequence number (a rewrite keeps it);
    /// `None`: the channel's next.
    pub fn write_numbered(
        &mut self,
        topic: &str,
        sequence: Option<u32>,
        log_ns: u64,
        publish_ns: u64,
        data: &[u8],
    ) -> Result<(), BagError> {
        let Some(&id) = self.channels.get(topic) else {
            return Err(BagError::UnknownTopic {
                path: self.path.clone(),
                topic: topic.into(),
            });
        };
        let seq = self.sequence.entry(id).or_insert(0);
        *seq = sequence.unwrap_or(seq.wrapping_add(1));
        let header = MessageHeader {
            channel_id: id,
            sequence: *seq,
            log_time: log_ns,
            publish_time: publish_ns,
        };
        self.w
            .write_to_known_channel(&header, data)
            .map_err(|e| self.io(e))?;
        *self
            .counts
            .get_mut(topic)
            .expect("counted with the channel") += 1;
        if self.last_flush_ns == 0 {
            self.last_flush_ns = log_ns;
        }
        if log_ns.saturating_sub(self.last_flush_ns) >= self.flush_every_ns {
            self.flush()?;
            self.last_flush_ns = log_ns;
        }
        Ok(())
    }

    /// A message of another bag, as it is: on a channel like its own (added when first seen),
    /// with its sequence number, log and publish times and bytes.
    pub fn copy(&mut self, m: &crate::read::Msg) -> Result<(), BagError> {
        let c = m.channel;
        if !self.has_channel(&c.topic) {
            self.add_raw_channel(
                &c.topic,
                &c.schema,
                &c.schema_encoding,
                &c.schema_data,
                &c.message_encoding,
                &c.metadata,
            )?;
        }
        self.write_numbered(&c.topic, Some(m.sequence), m.log_ns, m.publish_ns, m.data)
    }

    /// Close the open chunk and push it to the file.
    pub fn flush(&mut self) -> Result<(), BagError> {
        self.w.flush().map_err(|e| self.io(e))
    }

    /// Write the summary (indexes, statistics) and close the file, on disk before this returns
    /// (a rewrite renames it over its output next).
    pub fn finish(mut self) -> Result<BTreeMap<String, u64>, BagError> {
        self.w.finish().map_err(|e| self.io(e))?;
        let path = self.path.clone();
        let io = |e: &dyn std::fmt::Display| BagError::Io {
            path: path.clone(),
            message: e.to_string(),
        };
        let file = self.w.into_inner().into_inner().map_err(|e| io(&e))?;
        file.sync_all().map_err(|e| io(&e))?;
        Ok(self.counts)
    }
}
