//! The recording format: every stream of a run in one file, readable up to its last complete record even
//! when the writer was killed.
//!
//! ```text
//! file   := MAGIC (8 bytes) | header_len u32 LE | header (bincode) | header_crc u32 LE | record*
//! record := topic u8 | len u32 LE | payload (bincode of the message) | crc u32 LE of (topic, len, payload)
//! ```
//! CRC is CRC-32 (IEEE). bincode uses its standard configuration (variable-length integers). The reader
//! stops at the first record that is incomplete or fails its CRC and reports where, so a file cut short by a
//! crash yields every record before the cut.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use bincode::{Decode, Encode};

use crate::messages::*;

pub const MAGIC: &[u8; 8] = b"FKDLOG\0\x01";
pub const FORMAT_VERSION: u32 = 1;
/// Largest encoded message (a `ControlPlan` is about 6.5 kB).
pub const MAX_RECORD: usize = 16 * 1024;
/// Largest header (it holds the run's configuration as TOML, a few kB).
pub const MAX_HEADER: usize = 16 * 1024 * 1024;

/// The streams, with their record tags.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Stream {
    Sensor = 1,
    Telemetry = 2,
    State = 3,
    Plan = 4,
    Queue = 5,
    Actuation = 6,
    Truth = 7,
}

impl Stream {
    pub const ALL: [Stream; 7] = [
        Stream::Sensor,
        Stream::Telemetry,
        Stream::State,
        Stream::Plan,
        Stream::Queue,
        Stream::Actuation,
        Stream::Truth,
    ];

    pub fn from_tag(t: u8) -> Option<Stream> {
        Self::ALL.into_iter().find(|s| *s as u8 == t)
    }

    pub fn name(&self) -> &'static str {
        match self {
            Stream::Sensor => "sensor",
            Stream::Telemetry => "telemetry",
            Stream::State => "state",
            Stream::Plan => "plan",
            Stream::Queue => "queue",
            Stream::Actuation => "actuation",
            Stream::Truth => "truth",
        }
    }
}

/// The file header.
#[derive(Debug, Clone, PartialEq, Encode, Decode)]
pub struct Header {
    pub format_version: u32,
    /// CLOCK_MONOTONIC at the start of recording [ns].
    pub start_t_ns: u64,
    /// Wall-clock time at the start of recording [s since the Unix epoch].
    pub start_unix_s: f64,
    /// What wrote the file (`fkd-record 0.1.0`, `fkd-collect-fast 0.1.0 (lockstep)`).
    pub writer: String,
    /// Service prefix recorded.
    pub prefix: String,
    /// The merged configuration of the run, as TOML.
    pub config_toml: String,
}

impl Header {
    /// A header of the current format, stamped with the wall-clock time now.
    pub fn new(writer: String, prefix: String, config_toml: String, start_t_ns: u64) -> Self {
        let start_unix_s =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0);
        Self { format_version: FORMAT_VERSION, start_t_ns, start_unix_s, writer, prefix, config_toml }
    }
}

/// One decoded record.
#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    Sensor(SensorSample),
    Telemetry(VescTelemetry),
    State(StateEstimate),
    Plan(Box<ControlPlan>),
    Queue(Box<ControlQueue>),
    Actuation(Actuation),
    Truth(GroundTruth),
}

impl Record {
    pub fn stream(&self) -> Stream {
        match self {
            Record::Sensor(_) => Stream::Sensor,
            Record::Telemetry(_) => Stream::Telemetry,
            Record::State(_) => Stream::State,
            Record::Plan(_) => Stream::Plan,
            Record::Queue(_) => Stream::Queue,
            Record::Actuation(_) => Stream::Actuation,
            Record::Truth(_) => Stream::Truth,
        }
    }

