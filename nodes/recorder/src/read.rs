//! Reading bags: any MCAP file (ours or another tool's), complete or not. An unfinished file (a
//! killed recorder) or one cut short is read up to the last complete chunk, and the result says
//! so; a file that is not MCAP at all is an error naming it.

use mcap::records::Record;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{path}: not an MCAP file (it does not start with the MCAP magic bytes)")]
    NotMcap { path: PathBuf },
    #[error("{path}: {message}")]
    Write { path: PathBuf, message: String },
}

/// One channel as found in the file.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ChannelInfo {
    pub topic: String,
    /// Schema name (e.g. `incise_msgs/msg/ToolPose`), empty without a schema.
    pub schema: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    pub count: u64,
    /// Messages per second between its first and last log time.
    pub rate_hz: f64,
    #[serde(skip)]
    pub first_ns: u64,
    #[serde(skip)]
    pub last_ns: u64,
    pub metadata: BTreeMap<String, String>,
    /// The schema's data (e.g. the `ros2msg` text).
    #[serde(skip)]
    pub schema_data: Vec<u8>,
}

/// What a bag holds (what `incise bag info` prints).
#[derive(Clone, Debug, serde::Serialize)]
pub struct BagContents {
    pub path: String,
    pub profile: String,
    pub library: String,
    pub messages: u64,
    pub start_ns: u64,
    pub end_ns: u64,
    pub duration_s: f64,
    pub channels: Vec<ChannelInfo>,
    /// Metadata records: name → key → value.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// False when the file ends before its summary (unfinished or truncated).
    pub complete: bool,
    /// Why reading stopped early, if it did (the messages before it were read).
    pub stopped_early: Option<String>,
    /// The parts of the file that could not be read (reading went on after each).
    pub damaged: Vec<Damage>,
    /// How many messages the file's summary says it holds (when it has a readable one).
    pub messages_in_summary: Option<u64>,
    /// Messages read whose channel is unknown (defined in a part that could not be read).
    pub orphaned: u64,
}

/// A part of a bag that could not be read: its bytes, why, and the log times it covered
/// (from the summary's chunk index, where it has one).
#[derive(Clone, Debug, serde::Serialize)]
pub struct Damage {
    pub offset: u64,
    pub bytes: u64,
    pub what: String,
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
}

impl BagContents {
    /// What of the bag was not read, in a line (`None` when it was read whole).
    pub fn lost(&self) -> Option<String> {
        if self.damaged.is_empty() && self.stopped_early.is_none() && self.orphaned == 0 {
            return None;
        }
        let mut parts = Vec::new();
        for d in &self.damaged {
            let when = match (d.start_ns, d.end_ns) {
                (Some(a), Some(b)) => format!(
                    ", log time {:.3}–{:.3} s",
                    a.saturating_sub(self.start_ns) as f64 * 1e-9,
                    b.saturating_sub(self.start_ns) as f64 * 1e-9
                ),
                _ => String::new(),
            };
            parts.push(format!(
                "bytes {}–{} ({}{when})",
                d.offset,
                d.offset + d.bytes,
                d.what
            ));
        }
        if let Some(e) = &self.stopped_early {
            parts.push(format!("the rest, from {e}"));
        }
        if self.orphaned > 0 {
            parts.push(format!(
                "{} messages whose channel was defined in an unreadable part",
                self.orphaned
            ));
        }
        let count = match self.messages_in_summary {
            Some(n) if n > self.messages => format!(
                "; {} of the {n} messages the summary lists are lost",
                n - self.messages
            ),
            _ => String::new(),
        };
        Some(format!("unreadable: {}{count}", parts.join("; ")))
    }
}

/// One message handed to [`read_messages`]' callback.
pub struct Msg<'a> {
    pub channel: &'a ChannelInfo,
    pub sequence: u32,
    pub log_ns: u64,
    pub publish_ns: u64,
    pub data: &'a [u8],
}

