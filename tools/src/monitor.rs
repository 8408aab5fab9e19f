//! The latency monitor's pure core: per hop of the pipeline, rate and latency percentiles over a sliding
//! window, computed from the provenance every message carries (`t_pub_ns - src_t_ns` is one hop).
//!
//! Hops: `sensor` (measurement → published: the sensor latency epsilon), `estimator` (sensor published →
//! estimate published), `optimizer` (estimate → plan), `updater` (plan → queue), `executor` (queue published
//! → used by the executor's period), `serial_write` (period wake-up → frames written). Beside them: the
//! optimizer's solve time and iterations, the control queue's depth and staleness, the executor's period
//! jitter and watchdog state, telemetry and ground-truth rates, and the whole pipeline: each queue's first
//! serial write traced back by sequence number (actuation → queue → plan → estimate → sensor sample) to the
//! measurement it was computed from (`pipeline.end_to_end_ms`), and the same from the sample's publication
//! less the plan's solve time (`pipeline.overhead_ms`: what the processes and their hops add).

use std::collections::VecDeque;

use fkd_common::actuation_mode::{BRAKE, DRIVE, HOLD};
use fkd_common::*;
use serde::Serialize;

/// Samples `(arrival time, value)` over a sliding window.
#[derive(Debug, Clone)]
pub struct Window {
    span_ns: u64,
    samples: VecDeque<(u64, f64)>,
}

/// Rate and percentiles of one window.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Summary {
    pub count: usize,
    pub rate_hz: f64,
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

impl Window {
    pub fn new(span_ns: u64) -> Self {
        Self { span_ns, samples: VecDeque::new() }
    }

    pub fn push(&mut self, t_ns: u64, value: f64) {
        self.samples.push_back((t_ns, value));
    }

    fn trim(&mut self, now_ns: u64) {
        while let Some(&(t, _)) = self.samples.front() {
            if t + self.span_ns < now_ns {
                self.samples.pop_front();
            } else {
                break;
            }
        }
    }

    /// The summary at `now_ns`; `scratch` is reused for sorting.
    pub fn summary(&mut self, now_ns: u64, scratch: &mut Vec<f64>) -> Summary {
        self.trim(now_ns);
        let n = self.samples.len();
        if n == 0 {
            return Summary::default();
        }
        scratch.clear();
        scratch.extend(self.samples.iter().map(|s| s.1));
        scratch.sort_by(f64::total_cmp);
        let pct = |q: f64| scratch[((q * (n - 1) as f64).round() as usize).min(n - 1)];
        // Rate from the arrivals in the window: (n - 1) intervals over their span, or n over the window.
        let (first, last) = (self.samples[0].0, self.samples[n - 1].0);
        let rate_hz = if n >= 2 && last > first {
            (n - 1) as f64 / ((last - first) as f64 * 1e-9)
        } else {
            n as f64 / (self.span_ns as f64 * 1e-9)
        };
        Summary { count: n, rate_hz, p50: pct(0.5), p99: pct(0.99), max: scratch[n - 1] }
    }

    /// Seconds since the newest sample, if any.
    pub fn age_s(&self, now_ns: u64) -> Option<f64> {
        self.samples.back().map(|&(t, _)| now_ns.saturating_sub(t) as f64 * 1e-9)
    }
}

/// One hop's figures in a report (latencies in milliseconds).
#[derive(Debug, Clone, Serialize)]
pub struct HopReport {
    pub name: &'static str,
    pub rate_hz: f64,
    pub nominal_hz: Option<f64>,
    pub count: usize,
    pub latency_ms: Summary,
    /// Seconds since the last message on this hop (None: never seen).
    pub silent_s: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct OptimizerReport {
    pub solve_ms: Summary,
    pub iterations: Summary,
}

#[derive(Debug, Clone, Serialize)]
pub struct QueueReport {
    /// Slots of the newest queue still ahead of now.
    pub depth: i64,
    /// Seconds since the newest queue was published.
    pub staleness_s: f64,
}

/// The pipeline, per control queue at its first use by the executor [ms].
#[derive(Debug, Clone, Serialize)]
pub struct PipelineReport {
    /// Sensor measurement → the serial write of the first period that used a control computed from it.
    pub end_to_end_ms: Summary,
    /// Sensor sample published → that serial write, less the plan's solve time.
    pub overhead_ms: Summary,
}

/// The most recent messages of one stage by sequence number (for tracing provenance), bounded.
#[derive(Debug, Clone, Default)]
struct Trail {
    /// `(seq, src_seq, time a, time b)`.
    items: VecDeque<(u64, u64, u64, u64)>,
}

impl Trail {
    const LEN: usize = 512;

