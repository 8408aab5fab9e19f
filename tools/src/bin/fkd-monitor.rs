//! `fkd-monitor`: subscribes to every service (never slowing a publisher: subscribers overflow safely) and
//! shows per hop the rate and latency p50 / p99 / max over a sliding window, the optimizer's solve time and
//! iterations, control-queue depth and staleness, executor jitter and watchdog state, dead nodes, the
//! end-to-end pipeline latency (measurement → serial write) and each process's CPU share.

use std::io::Write;
use std::sync::atomic::Ordering;
use std::time::Duration;

use clap::Parser;
use fkd_common::cli::{shutdown_flag, SystemArgs};
use fkd_common::clock::{s_to_ns, Clock, MonotonicClock};
use fkd_common::ipc;
use fkd_tools::monitor::{MonitorCore, Nominal, Report};
use fkd_tools::taps::{node_pids, nodes, CpuShares, Taps};

#[derive(Parser, Debug)]
#[command(
    name = "fkd-monitor",
    version,
    about = "Shared-memory latency monitor: per-hop rate and latency, solve times, queue depth, executor jitter, dead nodes",
    long_about = "Subscribes to every <prefix>/* service without disturbing it and shows, per hop (sensor -> \
estimator -> optimizer -> updater -> executor -> serial write), the rate and the latency p50 / p99 / max over a \
sliding window, computed from the provenance each message carries. Also the optimizer's solve time and \
iterations, control-queue depth and staleness, executor period jitter and watchdog state, and the system's \
nodes that died. A terminal UI (q or Ctrl-C quits), or --json: one JSON object per line every --period seconds."
)]
struct Args {
    /// Print one JSON object per report period on stdout instead of the terminal UI.
    #[arg(long)]
    json: bool,
    /// Sliding window [s].
    #[arg(long, default_value_t = 5.0)]
    window: f64,
    /// Report period [s].
    #[arg(long, default_value_t = 1.0)]
    period: f64,
    /// Stop after this many seconds.
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
    #[command(flatten)]
    sys: SystemArgs,
}

fn main() {
    if let Err(e) = run(Args::parse()) {
        let _ = crossterm::terminal::disable_raw_mode();
        eprintln!("fkd-monitor: error: {e}");
        std::process::exit(1);
    }
}

fn run(args: Args) -> Result<(), Box<dyn std::error::Error>> {
    let (cfg, prefix) = args.sys.load()?;
    let nominal = Nominal::from_config(&cfg)?;
    if !(args.window > 0.0 && args.period > 0.0) {
        return Err("--window and --period must be > 0".into());
    }
    let stop = shutdown_flag()?;
    let p = prefix.as_str();
    let node = ipc::node("fkd-monitor", p)?;
    let taps = Taps::open(&node, p)?;
    let mut core = MonitorCore::new(args.window, nominal);
    let clock = MonotonicClock;
    let start = clock.now_ns();
    let end = args.duration.map(|d| start + s_to_ns(d));
    let period = s_to_ns(args.period);
    let mut next_report = start + period;
    let mut cpu = CpuShares::default();
    let mut tui = if args.json { None } else { Some(tui::Tui::new()?) };
    let stdout = std::io::stdout();
    while !stop.load(Ordering::Relaxed) {
        let now = clock.now_ns();
        if end.is_some_and(|e| now >= e) {
            break;
        }
        taps.drain(|rec| core.on_record(&rec, now))?;
        if now >= next_report {
            next_report += period;
            let (alive, dead) = nodes(p, "fkd-monitor");
            let mut report = core.report(now, alive, dead);
            report.cpu = cpu.sample(&node_pids(p, "fkd-monitor"), now);
            (report.queue_publishers, report.plan_publishers) = taps.producers();
            match tui.as_mut() {
                None => {
                    let mut out = stdout.lock();
                    writeln!(out, "{}", serde_json::to_string(&report)?)?;
                    out.flush()?;
                }
                Some(t) => t.draw(&report, p)?,
            }
        }
        if let Some(t) = tui.as_mut() {
            if t.quit_requested(Duration::from_millis(0))? {
                break;
            }
        }
        clock.sleep_until(clock.now_ns() + 500_000);
    }
    drop(tui);
    Ok(())
}

mod tui {
    use super::Report;
    use crossterm::event::{self, Event, KeyCode, KeyModifiers};
    use ratatui::layout::{Constraint, Layout};
    use ratatui::style::{Color, Style};
    use ratatui::widgets::{Block, Borders, Paragraph, Row, Table};
    use std::time::Duration;

    pub struct Tui {
        term: ratatui::DefaultTerminal,
    }

    impl Tui {
        pub fn new() -> std::io::Result<Self> {
            Ok(Self { term: ratatui::try_init()? })
        }