/// A rosbag2 folder (`metadata.yaml` + one `.mcap`) stands for its MCAP file.
fn mcap_in(path: &Path) -> Result<PathBuf, ReadError> {
    if !path.is_dir() {
        return Ok(path.to_path_buf());
    }
    let io = |message: String| ReadError::Io {
        path: path.to_path_buf(),
        message,
    };
    let mut files: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| io(e.to_string()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    match files.len() {
        1 => Ok(files.remove(0)),
        0 => Err(io("a folder without an .mcap file".into())),
        n => Err(io(format!("a folder with {n} .mcap files: name one"))),
    }
}

fn load(path: &Path) -> Result<Vec<u8>, ReadError> {
    let path = &mcap_in(path)?;
    let buf = std::fs::read(path).map_err(|e| ReadError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    if !buf.starts_with(mcap::MAGIC) {
        return Err(ReadError::NotMcap {
            path: path.to_path_buf(),
        });
    }
    Ok(buf)
}

/// Read every message in log-time order of the file (as written), calling `f` on each; the
/// channels' counts and rates and the file's state come back.
pub fn read_messages(path: &Path, f: impl FnMut(&Msg)) -> Result<BagContents, ReadError> {
    let buf = load(path)?;
    read_bytes(&buf, path, f)
}

/// [`read_messages`] of a bag already in memory (`path` names it in the result and errors).
pub fn read_bytes(
    buf: &[u8],
    path: &Path,
    mut f: impl FnMut(&Msg),
) -> Result<BagContents, ReadError> {
    if !buf.starts_with(mcap::MAGIC) {
        return Err(ReadError::NotMcap {
            path: path.to_path_buf(),
        });
    }
    let mut out = BagContents {
        path: path.display().to_string(),
        profile: String::new(),
        library: String::new(),
        messages: 0,
        start_ns: u64::MAX,
        end_ns: 0,
        duration_s: 0.0,
        channels: Vec::new(),
        metadata: BTreeMap::new(),
        complete: false,
        stopped_early: None,
        damaged: Vec::new(),
        messages_in_summary: None,
        orphaned: 0,
    };
    let mut index: BTreeMap<u16, usize> = BTreeMap::new();
    let mut schemas: BTreeMap<u16, (String, String, Vec<u8>)> = BTreeMap::new();
    let mut chans: BTreeMap<u16, mcap::records::Channel> = BTreeMap::new();
    let mut on_record = |r: Record, out: &mut BagContents| match r {
        Record::Header(h) => {
            out.profile = h.profile;
            out.library = h.library;
        }
        Record::Metadata(m) => {
            out.metadata.insert(m.name, m.metadata);
        }
        Record::Footer(_) => out.complete = true,
        Record::Schema { header, data } => {
            schemas.insert(header.id, (header.name, header.encoding, data.into_owned()));
        }
        Record::Channel(c) => {
            chans.insert(c.id, c);
        }
        Record::Message { header, data } => {
            let Some(ch) = chans.get(&header.channel_id) else {
                // its channel was defined in a part that could not be read
                out.orphaned += 1;
                return;
            };
            let i = *index.entry(header.channel_id).or_insert_with(|| {
                let (schema, schema_encoding, schema_data) =
                    schemas.get(&ch.schema_id).cloned().unwrap_or_default();
                out.channels.push(ChannelInfo {
                    topic: ch.topic.clone(),
                    schema,
                    schema_encoding,
                    message_encoding: ch.message_encoding.clone(),
                    count: 0,
                    rate_hz: 0.0,
                    first_ns: header.log_time,
                    last_ns: header.log_time,
                    metadata: ch.metadata.clone(),
                    schema_data,
                });
                out.channels.len() - 1
            });
            let c = &mut out.channels[i];
            c.count += 1;
            c.first_ns = c.first_ns.min(header.log_time);
            c.last_ns = c.last_ns.max(header.log_time);
            out.messages += 1;
            out.start_ns = out.start_ns.min(header.log_time);
            out.end_ns = out.end_ns.max(header.log_time);
            f(&Msg {
                channel: &out.channels[i],
                sequence: header.sequence,
                log_ns: header.log_time,
                publish_ns: header.publish_time,
                data: &data,
            });
        }
        _ => {}
    };
    // The summary (when the footer is readable) gives every chunk's offset and every channel,
    // so a damaged chunk loses only its own messages: reading resumes at the next chunk, and the
    // channels defined in the lost chunk are still known.
    let mut summary = summary_of(buf);
    for r in summary.records.drain(..) {
        on_record(r, &mut out);
    }
    out.messages_in_summary = summary.message_count;
    let mut pos = mcap::MAGIC.len();
    while pos < buf.len() {
        let Some((op, body, next)) = frame(buf, pos) else {
            // the length runs past the end: the tail is cut, or the framing is damaged
            match resync(buf, pos, &summary) {
                Some(to) => {
                    out.damaged
                        .push(damage(pos, to, "unreadable record framing", &summary));
                    pos = to;
                    continue;
                }
                None => {
                    out.stopped_early =
                        Some(format!("the file ends inside a record at byte {pos}"));
                    break;
                }
            }
        };
        match parse(op, body) {
            Ok(Record::Chunk { header, data }) => match unchunk(&header, &data) {
                Ok(inner) => {
                    for r in chunk_records(&inner) {
                        match r {
                            Ok(r) => on_record(r, &mut out),
                            Err(e) => {
                                let what = format!("inside a chunk: {e}");
                                out.damaged.push(damage(pos, next, &what, &summary));
                                break;
                            }
                        }
                    }
                }
                Err(e) => out.damaged.push(damage(pos, next, &e, &summary)),
            },
            Ok(Record::Footer(_)) => {
                // complete only with the closing magic after it (a file cut inside those last
                // bytes is a cut file)
                out.complete = buf.get(next..) == Some(mcap::MAGIC);
                if !out.complete {
                    out.stopped_early = Some(format!(
                        "at byte {next}: the footer is not followed by the closing magic bytes"
                    ));
                }
                break;
            }
            Ok(r) => on_record(r, &mut out),
            Err(e) => match resync(buf, pos, &summary) {
                Some(to) => {
                    let what = format!("a record (opcode {op:#04x}) does not parse: {e}");
                    out.damaged.push(damage(pos, to, &what, &summary));
                    pos = to;
                    continue;
                }
                None => {
                    out.stopped_early = Some(format!("at byte {pos}: {e}"));
                    break;
                }
            },
        }
        pos = next;
    }
    if out.stopped_early.is_some() {
        out.complete = false;
    }
    if out.messages == 0 {
        out.start_ns = 0;
    }
    out.duration_s = out.end_ns.saturating_sub(out.start_ns) as f64 * 1e-9;
    for c in &mut out.channels {
        let span = c.last_ns.saturating_sub(c.first_ns) as f64 * 1e-9;
        c.rate_hz = if c.count > 1 && span > 0.0 {
            (c.count - 1) as f64 / span
        } else {
            0.0
        };
    }
    Ok(out)
}

/// A record parsed by the `mcap` crate, after [`plausible`] checked its length fields: the crate
/// reserves a string's claimed length before reading it (one flipped bit in a 4 kB file asked
/// for 3.8 GB), and slices an attachment's body unchecked.
fn parse(op: u8, body: &[u8]) -> Result<Record<'_>, String> {
    plausible(op, body)?;
    mcap::parse_record(op, body).map_err(|e| e.to_string())
}

/// Every length-prefixed field of a record fits in its body (the layouts of the MCAP spec,
/// mcap.dev/spec, "Records"): strings (u32 length), string maps (u32 byte length, then
/// string pairs), integer maps and arrays (u32 byte length), byte fields (u32 or u64 length).
fn plausible(op: u8, body: &[u8]) -> Result<(), String> {
    struct Walk<'a> {
        b: &'a [u8],
        at: usize,
        end: usize,
    }
    impl Walk<'_> {
        fn fixed(&mut self, n: usize) -> Result<(), String> {
            if self.end - self.at < n {
                return Err(format!(
                    "a record ends inside a field ({n} bytes at {})",
                    self.at
                ));
            }
            self.at += n;
            Ok(())
        }
        fn len(&mut self, width: usize) -> Result<u64, String> {
            let at = self.at;
            self.fixed(width)?;
            let mut v = [0u8; 8];
            v[..width].copy_from_slice(&self.b[at..at + width]);
            Ok(u64::from_le_bytes(v))
        }
        /// A u32- or u64-length-prefixed byte field.
        fn bytes(&mut self, width: usize) -> Result<usize, String> {
            let n = self.len(width)?;
            if n > (self.end - self.at) as u64 {
                return Err(format!(
                    "a field claims {n} bytes, the record has {} left",
                    self.end - self.at
                ));
            }
            self.at += n as usize;
            Ok(n as usize)
        }
        fn string(&mut self) -> Result<(), String> {
            self.bytes(4).map(|_| ())
        }
        /// A u32-byte-length map or array whose entries (`entry`: one entry's walk) must fill it
        /// exactly — the crate reads entries while it has read fewer bytes than the length, so
        /// entries that overrun it would shift every field after it.
        fn entries(
            &mut self,
            entry: &dyn Fn(&mut Self) -> Result<(), String>,
        ) -> Result<(), String> {
            let n = self.len(4)? as usize;
            let start = self.at;
            if n > self.end - start {
                return Err(format!(
                    "a map claims {n} bytes, the record has {} left",
                    self.end - start
                ));
            }
            let end = std::mem::replace(&mut self.end, start + n);
            while self.at < start + n {
                entry(self)?;
            }
            self.end = end;
            Ok(())
        }
        fn string_map(&mut self) -> Result<(), String> {
            self.entries(&|w| {
                w.string()?;
                w.string()
            })
        }
        fn int_map(&mut self, entry: usize) -> Result<(), String> {
            self.entries(&|w| w.fixed(entry))
        }
    }
    use mcap::records::op;
    let mut w = Walk {
        b: body,
        at: 0,
        end: body.len(),
    };
    match op {
        op::HEADER => {
            w.string()?;
            w.string()
        }
        op::SCHEMA => {
            w.fixed(2)?;
            w.string()?;
            w.string()?;
            w.bytes(4).map(|_| ())
        }
        op::CHANNEL => {
            w.fixed(4)?;
            w.string()?;
            w.string()?;
            w.string_map()
        }
        op::CHUNK => {
            w.fixed(28)?;
            w.string()?;
            w.bytes(8).map(|_| ())
        }
        op::MESSAGE_INDEX => {
            w.fixed(2)?;
            w.int_map(16)
        }
        op::CHUNK_INDEX => {
            w.fixed(32)?;
            w.int_map(10)?;
            w.fixed(8)?;
            w.string()?;
            w.fixed(16)
        }
        op::ATTACHMENT => {
            w.fixed(16)?;
            w.string()?;
            w.string()?;
            w.bytes(8)?;
            w.fixed(4)
        }
        op::ATTACHMENT_INDEX => {
            w.fixed(40)?;
            w.string()?;
            w.string()
        }
        op::STATISTICS => {
            w.fixed(42)?;
            w.int_map(10)
        }
        op::METADATA => {
            w.string()?;
            w.string_map()
        }
        op::METADATA_INDEX => {
            w.fixed(16)?;
            w.string()
        }
        // fixed layouts (footer, message, summary offset, data end) and unknown opcodes: the
        // crate checks their sizes without allocating
        _ => Ok(()),
    }
}

