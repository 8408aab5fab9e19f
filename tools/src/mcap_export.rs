//! Export of a recording to MCAP, the file format Foxglove, the `mcap` command line tool and the `mcap`
//! readers of Python, Rust, C++ and Go open.
//!
//! Every message is JSON (`message_encoding = "json"`, schemas `jsonschema`), uncompressed in indexed
//! chunks. Each stream of the recording becomes one channel with all of the message's fields
//! (`/fkd/<stream>`, schema `fkd.<Type>`; a plan or queue carries only its `len` used steps). Beside them,
//! channels in Foxglove's well-known schemas, so that a stock 3D panel shows the scene:
//!
//! | topic | schema | from |
//! |---|---|---|
//! | `/fkd/sensor/pose` | `foxglove.PoseInFrame` | each sensor sample, at its measurement time |
//! | `/fkd/state/pose` | `foxglove.PoseInFrame` | each state estimate |
//! | `/tf` | `foxglove.FrameTransform` | each state estimate: `map` -> `base_link` |
//! | `/fkd/truth/pose` | `foxglove.PoseInFrame` | each ground-truth sample (simulator only) |
//! | `/fkd/plan/predicted` | `foxglove.PosesInFrame` | each plan: its predicted states |
//!
//! Frames are REP-103: `map` is the world frame of the recording (x, y in metres, z = 0), `base_link` the
//! car (x forward, y left). Times are `CLOCK_MONOTONIC` nanoseconds as in the recording: a message's log and
//! publish time is when it was published (received, for telemetry and actuation), a Foxglove message's
//! `timestamp` is the time it is valid for. The recording's header (writer, prefix, start times, the merged
//! configuration) is the MCAP metadata record `fkd.header`.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use fkd_common::record::{Cut, Header, Reader, Record, RecordError, SeqCount, Stream};
use fkd_common::*;
use serde_json::{json, Value};

/// The world frame of every pose.
pub const WORLD_FRAME: &str = "map";
/// The car's frame.
pub const CAR_FRAME: &str = "base_link";
/// The name of the metadata record that holds the recording's header.
pub const HEADER_METADATA: &str = "fkd.header";

#[derive(Debug, thiserror::Error)]
pub enum McapExportError {
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("cannot create {path}: {reason}")]
    Create { path: PathBuf, reason: String },
    #[error("writing MCAP to {path}: {source}")]
    Mcap { path: PathBuf, source: mcap::McapError },
}

/// What an export wrote.
#[derive(Debug, Clone, Default)]
pub struct McapSummary {
    /// Records read per stream of the recording.
    pub records: BTreeMap<&'static str, SeqCount>,
    /// Messages written per MCAP topic.
    pub messages: BTreeMap<&'static str, u64>,
    pub cut: Option<Cut>,
}

/// One MCAP message made from a record: its topic, schema name and JSON body.
#[derive(Debug, Clone, PartialEq)]
pub struct Msg {
    pub topic: &'static str,
    pub schema: &'static str,
    pub body: Value,
}

/// A Foxglove `Time` (sec, nsec) of a `CLOCK_MONOTONIC` time.
pub fn time(t_ns: u64) -> Value {
    json!({ "sec": t_ns / 1_000_000_000, "nsec": t_ns % 1_000_000_000 })
}

fn state_json(s: &State) -> Value {
    json!({ "x": s.x, "y": s.y, "theta": s.theta, "vx": s.vx, "vy": s.vy, "omega": s.omega })
}

fn control_json(c: &Control) -> Value {
    json!({ "v": c.v, "omega": c.omega })
}

/// A planar pose as foxglove.Pose: position (x, y, 0), orientation the yaw quaternion.
pub fn pose(s: &State) -> Value {
    let (sin, cos) = (0.5 * s.theta).sin_cos();
    json!({
        "position": { "x": s.x, "y": s.y, "z": 0.0 },
        "orientation": { "x": 0.0, "y": 0.0, "z": sin, "w": cos },
    })
}

fn pose_in_frame(topic: &'static str, t_ns: u64, s: &State) -> Msg {
    Msg {
        topic,
        schema: "foxglove.PoseInFrame",
        body: json!({ "timestamp": time(t_ns), "frame_id": WORLD_FRAME, "pose": pose(s) }),
    }
}