    fn push(&mut self, seq: u64, src_seq: u64, a: u64, b: u64) {
        if self.items.len() == Self::LEN {
            self.items.pop_front();
        }
        self.items.push_back((seq, src_seq, a, b));
    }

    fn get(&self, seq: u64) -> Option<(u64, u64, u64)> {
        self.items.iter().rev().find(|i| i.0 == seq).map(|i| (i.1, i.2, i.3))
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ExecutorReport {
    pub jitter_ms: Summary,
    /// `drive`, `hold` or `brake` for the newest period.
    pub watchdog: &'static str,
    pub brake_periods: usize,
    pub serial_ok: bool,
    /// The source of the control queues the executor follows (`autonomy`, `operator`, ...), and how many
    /// times it changed producer since it started (wrapping at 256).
    pub following: &'static str,
    pub handovers: u8,
}

/// Everything the monitor shows, once per report period.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub t_ns: u64,
    pub window_s: f64,
    pub hops: Vec<HopReport>,
    pub telemetry_hz: f64,
    pub truth_hz: f64,
    pub optimizer: Option<OptimizerReport>,
    pub queue: Option<QueueReport>,
    pub executor: Option<ExecutorReport>,
    pub pipeline: Option<PipelineReport>,
    /// Each process's CPU share over the last report period (filled by the caller, which knows the pids).
    pub cpu: Vec<crate::taps::ProcessCpu>,
    /// The publishers on `queue` and on `plan` (filled by the caller): more than one is a second program
    /// sending controls, which the executor / updater ignore while the one they follow lives.
    pub queue_publishers: Vec<String>,
    pub plan_publishers: Vec<String>,
    pub nodes_alive: Vec<String>,
    pub nodes_dead: Vec<String>,
}

/// The monitor's state.
pub struct MonitorCore {
    window_ns: u64,
    nominal: Nominal,
    sensor: Window,
    estimator: Window,
    optimizer: Window,
    updater: Window,
    executor: Window,
    serial_write: Window,
    solve_ms: Window,
    iterations: Window,
    jitter_ms: Window,
    brake: Window,
    telemetry: Window,
    truth: Window,
    last_queue: Option<ControlQueue>,
    last_act: Option<Actuation>,
    /// Provenance trails: sensor `(seq, -, t_meas, t_pub)`, estimate `(seq, sensor seq, -, -)`, plan
    /// `(seq, estimate seq, solve_ns, -)`, queue `(seq, plan seq, -, -)`.
    trails: [Trail; 4],
    /// The queue whose first use was traced last.
    traced_queue: Option<u64>,
    end_to_end_ms: Window,
    overhead_ms: Window,
    scratch: Vec<f64>,
}

/// Nominal rates, to compare against.
#[derive(Debug, Clone, Copy)]
pub struct Nominal {
    pub sensor_hz: f64,
    pub executor_hz: f64,
}

impl Nominal {
    /// The configured sensor rate (`[sim] sensor_hz`) and executor rate (`[executor] rate_hz`).
    pub fn from_config(cfg: &fkd_common::config::ConfigFile) -> Result<Self, fkd_common::config::ConfigError> {
        let sim: toml::Table = cfg.section("sim")?;
        let ex: toml::Table = cfg.section("executor")?;
        Ok(Nominal {
            sensor_hz: sim.get("sensor_hz").and_then(|v| v.as_float()).unwrap_or(200.0),
            executor_hz: ex.get("rate_hz").and_then(|v| v.as_float()).unwrap_or(20.0),
        })
    }
}

const MS: f64 = 1e-6;

fn lat_ms(later: u64, earlier: u64) -> f64 {
    (later as i64 - earlier as i64) as f64 * MS
}

impl MonitorCore {
    pub fn new(window_s: f64, nominal: Nominal) -> Self {
        let w = fkd_common::clock::s_to_ns(window_s).max(1);
        let win = || Window::new(w);
        Self {
            window_ns: w,
            nominal,
            sensor: win(),
            estimator: win(),
            optimizer: win(),
            updater: win(),
            executor: win(),
            serial_write: win(),
            solve_ms: win(),
            iterations: win(),
            jitter_ms: win(),
            brake: win(),
            telemetry: win(),
            truth: win(),
            last_queue: None,
            last_act: None,
            trails: Default::default(),
            traced_queue: None,
            end_to_end_ms: win(),
            overhead_ms: win(),
            scratch: Vec::new(),
        }
    }