    /// The message's own sequence number.
    pub fn seq(&self) -> u64 {
        match self {
            Record::Sensor(m) => m.seq,
            Record::Telemetry(m) => m.seq,
            Record::State(m) => m.seq,
            Record::Plan(m) => m.seq,
            Record::Queue(m) => m.seq,
            Record::Actuation(m) => m.seq,
            Record::Truth(m) => m.seq,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("{path} is not an Optim-FKD recording (bad magic bytes; expected a file written by fkd-record)")]
    NotARecording { path: PathBuf },
    #[error("{path}: format version {found}, this build reads version {FORMAT_VERSION}")]
    Version { path: PathBuf, found: u32 },
    #[error("{path}: header is damaged: {reason}")]
    Header { path: PathBuf, reason: String },
    #[error("cannot encode a {stream} record: {reason}")]
    Encode { stream: &'static str, reason: String },
}

fn config() -> bincode::config::Configuration {
    bincode::config::standard()
}

/// The decoding configuration: [`config`] with a limit, so that a damaged length inside a header or message
/// (a string that claims 2^60 bytes) is an error instead of an allocation of that size (bincode allocates a
/// string's or vector's whole length before it reads the bytes).
fn decode_config() -> bincode::config::Configuration<
    bincode::config::LittleEndian,
    bincode::config::Varint,
    bincode::config::Limit<MAX_HEADER>,
> {
    config().with_limit::<MAX_HEADER>()
}

/// Writes a recording. Records are buffered; [`Writer::flush`] pushes them to the file (the recorder does so
/// several times a second, so a crash loses at most the last fraction of a second).
pub struct Writer {
    out: BufWriter<File>,
    path: PathBuf,
    buf: Box<[u8; MAX_RECORD]>,
    bytes: u64,
}

impl Writer {
    pub fn create(path: &Path, header: &Header) -> Result<Self, RecordError> {
        let io = |e: std::io::Error| RecordError::Io { path: path.to_path_buf(), reason: e.to_string() };
        let f = File::create(path).map_err(io)?;
        let mut out = BufWriter::with_capacity(256 * 1024, f);
        let h = bincode::encode_to_vec(header, config())
            .map_err(|e| RecordError::Encode { stream: "header", reason: e.to_string() })?;
        out.write_all(MAGIC).map_err(io)?;
        out.write_all(&(h.len() as u32).to_le_bytes()).map_err(io)?;
        out.write_all(&h).map_err(io)?;
        out.write_all(&crc32fast::hash(&h).to_le_bytes()).map_err(io)?;
        out.flush().map_err(io)?;
        Ok(Self { out, path: path.to_path_buf(), buf: Box::new([0; MAX_RECORD]), bytes: 0 })
    }

    /// Appends one message (no allocation).
    pub fn write<T: Encode>(&mut self, stream: Stream, msg: &T) -> Result<(), RecordError> {
        let n = bincode::encode_into_slice(msg, &mut self.buf[..], config())
            .map_err(|e| RecordError::Encode { stream: stream.name(), reason: e.to_string() })?;
        let tag = stream as u8;
        let len = (n as u32).to_le_bytes();
        let mut crc = crc32fast::Hasher::new();
        crc.update(&[tag]);
        crc.update(&len);
        crc.update(&self.buf[..n]);
        let io = |e: std::io::Error| RecordError::Io { path: self.path.clone(), reason: e.to_string() };
        self.out.write_all(&[tag]).map_err(io)?;
        self.out.write_all(&len).map_err(io)?;
        self.out.write_all(&self.buf[..n]).map_err(io)?;
        self.out.write_all(&crc.finalize().to_le_bytes()).map_err(io)?;
        self.bytes += n as u64 + 9;
        Ok(())
    }

    pub fn write_record(&mut self, r: &Record) -> Result<(), RecordError> {
        match r {
            Record::Sensor(m) => self.write(Stream::Sensor, m),
            Record::Telemetry(m) => self.write(Stream::Telemetry, m),
            Record::State(m) => self.write(Stream::State, m),
            Record::Plan(m) => self.write(Stream::Plan, m.as_ref()),
            Record::Queue(m) => self.write(Stream::Queue, m.as_ref()),
            Record::Actuation(m) => self.write(Stream::Actuation, m),
            Record::Truth(m) => self.write(Stream::Truth, m),
        }
    }

    pub fn flush(&mut self) -> Result<(), RecordError> {
        self.out.flush().map_err(|e| RecordError::Io { path: self.path.clone(), reason: e.to_string() })
    }

    /// Bytes of records written so far.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }
}

/// Where and why reading stopped before the end of the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cut {
    /// Byte offset of the first record that could not be read.
    pub offset: u64,
    pub reason: String,
}

/// Reads a recording record by record.
pub struct Reader {
    input: Box<dyn Read + Send>,
    path: PathBuf,
    header: Header,
    offset: u64,
    cut: Option<Cut>,
    buf: Vec<u8>,
}

impl Reader {
    pub fn open(path: &Path) -> Result<Self, RecordError> {
        let io = |e: std::io::Error| RecordError::Io { path: path.to_path_buf(), reason: e.to_string() };
        let file = File::open(path).map_err(io)?;
        let size = file.metadata().map_err(io)?.len();
        Self::from_reader(path, BufReader::with_capacity(256 * 1024, file), Some(size))
    }

    /// Reads a recording held in memory (`name` names it in messages).
    pub fn from_bytes(name: &Path, bytes: Vec<u8>) -> Result<Self, RecordError> {
        let size = bytes.len() as u64;
        Self::from_reader(name, std::io::Cursor::new(bytes), Some(size))
    }