fn raw(topic: &'static str, schema: &'static str, body: Value) -> Msg {
    Msg { topic, schema, body }
}

/// The time a record is logged at: when it was published (or received, for telemetry and actuation).
pub fn log_time(rec: &Record) -> u64 {
    match rec {
        Record::Sensor(m) => m.t_pub_ns,
        Record::Telemetry(m) => m.t_ns,
        Record::State(m) => m.t_pub_ns,
        Record::Plan(m) => m.t_pub_ns,
        Record::Queue(m) => m.t_pub_ns,
        Record::Actuation(m) => m.t_ns,
        Record::Truth(m) => m.t_ns,
    }
}

/// The MCAP messages of one record: first the stream's own channel, then the Foxglove views of it.
pub fn messages(rec: &Record) -> Vec<Msg> {
    match rec {
        Record::Sensor(m) => vec![
            raw(
                "/fkd/sensor",
                "fkd.SensorSample",
                json!({ "seq": m.seq, "t_meas_ns": m.t_meas_ns, "t_pub_ns": m.t_pub_ns, "state": state_json(&m.state) }),
            ),
            pose_in_frame("/fkd/sensor/pose", m.t_meas_ns, &m.state),
        ],
        Record::Telemetry(m) => vec![raw(
            "/fkd/telemetry",
            "fkd.VescTelemetry",
            json!({
                "seq": m.seq, "t_ns": m.t_ns, "src_seq": m.src_seq, "src_t_ns": m.src_t_ns, "rpm": m.rpm,
                "duty": m.duty, "motor_current": m.motor_current, "input_current": m.input_current,
                "input_voltage": m.input_voltage, "temp_fet": m.temp_fet, "temp_motor": m.temp_motor,
                "tachometer": m.tachometer, "tachometer_abs": m.tachometer_abs, "fault_code": m.fault_code,
            }),
        )],
        Record::State(m) => vec![
            raw(
                "/fkd/state",
                "fkd.StateEstimate",
                json!({
                    "seq": m.seq, "t_ns": m.t_ns, "t_pub_ns": m.t_pub_ns, "src_seq": m.src_seq,
                    "src_t_ns": m.src_t_ns, "state": state_json(&m.state), "flags": m.flags,
                }),
            ),
            pose_in_frame("/fkd/state/pose", m.t_ns, &m.state),
            Msg {
                topic: "/tf",
                schema: "foxglove.FrameTransform",
                body: {
                    let p = pose(&m.state);
                    json!({
                        "timestamp": time(m.t_ns), "parent_frame_id": WORLD_FRAME, "child_frame_id": CAR_FRAME,
                        "translation": p["position"], "rotation": p["orientation"],
                    })
                },
            },
        ],
        Record::Plan(p) => {
            let n = (p.len as usize).min(MAX_STEPS);
            let dt = p.dt_ns;
            vec![
                raw(
                    "/fkd/plan",
                    "fkd.ControlPlan",
                    json!({
                        "seq": p.seq, "t_pub_ns": p.t_pub_ns, "src_seq": p.src_seq, "src_t_ns": p.src_t_ns,
                        "t_origin_ns": p.t_origin_ns, "dt_ns": dt, "len": p.len, "status": p.status,
                        "iterations": p.iterations, "cost": p.cost, "solve_ns": p.solve_ns,
                        "controls": p.controls[..n].iter().map(control_json).collect::<Vec<_>>(),
                        "predicted": p.predicted[..n].iter().map(state_json).collect::<Vec<_>>(),
                    }),
                ),
                Msg {
                    topic: "/fkd/plan/predicted",
                    schema: "foxglove.PosesInFrame",
                    body: json!({
                        "timestamp": time(p.t_origin_ns), "frame_id": WORLD_FRAME,
                        "poses": p.predicted[..n].iter().map(pose).collect::<Vec<_>>(),
                    }),
                },
            ]
        }
        Record::Queue(q) => {
            let n = (q.len as usize).min(MAX_STEPS);
            vec![raw(
                "/fkd/queue",
                "fkd.ControlQueue",
                json!({
                    "seq": q.seq, "t_pub_ns": q.t_pub_ns, "src_seq": q.src_seq, "src_t_ns": q.src_t_ns,
                    "t_start_ns": q.t_start_ns, "dt_ns": q.dt_ns, "len": q.len,
                    "controls": q.controls[..n].iter().map(control_json).collect::<Vec<_>>(),
                }),
            )]
        }
        Record::Actuation(m) => vec![raw(
            "/fkd/actuation",
            "fkd.Actuation",
            json!({
                "seq": m.seq, "t_ns": m.t_ns, "t_deadline_ns": m.t_deadline_ns, "t_wake_ns": m.t_wake_ns,
                "src_seq": m.src_seq, "src_t_ns": m.src_t_ns, "slot_t_ns": m.slot_t_ns,
                "control": control_json(&m.control), "steer": m.steer, "erpm": m.erpm, "servo": m.servo,
                "brake_current": m.brake_current, "mode": m.mode, "serial_ok": m.serial_ok,
            }),
        )],
        Record::Truth(m) => vec![
            raw(
                "/fkd/truth",
                "fkd.GroundTruth",
                json!({
                    "seq": m.seq, "t_ns": m.t_ns, "state": state_json(&m.state), "steer": m.steer,
                    "erpm": m.erpm, "ax": m.ax, "ay": m.ay, "esc_mode": m.esc_mode,
                }),
            ),
            pose_in_frame("/fkd/truth/pose", m.t_ns, &m.state),
        ],
    }
}