    pub fn on_sensor(&mut self, m: &SensorSample, now: u64) {
        self.sensor.push(now, lat_ms(m.t_pub_ns, m.t_meas_ns));
        self.trails[0].push(m.seq, 0, m.t_meas_ns, m.t_pub_ns);
    }
    pub fn on_state(&mut self, m: &StateEstimate, now: u64) {
        if m.flags & estimate_flags::VALID != 0 {
            self.estimator.push(now, lat_ms(m.t_pub_ns, m.src_t_ns));
        }
        self.trails[1].push(m.seq, m.src_seq, 0, 0);
    }
    pub fn on_plan(&mut self, m: &ControlPlan, now: u64) {
        self.optimizer.push(now, lat_ms(m.t_pub_ns, m.src_t_ns));
        self.solve_ms.push(now, m.solve_ns as f64 * MS);
        self.iterations.push(now, m.iterations as f64);
        self.trails[2].push(m.seq, m.src_seq, m.solve_ns, 0);
    }
    pub fn on_queue(&mut self, m: &ControlQueue, now: u64) {
        // A queue made from a plan has a plan as source; teleop's have none (src_t_ns = 0).
        if m.src_t_ns != 0 {
            self.updater.push(now, lat_ms(m.t_pub_ns, m.src_t_ns));
            self.trails[3].push(m.seq, m.src_seq, 0, 0);
        }
        self.last_queue = Some(*m);
    }
    pub fn on_actuation(&mut self, m: &Actuation, now: u64) {
        if m.mode != BRAKE && m.src_t_ns != 0 {
            self.executor.push(now, lat_ms(m.t_wake_ns, m.src_t_ns));
            if self.traced_queue != Some(m.src_seq) {
                self.traced_queue = Some(m.src_seq);
                if let Some((meas, publ, solve)) = self.trace(m.src_seq) {
                    self.end_to_end_ms.push(now, lat_ms(m.t_ns, meas));
                    self.overhead_ms.push(now, lat_ms(m.t_ns, publ) - solve as f64 * MS);
                }
            }
        }
        self.serial_write.push(now, lat_ms(m.t_ns, m.t_wake_ns));
        self.jitter_ms.push(now, lat_ms(m.t_wake_ns, m.t_deadline_ns));
        self.brake.push(now, if m.mode == BRAKE { 1.0 } else { 0.0 });
        self.last_act = Some(*m);
    }
    pub fn on_telemetry(&mut self, _m: &VescTelemetry, now: u64) {
        self.telemetry.push(now, 0.0);
    }
    pub fn on_truth(&mut self, _m: &GroundTruth, now: u64) {
        self.truth.push(now, 0.0);
    }

    /// A queue's provenance: (sensor measurement time, sensor publication time, the plan's solve time).
    fn trace(&self, queue_seq: u64) -> Option<(u64, u64, u64)> {
        let (plan, _, _) = self.trails[3].get(queue_seq)?;
        let (estimate, solve, _) = self.trails[2].get(plan)?;
        let (sensor, _, _) = self.trails[1].get(estimate)?;
        let (_, meas, publ) = self.trails[0].get(sensor)?;
        Some((meas, publ, solve))
    }

    /// Takes any message of the system (what [`crate::taps::Taps::drain`] hands out).
    pub fn on_record(&mut self, rec: &fkd_common::record::Record, now: u64) {
        use fkd_common::record::Record;
        match rec {
            Record::Sensor(m) => self.on_sensor(m, now),
            Record::Telemetry(m) => self.on_telemetry(m, now),
            Record::State(m) => self.on_state(m, now),
            Record::Plan(m) => self.on_plan(m, now),
            Record::Queue(m) => self.on_queue(m, now),
            Record::Actuation(m) => self.on_actuation(m, now),
            Record::Truth(m) => self.on_truth(m, now),
        }
    }