/// The records of a chunk's decompressed bytes, framed and checked as the top level's are.
fn chunk_records(inner: &[u8]) -> impl Iterator<Item = Result<Record<'_>, String>> {
    let mut pos = 0;
    std::iter::from_fn(move || {
        if pos >= inner.len() {
            return None;
        }
        match frame(inner, pos) {
            Some((op, body, next)) => {
                pos = next;
                Some(parse(op, body))
            }
            None => {
                pos = inner.len();
                Some(Err("a record runs past the end of its chunk".into()))
            }
        }
    })
}

/// One top-level record at `pos`: its opcode, its body and the offset after it; `None` where the
/// bytes cannot be a record (too short, or a length that runs past the end of the file).
fn frame(buf: &[u8], pos: usize) -> Option<(u8, &[u8], usize)> {
    let head = buf.get(pos..pos.checked_add(9)?)?;
    let len = u64::from_le_bytes(head[1..9].try_into().ok()?);
    let end = (pos as u64 + 9).checked_add(len)?;
    if end > buf.len() as u64 {
        return None;
    }
    Some((head[0], &buf[pos + 9..end as usize], end as usize))
}

/// What the summary section gives a reader that meets damage: the channels and schemas (to
/// feed first), each chunk's offset and time span, where the summary starts, the message count.
#[derive(Default)]
struct SummaryInfo<'a> {
    records: Vec<Record<'a>>,
    chunks: Vec<mcap::records::ChunkIndex>,
    start: Option<usize>,
    message_count: Option<u64>,
}