/// A record of `stream` with every array one step long: its messages give each channel's schema.
fn prototype(stream: Stream) -> Record {
    match stream {
        Stream::Sensor => Record::Sensor(SensorSample::default()),
        Stream::Telemetry => Record::Telemetry(VescTelemetry::default()),
        Stream::State => Record::State(StateEstimate::default()),
        Stream::Plan => Record::Plan(Box::new(ControlPlan { len: 1, ..Default::default() })),
        Stream::Queue => Record::Queue(Box::new(ControlQueue { len: 1, ..Default::default() })),
        Stream::Actuation => Record::Actuation(Actuation::default()),
        Stream::Truth => Record::Truth(GroundTruth::default()),
    }
}

/// The JSON Schema of a value shaped like `v` (integers stay integers: the prototypes hold the Rust types).
pub fn schema_of(v: &Value) -> Value {
    match v {
        Value::Null => json!({}),
        Value::Bool(_) => json!({ "type": "boolean" }),
        Value::Number(n) if n.is_f64() => json!({ "type": "number" }),
        Value::Number(_) => json!({ "type": "integer" }),
        Value::String(_) => json!({ "type": "string" }),
        Value::Array(a) => json!({ "type": "array", "items": a.first().map(schema_of).unwrap_or(json!({})) }),
        Value::Object(o) => json!({
            "type": "object",
            "properties": o.iter().map(|(k, v)| (k.clone(), schema_of(v))).collect::<serde_json::Map<_, _>>(),
        }),
    }
}

/// One JSON channel: its topic, schema name and JSON Schema (serialized).
#[derive(Debug, Clone)]
pub struct ChannelSpec {
    pub topic: &'static str,
    pub schema: &'static str,
    pub schema_json: Vec<u8>,
}

/// The JSON Schema (titled `schema`, serialized) of messages shaped like `example`.
pub fn json_schema(schema: &str, example: &Value) -> Vec<u8> {
    let mut s = schema_of(example);
    s["title"] = json!(schema);
    serde_json::to_vec(&s).expect("a JSON value serializes")
}

/// The channels the records of `stream` are written to (as [`messages`] makes them), with their schemas.
pub fn channels(stream: Stream) -> Vec<ChannelSpec> {
    messages(&prototype(stream))
        .into_iter()
        .map(|m| ChannelSpec { topic: m.topic, schema: m.schema, schema_json: json_schema(m.schema, &m.body) })
        .collect()
}

/// Writes records to an MCAP file, registering a stream's channels at its first record.
pub struct McapWriter {
    path: PathBuf,
    w: mcap::Writer<BufWriter<File>>,
    channels: HashMap<&'static str, u16>,
    messages: BTreeMap<&'static str, u64>,
}

