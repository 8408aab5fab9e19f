//! `fkd-viz`'s pure core: what the live view sends to Foxglove, from the messages of the system.
//!
//! Every stream goes out on the same JSON channels as an MCAP export ([`crate::mcap_export::messages`]:
//! `/fkd/<stream>` with all fields, the Foxglove poses, `/tf`, the plan's predicted poses), thinned to
//! `[viz] max_rate_hz` per stream (the plan and the queue are never thinned). Beside them, in Foxglove's
//! well-known schemas and a few of our own:
//!
//! | topic | schema | what |
//! |---|---|---|
//! | `/fkd/path` | `foxglove.SceneUpdate` | the task's path (a line loop) or goal (an arrow), every second |
//! | `/fkd/scene` | `foxglove.SceneUpdate` | the car (estimate: blue box; ground truth: green box), its trail, the plan's predicted path, a text with the executor's state, speed and steering; `[viz] scene_hz` |
//! | `/fkd/status` | `fkd.VizStatus` | the executor's state (drive / hold / brake), speed, steering, the newest plan's status and age; `[viz] scene_hz` |
//! | `/fkd/monitor` | `fkd.MonitorReport` | the latency monitor's report (per-hop rate and latency, solve time, queue, executor jitter, nodes), every second |
//!
//! Times are `CLOCK_MONOTONIC` nanoseconds, as in the recordings and their MCAP exports (log time and the
//! messages' `timestamp` alike, so Foxglove's transforms and its timeline agree).

use std::collections::VecDeque;

use fkd_common::actuation_mode::{BRAKE, DRIVE, HOLD};
use fkd_common::clock::s_to_ns;
use fkd_common::config::{ConfigError, ConfigFile};
use fkd_common::record::{Record, Stream};
use fkd_common::*;
use serde::Deserialize;
use serde_json::{json, Value};

use crate::mcap_export::{self, json_schema, pose, time, ChannelSpec, Msg, WORLD_FRAME};
use crate::monitor::{MonitorCore, Nominal, Report};

/// `[viz]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VizConfig {
    pub host: String,
    pub port: u16,
    pub max_rate_hz: f64,
    pub scene_hz: f64,
    pub trail_s: f64,
}

impl VizConfig {
    pub fn from_config(cfg: &ConfigFile) -> Result<Self, ConfigError> {
        let c: VizConfig = cfg.section("viz")?;
        for (key, v) in [("max_rate_hz", c.max_rate_hz), ("scene_hz", c.scene_hz), ("trail_s", c.trail_s)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(cfg.invalid(&format!("viz.{key}"), format!("{v}: expected a number > 0")));
            }
        }
        if c.host.is_empty() {
            return Err(cfg.invalid("viz.host", "empty: expected an address such as \"127.0.0.1\""));
        }
        Ok(c)
    }
}

/// What the task shows: the path being followed, or the goal being reached.
#[derive(Debug, Clone, PartialEq)]
pub enum Target {
    Path { points: Vec<(f64, f64)>, closed: bool },
    Goal { x: f64, y: f64, theta: f64 },
    None,
}

/// The topics of the view's own channels.
pub const PATH_TOPIC: &str = "/fkd/path";
pub const SCENE_TOPIC: &str = "/fkd/scene";
pub const STATUS_TOPIC: &str = "/fkd/status";
pub const MONITOR_TOPIC: &str = "/fkd/monitor";

/// The largest number of points of the path sent (longer paths are thinned evenly).
const MAX_PATH_POINTS: usize = 2000;
/// The trail keeps a point each time the car has moved this far [m].
const TRAIL_STEP_M: f64 = 0.02;
/// The path and the monitor's report go out this often [ns].
const SLOW_PERIOD_NS: u64 = 1_000_000_000;

/// The live view's state.
pub struct VizCore {
    cfg: VizConfig,
    target: Target,
    monitor: MonitorCore,
    trail: VecDeque<(u64, f64, f64)>,
    state: Option<StateEstimate>,
    truth: Option<GroundTruth>,
    act: Option<Actuation>,
    plan: Option<Box<ControlPlan>>,
    last_sent: [u64; Stream::ALL.len()],
    next_scene_ns: u64,
    next_slow_ns: u64,
}