/// The summary of a file whose footer is readable, records that do not parse skipped (a damaged
/// summary gives what it can; the data section is still read linearly).
fn summary_of(buf: &[u8]) -> SummaryInfo<'_> {
    let mut s = SummaryInfo::default();
    let Ok(footer) = mcap::read::footer(buf) else {
        return s;
    };
    let footer_at = buf.len() - mcap::MAGIC.len() - 29;
    let start = footer.summary_start as usize;
    if footer.summary_start == 0 || start >= footer_at {
        return s;
    }
    s.start = Some(start);
    let mut pos = start;
    while pos < footer_at {
        let Some((op, body, next)) = frame(buf, pos) else {
            break;
        };
        match parse(op, body) {
            Ok(Record::ChunkIndex(c)) => s.chunks.push(c),
            Ok(Record::Statistics(st)) => s.message_count = Some(st.message_count),
            Ok(r @ (Record::Schema { .. } | Record::Channel(_))) => s.records.push(r),
            _ => {}
        }
        pos = next;
    }
    s.chunks.sort_by_key(|c| c.chunk_start_offset);
    s
}

/// Where to go on reading after damage at `from`: the next chunk the summary's index names, the
/// summary itself, or (without a summary) the next bytes that frame a chunk whose contents check
/// out (its sizes, decompression and CRC). `None`: nothing readable follows.
fn resync(buf: &[u8], from: usize, summary: &SummaryInfo) -> Option<usize> {
    let is_chunk = |p: usize| {
        frame(buf, p).is_some_and(|(op, body, _)| {
            op == mcap::records::op::CHUNK
                && matches!(parse(op, body),
                    Ok(Record::Chunk { header, data }) if unchunk(&header, &data).is_ok())
        })
    };
    let indexed = summary
        .chunks
        .iter()
        .map(|c| c.chunk_start_offset)
        .chain(summary.start.map(|s| s as u64))
        .filter(|&p| p > from as u64 && p < buf.len() as u64)
        .map(|p| p as usize)
        .find(|&p| Some(p) == summary.start || is_chunk(p));
    if indexed.is_some() {
        return indexed;
    }
    let end = summary.start.unwrap_or(buf.len());
    (from + 1..end).find(|&p| buf[p] == mcap::records::op::CHUNK && is_chunk(p))
}