impl McapWriter {
    /// Creates `path` and writes the recording's `header` as the metadata record [`HEADER_METADATA`].
    pub fn create(path: &Path, header: &Header) -> Result<Self, McapExportError> {
        let f = File::create(path)
            .map_err(|e| McapExportError::Create { path: path.to_path_buf(), reason: e.to_string() })?;
        let opts = mcap::WriteOptions::new().library(format!("fkd-tools {}", env!("CARGO_PKG_VERSION")));
        let mut me = McapWriter {
            path: path.to_path_buf(),
            w: opts.create(BufWriter::new(f)).map_err(|e| mcap_err(path, e))?,
            channels: HashMap::new(),
            messages: BTreeMap::new(),
        };
        let metadata = BTreeMap::from([
            ("format_version".to_string(), header.format_version.to_string()),
            ("start_t_ns".to_string(), header.start_t_ns.to_string()),
            ("start_unix_s".to_string(), header.start_unix_s.to_string()),
            ("writer".to_string(), header.writer.clone()),
            ("prefix".to_string(), header.prefix.clone()),
            ("config_toml".to_string(), header.config_toml.clone()),
        ]);
        me.w.write_metadata(&mcap::records::Metadata { name: HEADER_METADATA.to_string(), metadata })
            .map_err(|e| mcap_err(path, e))?;
        Ok(me)
    }

    fn register(&mut self, stream: Stream) -> Result<(), McapExportError> {
        for m in channels(stream) {
            let sid = self.w.add_schema(m.schema, "jsonschema", &m.schema_json).map_err(|e| mcap_err(&self.path, e))?;
            let meta = BTreeMap::from([("fkd.stream".to_string(), stream.name().to_string())]);
            let cid = self.w.add_channel(sid, m.topic, "json", &meta).map_err(|e| mcap_err(&self.path, e))?;
            self.channels.insert(m.topic, cid);
            self.messages.insert(m.topic, 0);
        }
        Ok(())
    }

    /// Writes the messages of one record.
    pub fn write(&mut self, rec: &Record) -> Result<(), McapExportError> {
        let msgs = messages(rec);
        if !self.channels.contains_key(msgs[0].topic) {
            self.register(rec.stream())?;
        }
        let t = log_time(rec);
        for m in msgs {
            let header = mcap::records::MessageHeader {
                channel_id: self.channels[m.topic],
                // MCAP's sequence is 32 bits; the full one is in the body.
                sequence: rec.seq() as u32,
                log_time: t,
                publish_time: t,
            };
            let body = serde_json::to_vec(&m.body).expect("a JSON value serializes");
            self.w.write_to_known_channel(&header, &body).map_err(|e| mcap_err(&self.path, e))?;
            *self.messages.get_mut(m.topic).expect("registered") += 1;
        }
        Ok(())
    }

    /// Writes the summary (indexes, statistics) and closes the file; returns the messages per topic.
    pub fn finish(mut self) -> Result<BTreeMap<&'static str, u64>, McapExportError> {
        self.w.finish().map_err(|e| mcap_err(&self.path, e))?;
        Ok(self.messages)
    }
}

fn mcap_err(path: &Path, source: mcap::McapError) -> McapExportError {
    McapExportError::Mcap { path: path.to_path_buf(), source }
}