    /// Reads a recording from `input` (`name` names it in messages; `size`, when known, bounds the header).
    pub fn from_reader(
        name: &Path,
        mut input: impl Read + Send + 'static,
        size: Option<u64>,
    ) -> Result<Self, RecordError> {
        let path = name;
        let mut magic = [0u8; 8];
        if input.read_exact(&mut magic).is_err() || &magic != MAGIC {
            return Err(RecordError::NotARecording { path: path.to_path_buf() });
        }
        let bad = |reason: String| RecordError::Header { path: path.to_path_buf(), reason };
        let mut len = [0u8; 4];
        input.read_exact(&mut len).map_err(|e| bad(format!("cannot read the header length: {e}")))?;
        let len = u32::from_le_bytes(len) as usize;
        if len > MAX_HEADER {
            return Err(bad(format!("header length {len} is implausible (expected at most {MAX_HEADER} bytes)")));
        }
        // Never allocate for a length the file cannot hold (a damaged length field in a short file).
        if let Some(size) = size {
            let room = size.saturating_sub(8 + 4 + 4);
            if len as u64 > room {
                return Err(bad(format!(
                    "header length {len} is more than the {room} bytes the file has after it (cut short or damaged)"
                )));
            }
        }
        let mut h = vec![0u8; len];
        input.read_exact(&mut h).map_err(|e| bad(format!("cannot read the {len}-byte header: {e}")))?;
        let mut crc = [0u8; 4];
        input.read_exact(&mut crc).map_err(|e| bad(format!("cannot read the header CRC: {e}")))?;
        if crc32fast::hash(&h) != u32::from_le_bytes(crc) {
            return Err(bad("CRC mismatch".into()));
        }
        let (header, _): (Header, usize) =
            bincode::decode_from_slice(&h, decode_config()).map_err(|e| bad(e.to_string()))?;
        if header.format_version != FORMAT_VERSION {
            return Err(RecordError::Version { path: path.to_path_buf(), found: header.format_version });
        }
        let offset = 8 + 4 + len as u64 + 4;
        Ok(Self {
            input: Box::new(input),
            path: path.to_path_buf(),
            header,
            offset,
            cut: None,
            buf: Vec::with_capacity(MAX_RECORD),
        })
    }

    pub fn header(&self) -> &Header {
        &self.header
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Where reading stopped early (a file cut short or damaged), once [`Reader::next_record`] returned `None`.
    pub fn cut(&self) -> Option<&Cut> {
        self.cut.as_ref()
    }

    /// The next record, or `None` at the end of the file or at the first incomplete or damaged record.
    pub fn next_record(&mut self) -> Option<Record> {
        if self.cut.is_some() {
            return None;
        }
        let start = self.offset;
        let mut head = [0u8; 5];
        match read_full(&mut self.input, &mut head) {
            Ok(0) => return None, // clean end
            Ok(5) => {}
            Ok(_) => return self.stop(start, "incomplete record header (file cut short)"),
            Err(e) => return self.stop(start, &e.to_string()),
        }
        let len = u32::from_le_bytes([head[1], head[2], head[3], head[4]]) as usize;
        if len > MAX_RECORD {
            return self.stop(start, &format!("record length {len} is implausible (damaged)"));
        }
        self.buf.resize(len + 4, 0);
        match read_full(&mut self.input, &mut self.buf) {
            Ok(n) if n == len + 4 => {}
            Ok(_) => return self.stop(start, "incomplete record (file cut short)"),
            Err(e) => return self.stop(start, &e.to_string()),
        }
        let mut crc = crc32fast::Hasher::new();
        crc.update(&head);
        crc.update(&self.buf[..len]);
        let stored = u32::from_le_bytes([self.buf[len], self.buf[len + 1], self.buf[len + 2], self.buf[len + 3]]);
        if crc.finalize() != stored {
            return self.stop(start, "record CRC mismatch (damaged)");
        }
        let payload = &self.buf[..len];
        let rec = match Stream::from_tag(head[0]) {
            Some(Stream::Sensor) => decode(payload).map(Record::Sensor),
            Some(Stream::Telemetry) => decode(payload).map(Record::Telemetry),
            Some(Stream::State) => decode(payload).map(Record::State),
            Some(Stream::Plan) => decode(payload).map(|m| Record::Plan(Box::new(m))),
            Some(Stream::Queue) => decode(payload).map(|m| Record::Queue(Box::new(m))),
            Some(Stream::Actuation) => decode(payload).map(Record::Actuation),
            Some(Stream::Truth) => decode(payload).map(Record::Truth),
            None => Err(format!("unknown stream tag {} (expected 1 to {})", head[0], Stream::ALL.len())),
        };
        match rec {
            Ok(r) => {
                self.offset += 5 + len as u64 + 4;
                Some(r)
            }
            Err(e) => self.stop(start, &e),
        }
    }

    /// Bytes read so far (the offset of the next record).
    pub fn offset(&self) -> u64 {
        self.offset
    }

    fn stop(&mut self, offset: u64, reason: &str) -> Option<Record> {
        self.cut = Some(Cut { offset, reason: reason.to_string() });
        None
    }
}

impl Iterator for Reader {
    type Item = Record;
    fn next(&mut self) -> Option<Record> {
        self.next_record()
    }
}

fn decode<T: Decode<()>>(p: &[u8]) -> Result<T, String> {
    bincode::decode_from_slice(p, decode_config()).map(|(v, _)| v).map_err(|e| e.to_string())
}

fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// Per-stream sequence accounting: how many were written, and how many the sequence numbers say are
/// missing (a gap), with publisher restarts (the sequence starting over) counted apart.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SeqCount {
    pub written: u64,
    pub missed: u64,
    pub restarts: u64,
    last: Option<u64>,
}

impl SeqCount {
    pub fn observe(&mut self, seq: u64) {
        self.written += 1;
        match self.last {
            Some(l) if seq > l => self.missed += seq - l - 1,
            Some(_) => self.restarts += 1,
            None => {}
        }
        self.last = Some(seq);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("fkd_record_test_{}_{name}", std::process::id()))
    }