fn rgba(r: f64, g: f64, b: f64, a: f64) -> Value {
    json!({ "r": r, "g": g, "b": b, "a": a })
}

fn point(x: f64, y: f64, z: f64) -> Value {
    json!({ "x": x, "y": y, "z": z })
}

fn identity() -> Value {
    json!({ "position": point(0.0, 0.0, 0.0), "orientation": { "x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0 } })
}

/// A foxglove.SceneEntity in the world frame with every primitive list empty (the app reads them all).
fn entity(t_ns: u64, id: &str) -> Value {
    json!({
        "timestamp": time(t_ns), "frame_id": WORLD_FRAME, "id": id,
        "lifetime": { "sec": 0, "nsec": 0 }, "frame_locked": false, "metadata": [],
        "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [], "triangles": [], "texts": [],
        "models": [],
    })
}

/// A line through `pts` (foxglove.LinePrimitive; type 0 = strip, 1 = loop).
fn line(pts: impl Iterator<Item = (f64, f64)>, closed: bool, thickness: f64, color: Value) -> Value {
    json!({
        "type": if closed { 1 } else { 0 }, "pose": identity(), "thickness": thickness, "scale_invariant": false,
        "points": pts.map(|(x, y)| point(x, y, 0.0)).collect::<Vec<_>>(), "color": color, "colors": [],
        "indices": [],
    })
}

/// The car as a box at `s` (foxglove.CubePrimitive).
fn car_box(s: &State, color: Value) -> Value {
    let mut p = pose(s);
    p["position"]["z"] = json!(0.06);
    json!({ "pose": p, "size": point(0.50, 0.28, 0.12), "color": color })
}

fn scene_update(entities: Vec<Value>) -> Value {
    json!({ "deletions": [], "entities": entities })
}

/// `drive`, `hold`, `brake`, or `none` before the executor's first period.
pub fn mode_name(act: Option<&Actuation>) -> &'static str {
    match act.map(|a| a.mode) {
        None => "none",
        Some(DRIVE) => "drive",
        Some(HOLD) => "hold",
        Some(BRAKE) => "brake",
        Some(_) => "unknown",
    }
}

impl VizCore {
    pub fn new(cfg: VizConfig, nominal: Nominal, target: Target, now_ns: u64) -> Self {
        VizCore {
            cfg,
            target,
            monitor: MonitorCore::new(5.0, nominal),
            trail: VecDeque::new(),
            state: None,
            truth: None,
            act: None,
            plan: None,
            last_sent: [0; Stream::ALL.len()],
            next_scene_ns: now_ns,
            next_slow_ns: now_ns,
        }
    }

    /// Every channel the view sends on: those of each stream (as an MCAP export has them) and its own.
    pub fn channels() -> Vec<ChannelSpec> {
        let mut v: Vec<ChannelSpec> = Stream::ALL.iter().flat_map(|&s| mcap_export::channels(s)).collect();
        let mut example = entity(0, "example");
        example["cubes"] = json!([car_box(&State::default(), rgba(0.0, 0.0, 1.0, 1.0))]);
        example["lines"] = json!([line([(0.0, 0.0)].into_iter(), false, 0.1, rgba(0.0, 0.0, 0.0, 1.0))]);
        example["arrows"] = json!([{ "pose": identity(), "shaft_length": 1.0, "shaft_diameter": 0.1,
            "head_length": 0.1, "head_diameter": 0.1, "color": rgba(0.0, 0.0, 0.0, 1.0) }]);
        example["texts"] = json!([{ "pose": identity(), "billboard": true, "font_size": 14.0,
            "scale_invariant": true, "color": rgba(0.0, 0.0, 0.0, 1.0), "text": "" }]);
        let scene = scene_update(vec![example]);
        v.push(ChannelSpec {
            topic: PATH_TOPIC,
            schema: "foxglove.SceneUpdate",
            schema_json: json_schema("foxglove.SceneUpdate", &scene),
        });
        v.push(ChannelSpec {
            topic: SCENE_TOPIC,
            schema: "foxglove.SceneUpdate",
            schema_json: json_schema("foxglove.SceneUpdate", &scene),
        });
        let status = Self::new(
            VizConfig { host: String::new(), port: 0, max_rate_hz: 1.0, scene_hz: 1.0, trail_s: 1.0 },
            Nominal { sensor_hz: 1.0, executor_hz: 1.0 },
            Target::None,
            0,
        )
        .status(0);
        v.push(ChannelSpec {
            topic: STATUS_TOPIC,
            schema: "fkd.VizStatus",
            schema_json: json_schema("fkd.VizStatus", &status),
        });
        let report = MonitorCore::new(1.0, Nominal { sensor_hz: 1.0, executor_hz: 1.0 }).report(0, vec![], vec![]);
        v.push(ChannelSpec {
            topic: MONITOR_TOPIC,
            schema: "fkd.MonitorReport",
            schema_json: json_schema("fkd.MonitorReport", &serde_json::to_value(report).expect("serializes")),
        });
        v
    }

    /// Takes a message of the system at `now_ns`; returns whether its stream's messages should be sent
    /// (at most `max_rate_hz` per stream; plans and queues always).
    pub fn observe(&mut self, rec: &Record, now_ns: u64) -> bool {
        self.monitor.on_record(rec, now_ns);
        match rec {
            Record::State(m) if m.flags & estimate_flags::VALID != 0 => {
                self.push_trail(m.t_ns, m.state.x, m.state.y);
                self.state = Some(*m);
            }
            Record::Truth(m) => self.truth = Some(*m),
            Record::Actuation(m) => self.act = Some(*m),
            Record::Plan(p) => self.plan = Some(p.clone()),
            _ => {}
        }
        let stream = rec.stream();
        if matches!(stream, Stream::Plan | Stream::Queue) {
            return true;
        }
        let i = Stream::ALL.iter().position(|&s| s == stream).expect("every stream is in ALL");
        let t = mcap_export::log_time(rec);
        let min_gap = s_to_ns(1.0 / self.cfg.max_rate_hz);
        if self.last_sent[i] == 0 || t >= self.last_sent[i].saturating_add(min_gap) || t < self.last_sent[i] {
            self.last_sent[i] = t;
            true
        } else {
            false
        }
    }

    fn push_trail(&mut self, t: u64, x: f64, y: f64) {
        if let Some(&(_, lx, ly)) = self.trail.back() {
            if (x - lx).hypot(y - ly) < TRAIL_STEP_M {
                return;
            }
        }
        self.trail.push_back((t, x, y));
        let keep = s_to_ns(self.cfg.trail_s);
        while self.trail.front().is_some_and(|&(t0, _, _)| t0 + keep < t) {
            self.trail.pop_front();
        }
    }

    /// The view's own messages that are due at `now_ns` (the scene and the status at `scene_hz`, the path
    /// and the monitor's report every second); `nodes` lists the system's nodes (alive, dead) for the
    /// report.
    pub fn tick(&mut self, now_ns: u64, nodes: impl FnOnce() -> (Vec<String>, Vec<String>)) -> Vec<Msg> {
        let mut out = Vec::new();
        if now_ns >= self.next_slow_ns {
            self.next_slow_ns = now_ns + SLOW_PERIOD_NS;
            out.push(Msg { topic: PATH_TOPIC, schema: "foxglove.SceneUpdate", body: self.path_scene(now_ns) });
            let (alive, dead) = nodes();
            let report: Report = self.monitor.report(now_ns, alive, dead);
            out.push(Msg {
                topic: MONITOR_TOPIC,
                schema: "fkd.MonitorReport",
                body: serde_json::to_value(report).expect("a report serializes"),
            });
        }
        if now_ns >= self.next_scene_ns {
            self.next_scene_ns = now_ns + s_to_ns(1.0 / self.cfg.scene_hz);
            out.push(Msg { topic: SCENE_TOPIC, schema: "foxglove.SceneUpdate", body: self.scene(now_ns) });
            out.push(Msg { topic: STATUS_TOPIC, schema: "fkd.VizStatus", body: self.status(now_ns) });
        }
        out
    }

    /// The path (or goal) as a scene update.
    pub fn path_scene(&self, now_ns: u64) -> Value {
        let mut e = entity(now_ns, "path");
        match &self.target {
            Target::Path { points, closed } => {
                let every = points.len().div_ceil(MAX_PATH_POINTS).max(1);
                let pts = points.iter().step_by(every).copied();
                e["lines"] = json!([line(pts, *closed, 0.04, rgba(0.6, 0.6, 0.6, 1.0))]);
            }
            Target::Goal { x, y, theta } => {
                let s = State { x: *x, y: *y, theta: *theta, ..Default::default() };
                e["arrows"] = json!([{ "pose": pose(&s), "shaft_length": 0.5, "shaft_diameter": 0.05,
                    "head_length": 0.2, "head_diameter": 0.15, "color": rgba(0.9, 0.5, 0.0, 1.0) }]);
            }
            Target::None => {}
        }
        scene_update(vec![e])
    }

    /// The car, its trail, the ground truth, the plan and the state text as a scene update.
    pub fn scene(&self, now_ns: u64) -> Value {
        let mut entities = Vec::new();
        if let Some(s) = &self.state {
            let mut car = entity(now_ns, "car");
            car["cubes"] = json!([car_box(&s.state, rgba(0.1, 0.3, 0.9, 0.9))]);
            let mut above = pose(&s.state);
            above["position"]["z"] = json!(0.4);
            car["texts"] = json!([{ "pose": above, "billboard": true, "font_size": 14.0, "scale_invariant": true,
                "color": rgba(1.0, 1.0, 1.0, 1.0), "text": self.label() }]);
            entities.push(car);
            let mut trail = entity(now_ns, "trail");
            trail["lines"] =
                json!([line(self.trail.iter().map(|&(_, x, y)| (x, y)), false, 0.02, rgba(1.0, 0.55, 0.0, 1.0))]);
            entities.push(trail);
        }
        if let Some(g) = &self.truth {
            let mut t = entity(now_ns, "truth");
            t["cubes"] = json!([car_box(&g.state, rgba(0.1, 0.8, 0.2, 0.4))]);
            entities.push(t);
        }
        if let Some(p) = &self.plan {
            let n = (p.len as usize).min(MAX_STEPS);
            let mut e = entity(now_ns, "plan");
            e["lines"] =
                json!([line(p.predicted[..n].iter().map(|s| (s.x, s.y)), false, 0.03, rgba(0.85, 0.1, 0.85, 1.0))]);
            entities.push(e);
        }
        scene_update(entities)
    }

    fn label(&self) -> String {
        let speed = self.state.map_or(0.0, |s| s.state.vx);
        let steer = self.act.map_or(0.0, |a| a.steer);
        format!("{} {:.2} m/s steer {:+.2} rad", mode_name(self.act.as_ref()).to_uppercase(), speed, steer)
    }

    /// The executor's state, speed and steering, and the newest plan's.
    pub fn status(&self, now_ns: u64) -> Value {
        let age = |t: u64| if t == 0 { -1.0 } else { now_ns.saturating_sub(t) as f64 * 1e-9 };
        let a = self.act.unwrap_or_default();
        let p = self.plan.as_deref();
        json!({
            "timestamp": time(now_ns),
            "mode": mode_name(self.act.as_ref()),
            "speed_mps": self.state.map_or(0.0, |s| s.state.vx),
            "truth_speed_mps": self.truth.map_or(0.0, |g| g.state.vx),
            "steer_rad": a.steer,
            "control_v_mps": a.control.v,
            "control_omega_radps": a.control.omega,
            "erpm": a.erpm,
            "servo": a.servo,
            "serial_ok": a.serial_ok == 1,
            "state_age_s": self.state.map_or(-1.0, |s| age(s.t_pub_ns)),
            "plan_status": p.map_or(-1, |p| p.status as i64),
            "plan_iterations": p.map_or(0, |p| p.iterations as i64),
            "plan_solve_ms": p.map_or(0.0, |p| p.solve_ns as f64 * 1e-6),
            "plan_age_s": p.map_or(-1.0, |p| age(p.t_pub_ns)),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn core() -> VizCore {
        VizCore::new(
            VizConfig { host: "127.0.0.1".into(), port: 8765, max_rate_hz: 50.0, scene_hz: 10.0, trail_s: 1.0 },
            Nominal { sensor_hz: 200.0, executor_hz: 20.0 },
            Target::Path { points: vec![(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)], closed: true },
            0,
        )
    }

    fn state(t: u64, x: f64) -> Record {
        Record::State(StateEstimate {
            t_ns: t,
            t_pub_ns: t,
            flags: estimate_flags::VALID,
            state: State { x, vx: 2.0, ..Default::default() },
            ..Default::default()
        })
    }

    #[test]
    fn fast_streams_are_thinned_to_the_rate_and_plans_never() {
        let mut v = core();
        let sent = (0..200u64).filter(|i| v.observe(&state(1 + i * 5_000_000, 0.0), 0)).count();
        // 1 s of 200 Hz estimates at 50 Hz: one in four.
        assert_eq!(sent, 50);
        let plans = (0..20u64)
            .filter(|i| v.observe(&Record::Plan(Box::new(ControlPlan { t_pub_ns: 1 + i, ..Default::default() })), 0))
            .count();
        assert_eq!(plans, 20);
    }

    #[test]
    fn the_trail_keeps_its_span_and_the_scene_shows_car_trail_and_plan() {
        let mut v = core();
        for i in 0..300u64 {
            v.observe(&state(i * 10_000_000, i as f64 * 0.05), 0);
        }
        let span = v.trail.back().unwrap().0 - v.trail.front().unwrap().0;
        assert!(span <= 1_000_000_000, "trail spans {span} ns, configured 1 s");
        assert!(v.trail.len() > 50);
        v.observe(&Record::Plan(Box::new(ControlPlan { len: 3, ..Default::default() })), 0);
        let scene = v.scene(5);
        let ids: Vec<&str> = scene["entities"].as_array().unwrap().iter().map(|e| e["id"].as_str().unwrap()).collect();
        assert_eq!(ids, ["car", "trail", "plan"]);
        assert_eq!(scene["entities"][2]["lines"][0]["points"].as_array().unwrap().len(), 3);
        let path = v.path_scene(5);
        assert_eq!(path["entities"][0]["lines"][0]["type"], 1, "a closed path is a line loop");
    }

    #[test]
    fn tick_sends_the_path_and_report_every_second_and_the_scene_at_its_rate() {
        let mut v = core();
        let mut topics = Vec::new();
        for ms in (0..2000u64).step_by(10) {
            topics.extend(v.tick(ms * 1_000_000, || (vec![], vec![])).into_iter().map(|m| m.topic));
        }
        let count = |t: &str| topics.iter().filter(|&&x| x == t).count();
        assert_eq!(count(PATH_TOPIC), 2);
        assert_eq!(count(MONITOR_TOPIC), 2);
        assert_eq!(count(SCENE_TOPIC), 20);
        assert_eq!(count(STATUS_TOPIC), 20);
    }

    #[test]
    fn every_channel_has_one_topic_and_a_json_schema() {
        let ch = VizCore::channels();
        let mut topics: Vec<&str> = ch.iter().map(|c| c.topic).collect();
        topics.sort();
        let n = topics.len();
        topics.dedup();
        assert_eq!(topics.len(), n, "a topic is advertised twice");
        for c in &ch {
            let s: Value = serde_json::from_slice(&c.schema_json).unwrap();
            assert_eq!(s["title"], c.schema);
        }
        assert!(topics.contains(&"/fkd/plan/predicted") && topics.contains(&SCENE_TOPIC));
    }
}