/// Reads the recording `file` and writes it to the MCAP file `out`. A recording cut short by a crash
/// exports everything up to the cut; the summary says where it was.
pub fn export_mcap(file: &Path, out: &Path) -> Result<McapSummary, McapExportError> {
    let mut reader = Reader::open(file)?;
    let mut w = McapWriter::create(out, reader.header())?;
    let mut records: BTreeMap<&'static str, SeqCount> = BTreeMap::new();
    for rec in reader.by_ref() {
        records.entry(rec.stream().name()).or_default().observe(rec.seq());
        w.write(&rec)?;
    }
    Ok(McapSummary { records, messages: w.finish()?, cut: reader.cut().cloned() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_common::record::{Writer, FORMAT_VERSION};

    fn header() -> Header {
        Header {
            format_version: FORMAT_VERSION,
            start_t_ns: 7,
            start_unix_s: 1.5,
            writer: "test".into(),
            prefix: "p".into(),
            config_toml: "[sim]\n".into(),
        }
    }

    #[test]
    fn every_stream_has_its_own_channel_first_and_fields_survive() {
        for s in Stream::ALL {
            let m = messages(&prototype(s));
            assert_eq!(m[0].topic, format!("/fkd/{}", s.name()));
            assert!(m[0].schema.starts_with("fkd."));
        }
        let st = State { x: 1.0, y: -2.0, theta: std::f64::consts::FRAC_PI_2, vx: 3.0, vy: 0.1, omega: 0.2 };
        let m =
            messages(&Record::State(StateEstimate { seq: 9, t_ns: 1_500_000_001, state: st, ..Default::default() }));
        assert_eq!(m.iter().map(|m| m.topic).collect::<Vec<_>>(), ["/fkd/state", "/fkd/state/pose", "/tf"]);
        assert_eq!(m[0].body["state"]["vy"], json!(0.1));
        assert_eq!(m[1].body["timestamp"], json!({ "sec": 1, "nsec": 500_000_001 }));
        let q = &m[2].body["rotation"];
        let (z, w) = (q["z"].as_f64().unwrap(), q["w"].as_f64().unwrap());
        assert!((2.0 * z.atan2(w) - st.theta).abs() < 1e-12, "{q}");
        assert_eq!(m[2].body["child_frame_id"], json!(CAR_FRAME));
        // A plan carries its used steps only.
        let mut p = ControlPlan { len: 3, ..Default::default() };
        p.predicted[2].x = 4.0;
        let m = messages(&Record::Plan(Box::new(p)));
        assert_eq!(m[0].body["controls"].as_array().unwrap().len(), 3);
        assert_eq!(m[1].body["poses"][2]["position"]["x"], json!(4.0));
    }

    #[test]
    fn schemas_keep_integer_and_number_apart() {
        let s = schema_of(&messages(&prototype(Stream::Plan))[0].body);
        assert_eq!(s["properties"]["seq"]["type"], "integer");
        assert_eq!(s["properties"]["cost"]["type"], "number");
        assert_eq!(s["properties"]["predicted"]["items"]["properties"]["theta"]["type"], "number");
    }

    #[test]
    fn export_reads_back_with_the_rust_reader() {
        let dir = std::env::temp_dir().join(format!("fkd_mcap_test_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("run.fkdlog");
        let mut w = Writer::create(&file, &header()).unwrap();
        for seq in 0..5u64 {
            w.write(Stream::Sensor, &SensorSample { seq, t_pub_ns: 100 + seq, ..Default::default() }).unwrap();
        }
        w.write(Stream::Actuation, &Actuation { seq: 0, erpm: 5536.0, ..Default::default() }).unwrap();
        w.flush().unwrap();
        drop(w);
        let out = dir.join("run.mcap");
        let s = export_mcap(&file, &out).unwrap();
        assert_eq!(s.records["sensor"].written, 5);
        assert_eq!(s.messages["/fkd/sensor/pose"], 5);
        let bytes = std::fs::read(&out).unwrap();
        let mut counts: BTreeMap<String, u64> = BTreeMap::new();
        let mut erpm = None;
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            *counts.entry(m.channel.topic.clone()).or_default() += 1;
            assert_eq!(m.channel.message_encoding, "json");
            assert_eq!(m.channel.schema.as_ref().unwrap().encoding, "jsonschema");
            let v: Value = serde_json::from_slice(&m.data).unwrap();
            if m.channel.topic == "/fkd/actuation" {
                erpm = v["erpm"].as_f64();
            }
        }
        let expect: BTreeMap<String, u64> = [("/fkd/sensor", 5), ("/fkd/sensor/pose", 5), ("/fkd/actuation", 1)]
            .map(|(t, n)| (t.to_string(), n))
            .into();
        assert_eq!(counts, expect);
        assert_eq!(erpm, Some(5536.0));
        let summary = mcap::Summary::read(&bytes).unwrap().expect("an indexed file");
        assert_eq!(summary.stats.unwrap().message_count, 11);
        assert_eq!(summary.metadata_indexes[0].name, HEADER_METADATA);
        let _ = std::fs::remove_dir_all(dir);
    }
}