    fn header() -> Header {
        Header {
            format_version: FORMAT_VERSION,
            start_t_ns: 5,
            start_unix_s: 1.5,
            writer: "test".into(),
            prefix: "fkd".into(),
            config_toml: "[ipc]\nprefix = \"fkd\"\n".into(),
        }
    }

    fn records() -> Vec<Record> {
        let mut v = Vec::new();
        for i in 0..50u64 {
            v.push(Record::Sensor(SensorSample { seq: i, t_meas_ns: i * 5, ..Default::default() }));
            let mut plan = ControlPlan { seq: i, len: 3, ..Default::default() };
            plan.controls[2] = Control { v: i as f64, omega: -1.0 };
            v.push(Record::Plan(Box::new(plan)));
            v.push(Record::Actuation(Actuation { seq: i, erpm: 1234.5, ..Default::default() }));
        }
        v
    }

    #[test]
    fn round_trip_every_record() {
        let p = tmp("rt");
        let mut w = Writer::create(&p, &header()).unwrap();
        for r in records() {
            w.write_record(&r).unwrap();
        }
        w.flush().unwrap();
        drop(w);
        let mut r = Reader::open(&p).unwrap();
        assert_eq!(r.header(), &header());
        let got: Vec<Record> = r.by_ref().collect();
        assert_eq!(got, records());
        assert_eq!(r.cut(), None);
        let _ = std::fs::remove_file(p);
    }

    #[test]
    fn a_file_cut_anywhere_reads_up_to_its_last_complete_record() {
        let p = tmp("cut");
        let mut w = Writer::create(&p, &header()).unwrap();
        let all = records();
        let mut ends = Vec::new();
        for r in &all {
            w.write_record(r).unwrap();
            w.flush().unwrap();
            ends.push(std::fs::metadata(&p).unwrap().len());
        }
        drop(w);
        let full = std::fs::read(&p).unwrap();
        let q = tmp("cut2");
        for cut in [ends[0] + 1, ends[10] - 3, ends[40], ends[77] + 7, full.len() as u64 - 1] {
            std::fs::write(&q, &full[..cut as usize]).unwrap();
            let mut r = Reader::open(&q).unwrap();
            let got: Vec<Record> = r.by_ref().collect();
            let complete = ends.iter().filter(|&&e| e <= cut).count();
            assert_eq!(got.len(), complete, "cut at {cut}");
            assert_eq!(&got[..], &all[..complete]);
            if ends.contains(&cut) {
                assert_eq!(r.cut(), None);
            } else {
                assert!(r.cut().unwrap().reason.contains("cut short"), "{:?}", r.cut());
            }
        }
        // A flipped byte in the middle: everything before it survives, the damage is named.
        let mut bad = full.clone();
        let at = ends[20] as usize + 7;
        bad[at] ^= 0xff;
        std::fs::write(&q, &bad).unwrap();
        let mut r = Reader::open(&q).unwrap();
        assert_eq!(r.by_ref().count(), 21);
        assert_eq!(r.cut().unwrap().offset, ends[20]);
        let _ = std::fs::remove_file(p);
        let _ = std::fs::remove_file(q);
    }

    #[test]
    fn not_a_recording_is_named() {
        let p = tmp("junk");
        std::fs::write(&p, b"hello world, not a log").unwrap();
        let e = Reader::open(&p).err().unwrap().to_string();
        assert!(e.contains("not an Optim-FKD recording") && e.contains(p.to_str().unwrap()), "{e}");
        let _ = std::fs::remove_file(p);
    }

    #[test]
    fn sequence_accounting() {
        let mut c = SeqCount::default();
        for s in [0, 1, 2, 5, 6, 0, 1] {
            c.observe(s);
        }
        assert_eq!((c.written, c.missed, c.restarts), (7, 2, 1));
    }
}
