//! `fkd-record`: records every stream to one crash-safe file; exports it to CSV or MCAP; summarizes it.

use std::path::PathBuf;
use std::sync::atomic::Ordering;

use clap::{Parser, Subcommand};
use fkd_common::cli::{exit_on_error, shutdown_flag, SystemArgs};
use fkd_common::clock::{ns_to_s, s_to_ns, Clock, MonotonicClock};
use fkd_common::ipc::{self, Sub, TopicType};
use fkd_common::record::{Header, Reader, SeqCount, Stream, Writer};
use fkd_common::*;

#[derive(Parser, Debug)]
#[command(
    name = "fkd-record",
    version,
    about = "Record every stream to one file; export it to CSV or MCAP (Foxglove); summarize it"
)]
struct Args {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Record sensor, state, telemetry, actuation, plan, queue and ground truth (when present) to FILE until
    /// SIGINT/SIGTERM or --duration; prints per stream how many samples were written and how many missed.
    Record {
        /// Output file (conventionally *.fkdlog).
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        /// Stop after this many seconds.
        #[arg(long, value_name = "SECONDS")]
        duration: Option<f64>,
        /// Also write the recording as MCAP to this file when recording stops (the *.fkdlog stays the
        /// crash-safe copy: after a crash, `fkd-record export FILE --mcap OUT` makes the MCAP from it).
        #[arg(long, value_name = "OUT.mcap")]
        mcap: Option<PathBuf>,
        #[command(flatten)]
        sys: SystemArgs,
    },
    /// Write one CSV per stream into DIR (numpy: genfromtxt(path, delimiter=",", names=True)), or with
    /// --mcap one MCAP file (JSON messages: one channel per stream plus Foxglove poses, /tf and the plan's
    /// predicted poses; see docs/mcap.md). A file cut short by a crash exports everything up to its last
    /// complete record.
    #[command(group = clap::ArgGroup::new("target").required(true))]
    Export {
        /// The recording.
        file: PathBuf,
        /// Output directory for the CSV files.
        #[arg(long, value_name = "DIR", group = "target")]
        out: Option<PathBuf>,
        /// Output MCAP file.
        #[arg(long, value_name = "OUT.mcap", group = "target")]
        mcap: Option<PathBuf>,
    },
    /// Print the header and per-stream counts of a recording.
    Info {
        /// The recording.
        file: PathBuf,
    },
}

fn main() {
    let r = match Args::parse().cmd {
        Cmd::Record { out, duration, mcap, sys } => {
            record(&out, duration, sys).and_then(|()| mcap.map_or(Ok(()), |m| export_mcap(&out, &m)))
        }
        Cmd::Export { file, out: Some(out), .. } => export(file, out),
        Cmd::Export { file, mcap: Some(m), .. } => export_mcap(&file, &m),
        Cmd::Export { .. } => unreachable!("clap requires --out or --mcap"),
        Cmd::Info { file } => info(file),
    };
    exit_on_error("fkd-record", r);
}

struct Tap<T: TopicType> {
    stream: Stream,
    sub: Sub<T>,
    count: SeqCount,
}

impl<T: TopicType + bincode::Encode> Tap<T> {
    fn new(node: &ipc::Node, prefix: &str, topic: &ipc::Topic, stream: Stream) -> Result<Self, ipc::IpcError> {
        Ok(Self { stream, sub: Sub::observer(node, prefix, topic)?, count: SeqCount::default() })
    }
    /// Writes everything pending; returns how many.
    fn drain(&mut self, w: &mut Writer, seq: impl Fn(&T) -> u64) -> Result<usize, Box<dyn std::error::Error>> {
        let mut n = 0;
        while let Some(m) = self.sub.recv()? {
            w.write(self.stream, &m)?;
            self.count.observe(seq(&m));
            n += 1;
        }
        Ok(n)
    }
}

fn summary_line(name: &str, c: &SeqCount) -> String {
    format!("  {name:<10} {:>9} written {:>7} missed {:>4} publisher restarts", c.written, c.missed, c.restarts)
}