    /// The report at `now`, with the node lists supplied by the caller.
    pub fn report(&mut self, now: u64, nodes_alive: Vec<String>, nodes_dead: Vec<String>) -> Report {
        let mut scratch = std::mem::take(&mut self.scratch);
        let nominal = self.nominal;
        let mut hop = |name: &'static str, w: &mut Window, nominal_hz: Option<f64>| {
            let s = w.summary(now, &mut scratch);
            HopReport { name, rate_hz: s.rate_hz, nominal_hz, count: s.count, latency_ms: s, silent_s: w.age_s(now) }
        };
        let hops = vec![
            hop("sensor", &mut self.sensor, Some(nominal.sensor_hz)),
            hop("estimator", &mut self.estimator, Some(nominal.sensor_hz)),
            hop("optimizer", &mut self.optimizer, None),
            hop("updater", &mut self.updater, None),
            hop("executor", &mut self.executor, Some(nominal.executor_hz)),
            hop("serial_write", &mut self.serial_write, Some(nominal.executor_hz)),
        ];
        let telemetry_hz = self.telemetry.summary(now, &mut scratch).rate_hz;
        let truth_hz = self.truth.summary(now, &mut scratch).rate_hz;
        let solve = self.solve_ms.summary(now, &mut scratch);
        let optimizer = (solve.count > 0)
            .then(|| OptimizerReport { solve_ms: solve, iterations: self.iterations.summary(now, &mut scratch) });
        let queue = self.last_queue.map(|q| QueueReport {
            depth: if q.dt_ns == 0 { 0 } else { (q.t_end_ns() as i64 - now as i64).div_euclid(q.dt_ns as i64).max(0) },
            staleness_s: now.saturating_sub(q.t_pub_ns) as f64 * 1e-9,
        });
        let jitter = self.jitter_ms.summary(now, &mut scratch);
        self.brake.trim(now);
        let brake_periods = self.brake.samples.iter().filter(|s| s.1 > 0.5).count();
        let executor = self.last_act.map(|a| ExecutorReport {
            jitter_ms: jitter,
            watchdog: match a.mode {
                DRIVE => "drive",
                HOLD => "hold",
                _ => "brake",
            },
            brake_periods,
            serial_ok: a.serial_ok == 1,
            following: fkd_common::queue_source::name(a.source as u32),
            handovers: a.handovers,
        });
        let e2e = self.end_to_end_ms.summary(now, &mut scratch);
        let pipeline = (e2e.count > 0)
            .then(|| PipelineReport { end_to_end_ms: e2e, overhead_ms: self.overhead_ms.summary(now, &mut scratch) });
        self.scratch = scratch;
        Report {
            t_ns: now,
            window_s: self.window_ns as f64 * 1e-9,
            hops,
            telemetry_hz,
            truth_hz,
            optimizer,
            queue,
            executor,
            pipeline,
            cpu: Vec::new(),
            queue_publishers: Vec::new(),
            plan_publishers: Vec::new(),
            nodes_alive,
            nodes_dead,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MSN: u64 = 1_000_000;

    #[test]
    fn window_rate_and_percentiles() {
        let mut w = Window::new(1_000 * MSN);
        for i in 0..200u64 {
            w.push(i * 5 * MSN, i as f64);
        }
        let mut s = Vec::new();
        let r = w.summary(995 * MSN, &mut s);
        assert_eq!(r.count, 200);
        assert!((r.rate_hz - 200.0).abs() < 1e-6);
        assert_eq!((r.p50, r.max), (100.0, 199.0));
        assert_eq!(r.p99, 197.0);
        // Old samples leave the window.
        let r = w.summary(1_500 * MSN, &mut s);
        assert_eq!(r.count, 100);
        assert_eq!(w.age_s(1_500 * MSN), Some(0.505));
    }

    #[test]
    fn the_pipeline_is_traced_from_each_queues_first_use_to_its_sensor_sample() {
        let mut m = MonitorCore::new(5.0, Nominal { sensor_hz: 200.0, executor_hz: 20.0 });
        // Sample 7 measured at 1000 ms, published at 1030; estimate 3 from it; plan 5 (solve 4 ms) from the
        // estimate; queue 9 from the plan; the executor's period at 1052 writes its first control.
        m.on_sensor(&SensorSample { seq: 7, t_meas_ns: 1_000 * MSN, t_pub_ns: 1_030 * MSN, ..Default::default() }, 0);
        let e = StateEstimate { seq: 3, src_seq: 7, flags: estimate_flags::VALID, ..Default::default() };
        m.on_state(&e, 0);
        m.on_plan(&ControlPlan { seq: 5, src_seq: 3, solve_ns: 4 * MSN, ..Default::default() }, 0);
        m.on_queue(&ControlQueue { seq: 9, src_seq: 5, src_t_ns: 1, t_pub_ns: 1_040 * MSN, ..Default::default() }, 0);
        let a = Actuation { mode: DRIVE, src_seq: 9, src_t_ns: 1_040 * MSN, t_ns: 1_052 * MSN, ..Default::default() };
        m.on_actuation(&a, 1_052 * MSN);
        // The same queue's later periods are not first uses; a queue with no known plan is not traced.
        m.on_actuation(&Actuation { t_ns: 1_102 * MSN, ..a }, 1_102 * MSN);
        m.on_actuation(&Actuation { src_seq: 10, t_ns: 1_152 * MSN, ..a }, 1_152 * MSN);
        let p = m.report(1_200 * MSN, vec![], vec![]).pipeline.expect("a traced queue");
        assert_eq!(p.end_to_end_ms.count, 1);
        assert_eq!(p.end_to_end_ms.p50, 52.0);
        assert_eq!(p.overhead_ms.p50, 18.0); // 1052 − 1030 − 4
        assert!(MonitorCore::new(5.0, Nominal { sensor_hz: 200.0, executor_hz: 20.0 })
            .report(0, vec![], vec![])
            .pipeline
            .is_none());
    }

    #[test]
    fn hops_come_from_provenance() {
        let mut m = MonitorCore::new(5.0, Nominal { sensor_hz: 200.0, executor_hz: 20.0 });
        let s = SensorSample { seq: 0, t_meas_ns: 1_000 * MSN, t_pub_ns: 1_030 * MSN, ..Default::default() };
        m.on_sensor(&s, 1_030 * MSN);
        let e = StateEstimate {
            t_pub_ns: 1_031 * MSN,
            src_t_ns: 1_030 * MSN,
            flags: estimate_flags::VALID,
            ..Default::default()
        };
        m.on_state(&e, 1_031 * MSN);
        let q = ControlQueue {
            t_pub_ns: 1_040 * MSN,
            t_start_ns: 1_000 * MSN,
            dt_ns: 50 * MSN,
            len: 10,
            ..Default::default()
        };
        m.on_queue(&q, 1_040 * MSN);
        let a = Actuation {
            mode: DRIVE,
            src_t_ns: 1_040 * MSN,
            t_deadline_ns: 1_050 * MSN,
            t_wake_ns: 1_051 * MSN,
            t_ns: 1_052 * MSN,
            serial_ok: 1,
            ..Default::default()
        };
        m.on_actuation(&a, 1_052 * MSN);
        let r = m.report(1_100 * MSN, vec![], vec![]);
        let get = |n: &str| r.hops.iter().find(|h| h.name == n).unwrap().latency_ms.p50;
        assert_eq!(get("sensor"), 30.0);
        assert_eq!(get("estimator"), 1.0);
        assert_eq!(get("executor"), 11.0);
        assert_eq!(get("serial_write"), 1.0);
        assert_eq!(r.executor.as_ref().unwrap().jitter_ms.p50, 1.0);
        assert_eq!(r.executor.as_ref().unwrap().watchdog, "drive");
        let q = r.queue.unwrap();
        assert_eq!(q.depth, 8); // slots end at 1_500 ms, 400 ms ahead of 1_100 ms
        assert!((q.staleness_s - 0.06).abs() < 1e-9);
        assert!(r.optimizer.is_none());
        let json = serde_json::to_string(&m.report(1_100 * MSN, vec!["fkd-sim@x".into()], vec![])).unwrap();
        assert!(json.contains("\"sensor\"") && json.contains("fkd-sim@x"));
    }
}