        pub fn quit_requested(&mut self, wait: Duration) -> std::io::Result<bool> {
            while event::poll(wait)? {
                if let Event::Key(k) = event::read()? {
                    if k.code == KeyCode::Char('q')
                        || (k.code == KeyCode::Char('c') && k.modifiers.contains(KeyModifiers::CONTROL))
                    {
                        return Ok(true);
                    }
                }
            }
            Ok(false)
        }

        pub fn draw(&mut self, r: &Report, prefix: &str) -> std::io::Result<()> {
            let f1 = |x: f64| format!("{x:.1}");
            let f2 = |x: f64| format!("{x:.2}");
            let rows: Vec<Row> = r
                .hops
                .iter()
                .map(|h| {
                    let silent = h.silent_s.map(|s| s > 1.0).unwrap_or(true);
                    let off_rate = h.nominal_hz.map(|n| (h.rate_hz - n).abs() > 0.05 * n).unwrap_or(false);
                    let style = if silent {
                        Style::default().fg(Color::DarkGray)
                    } else if off_rate {
                        Style::default().fg(Color::Yellow)
                    } else {
                        Style::default()
                    };
                    Row::new(vec![
                        h.name.to_string(),
                        f1(h.rate_hz),
                        h.nominal_hz.map(f1).unwrap_or_else(|| "-".into()),
                        f2(h.latency_ms.p50),
                        f2(h.latency_ms.p99),
                        f2(h.latency_ms.max),
                        h.silent_s.map(|s| format!("{s:.1} s")).unwrap_or_else(|| "never".into()),
                    ])
                    .style(style)
                })
                .collect();
            let mut lines = Vec::new();
            if let Some(o) = &r.optimizer {
                lines.push(format!(
                    "optimizer: solve p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms; iterations p50 {:.0}, max {:.0}",
                    o.solve_ms.p50, o.solve_ms.p99, o.solve_ms.max, o.iterations.p50, o.iterations.max
                ));
            }
            if let Some(q) = &r.queue {
                lines.push(format!("control queue: {} slots ahead, published {:.2} s ago", q.depth, q.staleness_s));
            }
            if let Some(e) = &r.executor {
                lines.push(format!(
                    "executor: {} ({}, {} hand-overs) | jitter p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms | {} braking periods in window | serial {}",
                    e.watchdog,
                    e.following,
                    e.handovers,
                    e.jitter_ms.p50,
                    e.jitter_ms.p99,
                    e.jitter_ms.max,
                    e.brake_periods,
                    if e.serial_ok { "ok" } else { "DOWN" }
                ));
            }
            for (topic, pubs) in [("queue", &r.queue_publishers), ("plan", &r.plan_publishers)] {
                if pubs.len() > 1 {
                    lines.push(format!(
                        "WARNING: {} publishers on {topic} (one is followed, the others ignored): {}",
                        pubs.len(),
                        pubs.join(", ")
                    ));
                }
            }
            if let Some(p) = &r.pipeline {
                lines.push(format!(
                    "pipeline (measurement -> serial write): p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms | \
                     less the solve, from publication: p50 {:.2} ms, p99 {:.2} ms",
                    p.end_to_end_ms.p50, p.end_to_end_ms.p99, p.end_to_end_ms.max, p.overhead_ms.p50, p.overhead_ms.p99
                ));
            }
            if !r.cpu.is_empty() {
                let c: Vec<String> = r.cpu.iter().map(|c| format!("{} {:.1} %", c.name, c.percent)).collect();
                lines.push(format!("CPU (of one core): {}", c.join(", ")));
            }
            lines.push(format!("telemetry {:.1} Hz, ground truth {:.1} Hz", r.telemetry_hz, r.truth_hz));
            lines.push(format!("nodes alive: {}", r.nodes_alive.join(", ")));
            if !r.nodes_dead.is_empty() {
                lines.push(format!("NODES DEAD: {}", r.nodes_dead.join(", ")));
            }
            let title = format!(" fkd-monitor: {prefix}/*, window {:.0} s (q quits) ", r.window_s);
            self.term.draw(|f| {
                let [top, bottom] = Layout::vertical([Constraint::Length(10), Constraint::Min(4)]).areas(f.area());
                let table = Table::new(
                    rows,
                    [
                        Constraint::Length(13),
                        Constraint::Length(9),
                        Constraint::Length(9),
                        Constraint::Length(10),
                        Constraint::Length(10),
                        Constraint::Length(10),
                        Constraint::Length(10),
                    ],
                )
                .header(
                    Row::new(vec!["hop", "rate Hz", "nominal", "p50 ms", "p99 ms", "max ms", "last"])
                        .style(Style::default().fg(Color::Cyan)),
                )
                .block(Block::default().borders(Borders::ALL).title(title));
                f.render_widget(table, top);
                f.render_widget(Paragraph::new(lines.join("\n")).block(Block::default().borders(Borders::ALL)), bottom);
            })?;
            Ok(())
        }
    }

    impl Drop for Tui {
        fn drop(&mut self) {
            ratatui::restore();
        }
    }
}