fn record(out: &std::path::Path, duration: Option<f64>, sys: SystemArgs) -> Result<(), Box<dyn std::error::Error>> {
    let (cfg, prefix) = sys.load()?;
    let stop = shutdown_flag()?;
    let clock = MonotonicClock;
    let start = clock.now_ns();
    let header = Header::new(format!("fkd-record {}", env!("CARGO_PKG_VERSION")), prefix.clone(), cfg.to_toml(), start);
    let mut w = Writer::create(out, &header)?;
    let node = ipc::node("fkd-record", &prefix)?;
    let p = prefix.as_str();
    let mut sensor = Tap::<SensorSample>::new(&node, p, &ipc::SENSOR, Stream::Sensor)?;
    let mut telemetry = Tap::<VescTelemetry>::new(&node, p, &ipc::TELEMETRY, Stream::Telemetry)?;
    let mut state = Tap::<StateEstimate>::new(&node, p, &ipc::STATE, Stream::State)?;
    let mut plan = Tap::<ControlPlan>::new(&node, p, &ipc::PLAN, Stream::Plan)?;
    let mut queue = Tap::<ControlQueue>::new(&node, p, &ipc::QUEUE, Stream::Queue)?;
    let mut actuation = Tap::<Actuation>::new(&node, p, &ipc::ACTUATION, Stream::Actuation)?;
    let mut truth = Tap::<GroundTruth>::new(&node, p, &ipc::TRUTH, Stream::Truth)?;
    eprintln!("fkd-record: recording {p}/* to {}", out.display());
    let end = duration.map(|d| start + s_to_ns(d));
    let mut last_flush = start;
    while !stop.load(Ordering::Relaxed) {
        let now = clock.now_ns();
        if end.is_some_and(|e| now >= e) {
            break;
        }
        sensor.drain(&mut w, |m| m.seq)?;
        telemetry.drain(&mut w, |m| m.seq)?;
        state.drain(&mut w, |m| m.seq)?;
        plan.drain(&mut w, |m| m.seq)?;
        queue.drain(&mut w, |m| m.seq)?;
        actuation.drain(&mut w, |m| m.seq)?;
        truth.drain(&mut w, |m| m.seq)?;
        if now - last_flush >= 100_000_000 {
            w.flush()?;
            last_flush = now;
        }
        clock.sleep_until(clock.now_ns() + 1_000_000);
    }
    w.flush()?;
    eprintln!(
        "fkd-record: stopped after {:.1} s, {:.1} MB in {}:",
        ns_to_s(clock.now_ns() - start),
        w.bytes() as f64 / 1e6,
        out.display()
    );
    for (name, c) in [
        ("sensor", sensor.count),
        ("telemetry", telemetry.count),
        ("state", state.count),
        ("plan", plan.count),
        ("queue", queue.count),
        ("actuation", actuation.count),
        ("truth", truth.count),
    ] {
        eprintln!("{}", summary_line(name, &c));
    }
    let missed: u64 =
        [sensor.count, telemetry.count, state.count, plan.count, queue.count, actuation.count, truth.count]
            .iter()
            .map(|c| c.missed)
            .sum();
    eprintln!("fkd-record: {missed} samples missed in total");
    Ok(())
}

fn note_cut(cut: Option<&fkd_common::record::Cut>) {
    if let Some(cut) = cut {
        eprintln!(
            "fkd-record: note: the file ends early at byte {} ({}); everything before it was exported",
            cut.offset, cut.reason
        );
    }
}

fn export(file: PathBuf, out: PathBuf) -> Result<(), Box<dyn std::error::Error>> {
    let s = fkd_tools::export::export(&file, &out)?;
    eprintln!("fkd-record: exported {} to {}:", file.display(), out.display());
    for (name, c) in &s.counts {
        eprintln!("{}", summary_line(name, c));
    }
    note_cut(s.cut.as_ref());
    Ok(())
}

fn export_mcap(file: &std::path::Path, out: &std::path::Path) -> Result<(), Box<dyn std::error::Error>> {
    let s = fkd_tools::mcap_export::export_mcap(file, out)?;
    eprintln!("fkd-record: exported {} to {}:", file.display(), out.display());
    for (name, c) in &s.records {
        eprintln!("{}", summary_line(name, c));
    }
    for (topic, n) in &s.messages {
        eprintln!("  {topic:<22} {n:>9} messages");
    }
    note_cut(s.cut.as_ref());
    Ok(())
}

fn info(file: PathBuf) -> Result<(), Box<dyn std::error::Error>> {
    let mut r = Reader::open(&file)?;
    let h = r.header().clone();
    let mut counts: std::collections::BTreeMap<&str, SeqCount> = Default::default();
    let (mut first, mut last) = (u64::MAX, 0u64);
    for rec in r.by_ref() {
        counts.entry(rec.stream().name()).or_default().observe(rec.seq());
        if let fkd_common::record::Record::Sensor(s) = &rec {
            first = first.min(s.t_meas_ns);
            last = last.max(s.t_meas_ns);
        }
    }
    println!("{}: format {}, written by {}, prefix {:?}", file.display(), h.format_version, h.writer, h.prefix);
    if last >= first && first != u64::MAX {
        println!("sensor time span: {:.1} s", ns_to_s(last - first));
    }
    for (name, c) in &counts {
        println!("{}", summary_line(name, c));
    }
    if let Some(cut) = r.cut() {
        println!("ends early at byte {}: {}", cut.offset, cut.reason);
    }
    Ok(())
}