/// The damage from `from` to `to`, with the log times of the chunks it covered.
fn damage(from: usize, to: usize, what: &str, summary: &SummaryInfo) -> Damage {
    let lost = summary.chunks.iter().filter(|c| {
        let at = c.chunk_start_offset;
        at >= from as u64 && at < to as u64
    });
    let (mut start_ns, mut end_ns) = (None::<u64>, None::<u64>);
    for c in lost {
        start_ns = Some(start_ns.map_or(c.message_start_time, |s| s.min(c.message_start_time)));
        end_ns = Some(end_ns.map_or(c.message_end_time, |e| e.max(c.message_end_time)));
    }
    Damage {
        offset: from as u64,
        bytes: (to - from) as u64,
        what: what.to_string(),
        start_ns,
        end_ns,
    }
}

/// The records of a chunk, decompressed — after checking that its sizes are plausible, so a
/// corrupt header cannot make the reader allocate without bound — and its CRC.
fn unchunk(h: &mcap::records::ChunkHeader, data: &[u8]) -> Result<Vec<u8>, String> {
    const MAX: u64 = 1 << 30;
    let n = h.uncompressed_size;
    let plausible = n <= MAX && n <= (data.len() as u64).saturating_mul(1024) + (1 << 20);
    if !plausible {
        return Err(format!(
            "a chunk claims {n} bytes uncompressed from {} (corrupt header)",
            data.len()
        ));
    }
    let out = match h.compression.as_str() {
        "" => data.to_vec(),
        "zstd" => zstd::bulk::decompress(data, n as usize)
            .map_err(|e| format!("a zstd chunk does not decompress: {e}"))?,
        other => {
            return Err(format!(
                "chunk compression `{other}` is not supported (zstd or none)"
            ))
        }
    };
    if out.len() as u64 != n {
        return Err(format!(
            "a chunk decompressed to {} bytes, its header says {n}",
            out.len()
        ));
    }
    if h.uncompressed_crc != 0 && crc32fast::hash(&out) != h.uncompressed_crc {
        return Err("a chunk's CRC does not match (corrupt data)".into());
    }
    Ok(out)
}

/// Channels, types, counts, rates, duration.
pub fn info(path: &Path) -> Result<BagContents, ReadError> {
    read_messages(path, |_| {})
}

