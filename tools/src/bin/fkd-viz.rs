//! `fkd-viz`: the live view. Subscribes to every service of the system (as an observer: it never slows a
//! publisher) and serves it to Foxglove over its WebSocket protocol (subprotocol `foxglove.sdk.v1`): the car's
//! pose and trail, the path or goal, the plan's predicted states and controls, the executor's state, speed
//! and steering, the per-hop latencies, and the ground truth when the simulator runs. docs/foxglove.md.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use clap::Parser;
use fkd_common::cli::{exit_on_error, shutdown_flag, SystemArgs};
use fkd_common::clock::{Clock, MonotonicClock};
use fkd_common::ipc;
use fkd_common::record::Stream;
use fkd_optimizer::controller::{load_path, resolve_file, TaskConfig};
use fkd_tools::mcap_export::{self, Msg};
use fkd_tools::monitor::Nominal;
use fkd_tools::taps::{nodes, Taps};
use fkd_tools::viz::{Target, VizConfig, VizCore};
use foxglove::{ChannelBuilder, PartialMetadata, RawChannel, Schema, WebSocketServer};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-viz",
    version,
    about = "Live view for Foxglove: serves the car, path, plan, executor state and latencies over WebSocket",
    long_about = "Subscribes to every <prefix>/* service without disturbing it and serves the system to the \
Foxglove app over its WebSocket protocol (default ws://127.0.0.1:8765, [viz]): the car's pose, trail and \
ground truth, the path or goal of [task], the plan's predicted states and controls, the executor's state \
(drive / hold / brake), speed and steering, and the latency monitor's report. Open Foxglove, 'Open connection', \
Foxglove WebSocket, and load docs/foxglove/optim-fkd.layout.json. Killing it changes nothing for the car."
)]
struct Args {
    /// Address to listen on (overrides [viz] host; 0.0.0.0 for every interface).
    #[arg(long)]
    host: Option<String>,
    /// Port to listen on (overrides [viz] port; 0 picks a free one, printed at start).
    #[arg(long)]
    port: Option<u16>,
    /// Show this path CSV instead of [task] path.
    #[arg(long, value_name = "CSV")]
    path: Option<String>,
    /// Stop after this many seconds.
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
    #[command(flatten)]
    sys: SystemArgs,
}

fn main() {
    exit_on_error("fkd-viz", run(Args::parse()));
}

/// The path or goal of the task (`--path` wins over `[task]`).
fn target(cfg: &fkd_common::config::ConfigFile, path: Option<&str>) -> Result<Target, Box<dyn std::error::Error>> {
    let task: TaskConfig = cfg.section("task")?;
    let file = match (path, task.kind.as_str()) {
        (Some(p), _) => p.to_string(),
        (None, "follow") => task.path.clone(),
        (None, "reach") => return Ok(Target::Goal { x: task.goal[0], y: task.goal[1], theta: task.goal[2] }),
        (None, other) => return Err(format!("[task] kind = {other:?}: expected \"follow\" or \"reach\"").into()),
    };
    let p = load_path(&resolve_file(&file))?;
    Ok(Target::Path { points: p.points(), closed: p.closed })
}

fn run(args: Args) -> Result<(), Box<dyn std::error::Error>> {
    let (cfg, prefix) = args.sys.load()?;
    let mut vcfg = VizConfig::from_config(&cfg)?;
    if let Some(h) = args.host {
        vcfg.host = h;
    }
    if let Some(p) = args.port {
        vcfg.port = p;
    }
    if let Some(d) = args.duration {
        if !(d.is_finite() && d > 0.0) {
            return Err(format!("--duration {d}: expected seconds > 0").into());
        }
    }
    let target = target(&cfg, args.path.as_deref())?;
    let nominal = Nominal::from_config(&cfg)?;
    let stop = shutdown_flag()?;

    let mut channels: HashMap<&'static str, Arc<RawChannel>> = HashMap::new();
    for c in VizCore::channels() {
        let ch = ChannelBuilder::new(c.topic)
            .message_encoding("json")
            .schema(Schema::new(c.schema, "jsonschema", c.schema_json))
            .build_raw()
            .map_err(|e| format!("channel {}: {e}", c.topic))?;
        channels.insert(c.topic, ch);
    }
    let server = WebSocketServer::new()
        .name(format!("fkd-viz {prefix}"))
        .bind(vcfg.host.clone(), vcfg.port)
        .start_blocking()
        .map_err(|e| {
            format!(
                "cannot serve on {}:{}: {e} (another fkd-viz on that port? set [viz] port or --port)",
                vcfg.host, vcfg.port
            )
        })?;
    // The tests and the supervisor's log read this line (the port when --port 0 picked one).
    eprintln!(
        "fkd-viz: serving {prefix}/* on ws://{}:{} (Foxglove WebSocket, foxglove.sdk.v1)",
        vcfg.host,
        server.port()
    );

    let p = prefix.as_str();
    let node = ipc::node("fkd-viz", p)?;
    let taps = Taps::open(&node, p)?;
    let clock = MonotonicClock;
    let start = clock.now_ns();
    let end = args.duration.map(|d| start + fkd_common::clock::s_to_ns(d));
    let mut core = VizCore::new(vcfg, nominal, target, start);
    // Which channels each stream's records go to, to skip the JSON when no client listens to any of them.
    let stream_topics: Vec<(Stream, Vec<&'static str>)> =
        Stream::ALL.iter().map(|&s| (s, mcap_export::channels(s).into_iter().map(|c| c.topic).collect())).collect();
    let log = |m: &Msg, t: u64| {
        let ch = &channels[m.topic];
        if ch.has_sinks() {
            let body = serde_json::to_vec(&m.body).expect("a JSON value serializes");
            ch.log_with_meta(&body, PartialMetadata { log_time: Some(t) });
        }
    };
    while !stop.load(Ordering::Relaxed) {
        let now = clock.now_ns();
        if end.is_some_and(|e| now >= e) {
            break;
        }
        taps.drain(|rec| {
            if !core.observe(&rec, now) {
                return;
            }
            let stream = rec.stream();
            let listened = stream_topics
                .iter()
                .find(|(s, _)| *s == stream)
                .is_some_and(|(_, topics)| topics.iter().any(|t| channels[t].has_sinks()));
            if listened {
                let t = mcap_export::log_time(&rec);
                for m in mcap_export::messages(&rec) {
                    log(&m, t);
                }
            }
        })?;
        for m in core.tick(now, || nodes(p, "fkd-viz")) {
            log(&m, now);
        }
        clock.sleep_until(clock.now_ns() + 2_000_000);
    }
    drop(server.stop());
    Ok(())
}
