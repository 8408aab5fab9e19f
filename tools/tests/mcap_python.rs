//! `fkd-record export --mcap` read back by an independent reader: the Python `mcap` package (installed into
//! .venv by scripts/setup). A minute of simulated driving (fkd-collect-fast: sensor, telemetry, state, the
//! teleop's queues, actuation, ground truth) plus plans (and queues) made from its states, so that every
//! stream is present; the channels, schemas and per-topic message counts must match the source recording.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use fkd_common::record::{Reader, Record, Stream, Writer};
use fkd_common::{ControlPlan, ControlQueue};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn run(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(out.status.success(), "{cmd:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// The channels a stream's records become, with their schemas (what docs/mcap.md promises).
fn expected_channels(s: Stream) -> &'static [(&'static str, &'static str)] {
    match s {
        Stream::Sensor => &[("/fkd/sensor", "fkd.SensorSample"), ("/fkd/sensor/pose", "foxglove.PoseInFrame")],
        Stream::Telemetry => &[("/fkd/telemetry", "fkd.VescTelemetry")],
        Stream::State => &[
            ("/fkd/state", "fkd.StateEstimate"),
            ("/fkd/state/pose", "foxglove.PoseInFrame"),
            ("/tf", "foxglove.FrameTransform"),
        ],
        Stream::Plan => &[("/fkd/plan", "fkd.ControlPlan"), ("/fkd/plan/predicted", "foxglove.PosesInFrame")],
        Stream::Queue => &[("/fkd/queue", "fkd.ControlQueue")],
        Stream::Actuation => &[("/fkd/actuation", "fkd.Actuation")],
        Stream::Truth => &[("/fkd/truth", "fkd.GroundTruth"), ("/fkd/truth/pose", "foxglove.PoseInFrame")],
    }
}

#[test]
fn mcap_export_reads_back_in_python_with_every_stream_and_message() {
    let python = repo().join(".venv/bin/python3");
    assert!(python.is_file(), "this test needs {} with `mcap`: run scripts/setup", python.display());
    let dir = std::env::temp_dir().join(format!("fkd_mcap_python_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let drive = dir.join("drive.fkdlog");
    let cfg = repo().join("config/default.toml");
    // A minute in the suite; `FKD_MCAP_TEST_MINUTES=10` runs the same check on a 10-minute recording.
    let minutes = std::env::var("FKD_MCAP_TEST_MINUTES").unwrap_or_else(|_| "1".into());
    run(Command::new(env!("CARGO_BIN_EXE_fkd-collect-fast"))
        .args(["--minutes", minutes.as_str(), "--seed", "3", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&drive));

    // The same records, plus a plan and a queue after every 10th state estimate (predicting its states).
    let mut reader = Reader::open(&drive).unwrap();
    let all = dir.join("all.fkdlog");
    let mut w = Writer::create(&all, &reader.header().clone()).unwrap();
    let mut counts: BTreeMap<Stream, u64> = BTreeMap::new();
    let mut plans = 0u64;
    for rec in reader.by_ref() {
        w.write_record(&rec).unwrap();
        *counts.entry(rec.stream()).or_default() += 1;
        if let Record::State(s) = &rec {
            if s.seq % 10 == 0 {
                let mut p = ControlPlan {
                    seq: plans,
                    t_pub_ns: s.t_pub_ns + 1,
                    t_origin_ns: s.t_ns,
                    len: 20,
                    ..Default::default()
                };
                p.dt_ns = 50_000_000;
                p.predicted[..20].fill(s.state);
                let q = ControlQueue { seq: plans, t_pub_ns: s.t_pub_ns + 2, len: 19, ..Default::default() };
                w.write_record(&Record::Plan(Box::new(p))).unwrap();
                w.write_record(&Record::Queue(Box::new(q))).unwrap();
                *counts.entry(Stream::Plan).or_default() += 1;
                *counts.entry(Stream::Queue).or_default() += 1;
                plans += 1;
            }
        }
    }
    assert!(reader.cut().is_none());
    w.flush().unwrap();
    drop(w);
    for s in Stream::ALL {
        assert!(counts.get(&s).copied().unwrap_or(0) > 0, "the test recording has no {} records", s.name());
    }

    let mcap = dir.join("all.mcap");
    let out = Command::new(env!("CARGO_BIN_EXE_fkd-record"))
        .arg("export")
        .arg(&all)
        .arg("--mcap")
        .arg(&mcap)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let read: serde_json::Value =
        serde_json::from_str(&run(Command::new(&python).arg(repo().join("tools/tests/mcap_read.py")).arg(&mcap)))
            .unwrap();

    let topics = read["topics"].as_object().unwrap();
    let mut expected_total = 0;
    let mut expected_topics = 0;
    for s in Stream::ALL {
        for (topic, schema) in expected_channels(s) {
            let t = &topics.get(*topic).unwrap_or_else(|| panic!("no topic {topic} in {read}"));
            assert_eq!(t["schema"], *schema, "{topic}");
            assert_eq!(t["schema_encoding"], "jsonschema", "{topic}");
            assert_eq!(t["message_encoding"], "json", "{topic}");
            assert_eq!(t["count"].as_u64(), Some(counts[&s]), "{topic}: messages read vs {} records", s.name());
            expected_total += counts[&s];
            expected_topics += 1;
        }
    }
    assert_eq!(topics.len(), expected_topics, "{read}");
    assert_eq!(read["channel_count"].as_u64(), Some(expected_topics as u64));
    assert_eq!(read["statistics_message_count"].as_u64(), Some(expected_total));
    assert_eq!(read["metadata"], serde_json::json!(["fkd.header"]));
    let _ = std::fs::remove_dir_all(dir);
}