/// Rewrite what can be read of `input` (an unfinished or damaged bag) as a complete bag at
/// `output`, with the same channels, schemas, metadata and messages. Returns what was read.
///
/// The output is written whole or not at all (a temporary file beside it, renamed over it when
/// complete), and an output that is the input itself (the same file under another name, a link
/// to it) is refused: writing it would destroy what is being read.
pub fn repair(input: &Path, output: &Path) -> Result<BagContents, ReadError> {
    let werr = |e: &dyn std::fmt::Display| ReadError::Write {
        path: output.to_path_buf(),
        message: e.to_string(),
    };
    incise_msgs::output::refuse_input(output, &[input]).map_err(|e| werr(&e))?;
    let header = info(input)?;
    incise_msgs::output::write_via(
        output,
        &[],
        |e| werr(&e),
        |tmp| {
            let library = format!("incise {} (repaired)", env!("CARGO_PKG_VERSION"));
            rewrite(input, tmp, &header, &library, None, &werr)
        },
    )
}

pub use incise_msgs::output::{part_path, same_file};

/// Add the viewers' channels (`/tf`, markers, WrenchStamped: [`crate::viz`]) to a bag recorded
/// before the recorder wrote them, derived from its incise messages; everything else is copied
/// as it is (channels, schemas, metadata, messages, their times and sequence numbers), so
/// lockstep replay of the result is that of the input. Written whole or not at all; an output
/// that is the input is refused, and so is a bag that has them already.
///
/// `header` is what [`info`] read of `input` (the caller has it already: it took the scene's
/// tools from its metadata).
pub fn upgrade(
    input: &Path,
    output: &Path,
    header: &BagContents,
    viz: crate::viz::VizConfig,
) -> Result<BagContents, ReadError> {
    let werr = |e: &dyn std::fmt::Display| ReadError::Write {
        path: output.to_path_buf(),
        message: e.to_string(),
    };
    incise_msgs::output::refuse_input(output, &[input]).map_err(|e| werr(&e))?;
    let mut viz = crate::viz::Viz::new(viz);
    if let Some(c) = viz
        .channels()
        .iter()
        .find(|c| header.channels.iter().any(|h| h.topic == c.topic))
    {
        return Err(ReadError::Write {
            path: input.to_path_buf(),
            message: format!("it has `{}` already: nothing to upgrade", c.topic),
        });
    }
    let library = format!("incise {} (upgraded)", env!("CARGO_PKG_VERSION"));
    incise_msgs::output::write_via(
        output,
        &[],
        |e| werr(&e),
        |tmp| rewrite(input, tmp, header, &library, Some(&mut viz), &werr),
    )
}

/// Copy `input` into a new bag at `output` (the temporary file of a whole-or-nothing write):
/// its metadata, then each message on the channel it came on (added when first seen), and
/// what `viz` derives from it.
fn rewrite(
    input: &Path,
    output: &Path,
    header: &BagContents,
    library: &str,
    mut viz: Option<&mut crate::viz::Viz>,
    werr: &dyn Fn(&dyn std::fmt::Display) -> ReadError,
) -> Result<BagContents, ReadError> {
    let mut w =
        crate::bag::BagWriter::create_as(output, &header.profile, library).map_err(|e| werr(&e))?;
    for (name, values) in &header.metadata {
        w.metadata(name, values.clone()).map_err(|e| werr(&e))?;
    }
    if let Some(v) = viz.as_deref() {
        if !header.metadata.contains_key("rosbag2") {
            // as the recorder writes it now (crate::bag::BagWriter::create)
            let distro = BTreeMap::from([("ROS_DISTRO".to_string(), "humble".to_string())]);
            w.metadata("rosbag2", distro).map_err(|e| werr(&e))?;
        }
        for c in v.channels() {
            w.add_channel(&c).map_err(|e| werr(&e))?;
        }
    }
    let mut failed: Option<String> = None;
    let contents = read_messages(input, |m| {
        if failed.is_some() {
            return;
        }
        let mut step = || -> Result<(), crate::bag::BagError> {
            w.copy(m)?;
            if let Some(v) = viz.as_deref_mut() {
                v.derive(&mut w, &m.channel.topic, m.log_ns, m.publish_ns, m.data)?;
            }
            Ok(())
        };
        if let Err(e) = step() {
            failed = Some(e.to_string());
        }
    })?;
    if let Some(e) = failed {
        return Err(werr(&e));
    }
    w.finish().map_err(|e| werr(&e))?;
    Ok(contents)
}
