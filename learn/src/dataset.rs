//! The training data: recordings → trajectories at tau → windows.
//!
//! **Trajectories.** From a recording's `State` stream only estimates with the `VALID` flag are used (`STALE`
//! repeats of the last state are dropped); theta is continuous already. The executed controls come from the
//! `Actuation` stream (`control`, the command after limits; an actuation in mode `BRAKE` counts as `(0, 0)`).
//! Both are resampled to `tau` on the measurement timestamps: the state at `t_k = t_0 + k tau` by linear
//! interpolation between the two estimates around it, the control of step `k` = the actuation in force at
//! `t_k` (the newest with `t_ns <= t_k`), which drives the car from `t_k` to `t_{k+1}`. A gap of more than
//! `max_gap_s` between two valid estimates ends a trajectory; so does an actuation older than `max_gap_s`
//! at a grid time (the executor publishes one every period, even braking, so that only happens when it was
//! not running). A trajectory starts at the first valid estimate that has an actuation in force.
//!
//! **Windows** (the paper's): a start index `a` with the 10 states `a-9 ..= a` as the history (newest at
//! `t_a`) and the 10 controls `a-10 .. a` executed over it (the past controls of FKD layout v2), then for
//! each of the 6 half-second chunks `c` the 10 controls `a+10c .. a+10c+10` and the 10 true states
//! `a+10c+1 ..= a+10c+10`. So `t_a` runs from `t_0 + 10 tau` (a full history and the control that led into
//! it) to `t_f - 60 tau` (t_pred = 3 s of truth after it), every `stride` steps.
//!
//! **Split** by trajectory, never by window: trajectories longer than `segment_s` are cut into pieces of
//! `segment_s` first (a remainder too short for a window joins the piece before it), then the pieces are
//! shuffled with the seed and `val_fraction` of them (at least one) go to validation.

use std::path::{Path, PathBuf};

use fkd_common::record::{Reader, Record, RecordError};
use fkd_common::{actuation_mode, estimate_flags, Control, State};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::model::{CHUNK, HISTORY};

/// Model calls per training window (t_pred / t_model = 3 s / 0.5 s).
pub const CHUNKS: usize = 6;
/// Predicted steps per window.
pub const HORIZON: usize = CHUNKS * CHUNK;
/// States a trajectory needs for one window: the history, the step before it (its past controls start
/// there) and the horizon after it.
pub const WINDOW_STATES: usize = HISTORY + 1 + HORIZON;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DatasetConfig {
    /// Control step [s].
    pub tau_s: f64,
    /// A longer gap between valid estimates (or since the last actuation) ends a trajectory [s].
    pub max_gap_s: f64,
    /// Trajectories are cut into pieces of this length before the split [s].
    pub segment_s: f64,
    /// Steps between the start times of two windows.
    pub stride: usize,
    /// Share of the trajectories that go to validation.
    pub val_fraction: f64,
    /// Seed of the split.
    pub seed: u64,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        Self { tau_s: 0.05, max_gap_s: 0.1, segment_s: 30.0, stride: 1, val_fraction: 0.2, seed: 0 }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("no recording given (pass at least one recording written by fkd-record or fkd-collect-fast)")]
    NoData,
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("{path}: no valid state estimates (the State stream is empty or every estimate is STALE)")]
    NoStates { path: PathBuf },
    #[error("{path}: no actuation records (the executor's Actuation stream is the training label)")]
    NoActuations { path: PathBuf },
    #[error(
        "too little data: {trajectories} trajectories of {seconds:.1} s in all, none of them long enough for \
         one window ({WINDOW_STATES} states at tau = {tau_s} s, i.e. {needed:.2} s without a gap)"
    )]
    TooLittle { trajectories: usize, seconds: f64, tau_s: f64, needed: f64 },
    #[error(
        "cannot split {pieces} trajectory piece(s) into training and validation: need at least 2 (record \
         more, or pass a shorter segment length than {segment_s} s)"
    )]
    NoSplit { pieces: usize, segment_s: f64 },
    #[error("invalid dataset configuration: {0}")]
    Config(String),
}

/// A trajectory at tau: `states[k]` at `t0_ns + k tau`, `controls[k]` in force over `[t_k, t_{k+1})`.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// The recording it came from.
    pub source: String,
    pub t0_ns: u64,
    pub states: Vec<State>,
    pub controls: Vec<Control>,
}

/// One training window, in the world frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    /// The past 10 states, oldest first; `history[9]` is the state at `t_a`.
    pub history: [State; HISTORY],
    /// The controls executed over the 10 steps before `t_a`, oldest first (`past[9]` drove the car from
    /// `history[8]` to `history[9]`).
    pub past: [Control; HISTORY],
    /// The controls of the 60 steps after `t_a` (chunk `c` = `controls[10c..10c+10]`).
    pub controls: [Control; HORIZON],
    /// The true states at `t_a + (i + 1) tau`.
    pub future: [State; HORIZON],
}

impl Window {
    /// Speed over ground at `t_a` [m/s].
    pub fn speed(&self) -> f64 {
        let s = &self.history[HISTORY - 1];
        s.vx.hypot(s.vy)
    }

    /// The largest lateral acceleration over the first second after `t_a` (true states; speed over ground
    /// times yaw rate, `|v ω|`, the centripetal acceleration of the path driven; windows at `tau_s`) [m/s²]: how near the tires'
    /// limit the 1 s the model is judged on takes the car.
    pub fn lateral_accel(&self, tau_s: f64) -> f64 {
        self.first_second(tau_s).iter().map(|s| (s.vx.hypot(s.vy) * s.omega).abs()).fold(0.0, f64::max)
    }

    /// The true states of the first second after `t_a` (at least one; windows at `tau_s`).
    pub fn first_second(&self, tau_s: f64) -> &[State] {
        let n = ((1.0 / tau_s).round() as usize).clamp(1, self.future.len());
        &self.future[..n]
    }
}

impl Trajectory {
    pub fn len(&self) -> usize {
        self.states.len()
    }
    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }
    pub fn duration_s(&self, tau_s: f64) -> f64 {
        self.states.len().saturating_sub(1) as f64 * tau_s
    }

    /// The window start indices `a`, every `stride` steps.
    pub fn window_starts(&self, stride: usize) -> impl Iterator<Item = usize> {
        let n = self.states.len();
        let last = if n >= WINDOW_STATES { n - HORIZON - 1 } else { 0 };
        let first = HISTORY;
        (first..=last).step_by(stride.max(1)).filter(move |_| n >= WINDOW_STATES)
    }

    /// The window starting at index `a` (see [`Trajectory::window_starts`]).
    pub fn window(&self, a: usize) -> Window {
        assert!(a >= HISTORY && a + HORIZON < self.states.len(), "window start {a} out of range");
        Window {
            history: std::array::from_fn(|i| self.states[a + 1 + i - HISTORY]),
            past: std::array::from_fn(|i| self.controls[a + i - HISTORY]),
            controls: std::array::from_fn(|i| self.controls[a + i]),
            future: std::array::from_fn(|i| self.states[a + 1 + i]),
        }
    }
}

/// The raw streams of a recording: valid estimates and executed controls, by time.
#[derive(Debug, Clone, Default)]
pub struct Streams {
    pub states: Vec<(u64, State)>,
    pub actuations: Vec<(u64, Control)>,
}

/// Reads the valid estimates and the executed controls of a recording (up to its last complete record).
pub fn read_streams(path: &Path) -> Result<Streams, DatasetError> {
    let reader = Reader::open(path)?;
    let mut s = Streams::default();
    for r in reader {
        match r {
            Record::State(e) if e.flags & estimate_flags::VALID != 0 && e.state.is_finite() => {
                s.states.push((e.t_ns, e.state))
            }
            Record::Actuation(a) => {
                let c = if a.mode == actuation_mode::BRAKE { Control::default() } else { a.control };
                if c.is_finite() {
                    s.actuations.push((a.t_ns, c));
                }
            }
            _ => {}
        }
    }
    if s.states.is_empty() {
        return Err(DatasetError::NoStates { path: path.to_path_buf() });
    }
    if s.actuations.is_empty() {
        return Err(DatasetError::NoActuations { path: path.to_path_buf() });
    }
    Ok(s)
}

/// Resamples the streams to trajectories at `tau` (module docs). Trajectories of fewer than 2 states are
/// dropped.
pub fn resample(streams: &Streams, source: &str, tau_s: f64, max_gap_s: f64) -> Vec<Trajectory> {
    let tau_ns = (tau_s * 1e9).round() as u64;
    let gap_ns = (max_gap_s * 1e9).round() as u64;
    let mut states = streams.states.clone();
    states.sort_by_key(|(t, _)| *t);
    states.dedup_by_key(|(t, _)| *t);
    let mut acts = streams.actuations.clone();
    acts.sort_by_key(|(t, _)| *t);
    // The actuation in force at t: the newest with t_ns <= t, if it is at most max_gap old.
    let in_force = |t: u64, j: &mut usize| -> Option<Control> {
        while *j + 1 < acts.len() && acts[*j + 1].0 <= t {
            *j += 1;
        }
        let (ta, c) = acts.get(*j)?;
        (*ta <= t && t - ta <= gap_ns).then_some(*c)
    };

    let mut out = Vec::new();
    let mut seg_start = 0;
    while seg_start < states.len() {
        // One gap-free run of estimates: states[seg_start..seg_end].
        let mut seg_end = seg_start + 1;
        while seg_end < states.len() && states[seg_end].0 - states[seg_end - 1].0 <= gap_ns {
            seg_end += 1;
        }
        let seg = &states[seg_start..seg_end];
        let t_last = seg[seg.len() - 1].0;
        let mut i = 0; // first candidate estimate for t_0
        let mut j = 0; // actuation cursor
        while i < seg.len() {
            // t_0: the first estimate at or after i with a fresh actuation in force.
            let t0 = seg[i].0;
            if in_force(t0, &mut j).is_none() {
                i += 1;
                continue;
            }
            let (mut st, mut ct) = (Vec::new(), Vec::new());
            let mut p = i; // seg[p].0 <= t_k
            let mut k = 0u64;
            let mut stopped_at = None;
            loop {
                let t = t0 + k * tau_ns;
                if t > t_last {
                    break;
                }
                let Some(c) = in_force(t, &mut j) else {
                    stopped_at = Some(t);
                    break;
                };
                while p + 1 < seg.len() && seg[p + 1].0 <= t {
                    p += 1;
                }
                let s = if seg[p].0 == t || p + 1 == seg.len() {
                    seg[p].1
                } else {
                    let (ta, a) = seg[p];
                    let (tb, b) = seg[p + 1];
                    let w = (t - ta) as f64 / (tb - ta) as f64;
                    let (a, b) = (a.to_array(), b.to_array());
                    State::from_array(std::array::from_fn(|d| a[d] + w * (b[d] - a[d])))
                };
                st.push(s);
                ct.push(c);
                k += 1;
            }
            if st.len() >= 2 {
                out.push(Trajectory { source: source.to_string(), t0_ns: t0, states: st, controls: ct });
            }
            match stopped_at {
                // Start again after the stale stretch: at the next estimate with a control in force.
                Some(t) => i = seg.partition_point(|(ts, _)| *ts <= t),
                None => break,
            }
        }
        seg_start = seg_end;
    }
    out
}

/// Cuts a trajectory into pieces of `piece` states (a remainder shorter than a window joins the last piece).
pub fn cut(t: &Trajectory, piece: usize, tau_s: f64) -> Vec<Trajectory> {
    let piece = piece.max(WINDOW_STATES);
    let n = t.len();
    let mut bounds = Vec::new();
    let mut s = 0;
    while s < n {
        let e = if n - s < piece + WINDOW_STATES { n } else { s + piece };
        bounds.push((s, e));
        s = e;
    }
    let tau_ns = (tau_s * 1e9).round() as u64;
    bounds
        .into_iter()
        .map(|(s, e)| Trajectory {
            source: t.source.clone(),
            t0_ns: t.t0_ns + s as u64 * tau_ns,
            states: t.states[s..e].to_vec(),
            controls: t.controls[s..e].to_vec(),
        })
        .collect()
}

/// Counts of a built data set.
#[derive(Debug, Clone, Serialize)]
pub struct DatasetCounts {
    pub files: Vec<String>,
    /// Gap-free trajectories read from the recordings (before cutting).
    pub trajectories_read: usize,
    /// Hours of resampled driving in them.
    pub hours_read: f64,
    pub train_trajectories: usize,
    pub val_trajectories: usize,
    pub train_windows: usize,
    pub val_windows: usize,
    pub train_hours: f64,
    pub val_hours: f64,
    /// Pieces (or trajectories) too short for one window, dropped.
    pub dropped_short: usize,
    /// Share of the resampled states (training and validation) whose lateral acceleration |v ω| is < 4,
    /// 4-7 and > 7 m/s² (the evaluation's lateral bands): how much of the data is near the tires' limit.
    pub lateral_share: [f64; 3],
}

/// The lateral-acceleration class of `a` [m/s²]: 0 below 4, 1 in 4-7, 2 above 7 (> 7 is near the default
/// car's μ g, 8.8 m/s²).
pub fn lateral_class(a: f64) -> usize {
    if a < 4.0 {
        0
    } else if a <= 7.0 {
        1
    } else {
        2
    }
}

/// Shares of the states of `trajectories` in the lateral-acceleration bands < 4, 4-7, > 7 m/s².
fn lateral_share<'a>(trajectories: impl Iterator<Item = &'a Trajectory>) -> [f64; 3] {
    let mut n = [0usize; 3];
    for t in trajectories {
        for s in &t.states {
            n[lateral_class((s.vx.hypot(s.vy) * s.omega).abs())] += 1;
        }
    }
    let total = n.iter().sum::<usize>().max(1) as f64;
    n.map(|k| k as f64 / total)
}

/// Training and validation trajectories and their windows.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub config: DatasetConfig,
    pub train: Vec<Trajectory>,
    pub val: Vec<Trajectory>,
    /// `(trajectory, a)` of every training window.
    pub train_windows: Vec<(usize, usize)>,
    pub val_windows: Vec<(usize, usize)>,
    pub counts: DatasetCounts,
}

impl Dataset {
    pub fn train_window(&self, i: usize) -> Window {
        let (t, a) = self.train_windows[i];
        self.train[t].window(a)
    }
    pub fn val_window(&self, i: usize) -> Window {
        let (t, a) = self.val_windows[i];
        self.val[t].window(a)
    }

    /// Reads the recordings and builds the data set.
    pub fn from_recordings(paths: &[PathBuf], config: DatasetConfig) -> Result<Self, DatasetError> {
        if paths.is_empty() {
            return Err(DatasetError::NoData);
        }
        let mut trajectories = Vec::new();
        for p in paths {
            let s = read_streams(p)?;
            trajectories.extend(resample(&s, &p.display().to_string(), config.tau_s, config.max_gap_s));
        }
        let files = paths.iter().map(|p| p.display().to_string()).collect();
        Self::from_trajectories(trajectories, files, config)
    }

    /// Cuts, splits and indexes trajectories.
    pub fn from_trajectories(
        trajectories: Vec<Trajectory>,
        files: Vec<String>,
        config: DatasetConfig,
    ) -> Result<Self, DatasetError> {
        if !(config.tau_s > 0.0 && config.max_gap_s > 0.0 && config.segment_s > 0.0) {
            return Err(DatasetError::Config("tau, the gap and the segment length must be positive".into()));
        }
        if !(0.0..1.0).contains(&config.val_fraction) || config.stride == 0 {
            return Err(DatasetError::Config(format!(
                "val_fraction {} must be in [0, 1) and stride {} at least 1",
                config.val_fraction, config.stride
            )));
        }
        let tau = config.tau_s;
        let trajectories_read = trajectories.len();
        let hours_read = trajectories.iter().map(|t| t.duration_s(tau)).sum::<f64>() / 3600.0;
        let piece = (config.segment_s / tau).round() as usize;
        let mut pieces = Vec::new();
        let mut dropped_short = 0;
        for t in &trajectories {
            for p in cut(t, piece, tau) {
                if p.len() >= WINDOW_STATES {
                    pieces.push(p);
                } else {
                    dropped_short += 1;
                }
            }
        }
        if pieces.is_empty() {
            return Err(DatasetError::TooLittle {
                trajectories: trajectories_read,
                seconds: hours_read * 3600.0,
                tau_s: tau,
                needed: (WINDOW_STATES - 1) as f64 * tau,
            });
        }
        if pieces.len() < 2 {
            return Err(DatasetError::NoSplit { pieces: pieces.len(), segment_s: config.segment_s });
        }
        let mut order: Vec<usize> = (0..pieces.len()).collect();
        order.shuffle(&mut rand::rngs::StdRng::seed_from_u64(config.seed));
        let n_val = ((pieces.len() as f64 * config.val_fraction).round() as usize).clamp(1, pieces.len() - 1);
        let mut is_val = vec![false; pieces.len()];
        for &i in &order[..n_val] {
            is_val[i] = true;
        }
        let (mut train, mut val) = (Vec::new(), Vec::new());
        for (p, v) in pieces.into_iter().zip(is_val) {
            if v {
                val.push(p)
            } else {
                train.push(p)
            }
        }
        let index = |ts: &[Trajectory]| -> Vec<(usize, usize)> {
            ts.iter().enumerate().flat_map(|(i, t)| t.window_starts(config.stride).map(move |a| (i, a))).collect()
        };
        let train_windows = index(&train);
        let val_windows = index(&val);
        let hours = |ts: &[Trajectory]| ts.iter().map(|t| t.duration_s(tau)).sum::<f64>() / 3600.0;
        let counts = DatasetCounts {
            files,
            trajectories_read,
            hours_read,
            train_trajectories: train.len(),
            val_trajectories: val.len(),
            train_windows: train_windows.len(),
            val_windows: val_windows.len(),
            train_hours: hours(&train),
            val_hours: hours(&val),
            dropped_short,
            lateral_share: lateral_share(train.iter().chain(&val)),
        };
        Ok(Self { config, train, val, train_windows, val_windows, counts })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_common::record::{Header, Stream, Writer};
    use fkd_common::{Actuation, StateEstimate};

    const MS: u64 = 1_000_000;
    const T0: u64 = 1_000_000_000_000;

    /// A known motion: every component linear in time, so linear interpolation is exact.
    fn truth(t_s: f64) -> State {
        State { x: 1.0 + 2.0 * t_s, y: -0.5 * t_s, theta: 3.0 + 0.3 * t_s, vx: 2.0 + 0.1 * t_s, vy: 0.01, omega: 0.3 }
    }

    /// The control the synthetic executor sends in period `p` (published at `p * 50 ms + 12 ms`).
    fn control_of_period(p: u64) -> Control {
        Control { v: p as f64 * 0.01, omega: -(p as f64) * 0.001 }
    }

    fn tmp(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("fkd_dataset_test_{}_{name}", std::process::id()))
    }

    /// 10 s of driving: estimates every 5 ms (± 1 ms jitter), a STALE estimate with a bogus state, a gap of
    /// 0.2 s in the estimates from 6.0 s to 6.2 s; actuations every 50 ms at +12 ms, braking in periods
    /// 40..45.
    fn write_synthetic(path: &Path) {
        let header = Header::new("test".into(), "fkd".into(), String::new(), T0);
        let mut w = Writer::create(path, &header).unwrap();
        let mut seq = 0;
        let mut p = 0;
        for i in 0..2000u64 {
            let t = i * 5 * MS + [0, MS, MS / 2, 2 * MS][(i % 4) as usize];
            // Actuations due before this estimate.
            while p * 50 * MS + 12 * MS <= t {
                let brake = (40..45).contains(&p);
                let a = Actuation {
                    seq: p,
                    t_ns: T0 + p * 50 * MS + 12 * MS,
                    control: if brake { Control { v: 9.0, omega: 9.0 } } else { control_of_period(p) },
                    mode: if brake { actuation_mode::BRAKE } else { actuation_mode::DRIVE },
                    ..Default::default()
                };
                w.write(Stream::Actuation, &a).unwrap();
                p += 1;
            }
            let ts = t as f64 * 1e-9;
            if (6000 * MS..6200 * MS).contains(&t) {
                // The sensor dropped out: the estimator publishes the last state as STALE.
                if i % 10 == 0 {
                    let e = StateEstimate {
                        seq,
                        t_ns: T0 + 5999 * MS,
                        state: State { x: 1e6, ..Default::default() },
                        flags: estimate_flags::STALE,
                        ..Default::default()
                    };
                    w.write(Stream::State, &e).unwrap();
                    seq += 1;
                }
                continue;
            }
            let e = StateEstimate {
                seq,
                t_ns: T0 + t,
                state: truth(ts),
                flags: estimate_flags::VALID,
                ..Default::default()
            };
            w.write(Stream::State, &e).unwrap();
            seq += 1;
        }
        w.flush().unwrap();
    }

    fn close(a: &State, b: &State) -> bool {
        a.to_array().iter().zip(b.to_array()).all(|(x, y)| (x - y).abs() < 1e-9)
    }

    /// The control in force at t (seconds since T0): the newest actuation published at or before it.
    fn expected_control(t_ns: u64) -> Control {
        let p = (t_ns - 12 * MS) / (50 * MS);
        if (40..45).contains(&p) {
            Control::default()
        } else {
            control_of_period(p)
        }
    }

    #[test]
    fn resampling_and_windows_of_a_synthetic_recording_are_exact() {
        let path = tmp("synthetic.fkdlog");
        write_synthetic(&path);
        let s = read_streams(&path).unwrap();
        assert!(s.states.iter().all(|(_, st)| st.x < 1e5), "STALE estimates are dropped");
        let ts = resample(&s, "syn", 0.05, 0.1);
        assert_eq!(ts.len(), 2, "the 0.2 s gap ends the first trajectory");

        // First: t_0 is the first estimate with an actuation in force (the first actuation is at 12 ms).
        let a = &ts[0];
        assert_eq!(a.t0_ns, T0 + 17 * MS, "estimate 3 (17 ms) is the first at or after 12 ms");
        // Grid up to the last estimate before the gap (5997 ms): 17 + 119 * 50 = 5967 ms.
        assert_eq!(a.len(), 120);
        let b = &ts[1];
        assert_eq!(b.t0_ns, T0 + 6200 * MS, "after the gap: the first valid estimate");
        for t in [a, b] {
            for (k, (st, c)) in t.states.iter().zip(&t.controls).enumerate() {
                let tk = t.t0_ns + k as u64 * 50 * MS - T0;
                assert!(close(st, &truth(tk as f64 * 1e-9)), "state at step {k}: {st:?}");
                assert_eq!(*c, expected_control(tk), "control at step {k} (t = {tk} ns)");
            }
        }
        assert!(a.controls.iter().any(|c| *c == Control::default()), "braking periods count as (0, 0)");

        // Windows: every start from index 10 to len - 61.
        let starts: Vec<usize> = a.window_starts(1).collect();
        assert_eq!(starts, (10..=120 - 61).collect::<Vec<_>>());
        assert_eq!(a.window_starts(7).collect::<Vec<_>>(), (10..=59).step_by(7).collect::<Vec<_>>());
        let w = a.window(20);
        let t_of = |k: usize| (a.t0_ns + k as u64 * 50 * MS - T0) as f64 * 1e-9;
        for i in 0..HISTORY {
            assert!(close(&w.history[i], &truth(t_of(11 + i))), "history {i}");
        }
        for i in 0..HISTORY {
            let c = expected_control(a.t0_ns + (10 + i) as u64 * 50 * MS - T0);
            assert_eq!(w.past[i], c, "past control {i}: the one in force over [t_{}, t_{})", 10 + i, 11 + i);
        }
        for i in 0..HORIZON {
            assert!(close(&w.future[i], &truth(t_of(21 + i))), "future {i}");
            assert_eq!(w.controls[i], expected_control(a.t0_ns + (20 + i) as u64 * 50 * MS - T0), "control {i}");
        }
        assert!((w.speed() - truth(t_of(20)).vx.hypot(0.01)).abs() < 1e-12);
        let _ = std::fs::remove_file(path);
    }

    #[test]
    fn a_stale_actuation_stream_ends_a_trajectory() {
        let mut s = Streams::default();
        for i in 0..400u64 {
            s.states.push((i * 5 * MS, truth(i as f64 * 0.005)));
        }
        // Actuations every 50 ms except between 0.5 s and 1.0 s.
        for p in 0..40u64 {
            if !(10..20).contains(&p) {
                s.actuations.push((p * 50 * MS, control_of_period(p)));
            }
        }
        let ts = resample(&s, "s", 0.05, 0.1);
        assert_eq!(ts.len(), 2);
        // In force up to 0.45 + 0.1 s: steps at 0 .. 0.55 s.
        assert_eq!(ts[0].len(), 12);
        assert_eq!(ts[1].t0_ns, 1000 * MS);
    }

    fn synthetic_trajectory(steps: usize, id: usize) -> Trajectory {
        Trajectory {
            source: format!("t{id}"),
            t0_ns: id as u64 * 1_000_000_000_000,
            states: (0..steps).map(|k| State { x: id as f64 * 1000.0 + k as f64, ..Default::default() }).collect(),
            controls: vec![Control::default(); steps],
        }
    }

    #[test]
    fn split_is_by_trajectory_seeded_and_cuts_long_ones() {
        // One 200 s trajectory and three short ones.
        let ts = vec![
            synthetic_trajectory(4000, 0),
            synthetic_trajectory(100, 1),
            synthetic_trajectory(80, 2),
            synthetic_trajectory(50, 3),
        ];
        let cfg = DatasetConfig { seed: 3, ..Default::default() };
        let d = Dataset::from_trajectories(ts.clone(), vec![], cfg.clone()).unwrap();
        // 4000 states in pieces of 600; the remaining 400 are long enough for a piece of their own.
        assert_eq!(d.counts.trajectories_read, 4);
        assert_eq!(d.counts.dropped_short, 1, "the 50-state trajectory is too short for a window");
        assert_eq!(d.train.len() + d.val.len(), 7 + 2);
        assert_eq!(d.val.len(), 2, "20 % of 9 pieces, rounded");
        // No state (each is unique by its x) is in both sets, and windows stay inside their trajectory.
        let xs = |v: &[Trajectory]| v.iter().flat_map(|t| t.states.iter().map(|s| s.x as i64)).collect::<Vec<_>>();
        let (tx, vx) = (xs(&d.train), xs(&d.val));
        assert!(tx.iter().all(|x| !vx.contains(x)), "a trajectory in both sets");
        assert_eq!(tx.len() + vx.len(), 4000 + 100 + 80);
        let n_windows: usize = d.train.iter().chain(&d.val).map(|t| t.len() - 70).sum();
        assert_eq!(d.counts.train_windows + d.counts.val_windows, n_windows);
        for i in 0..d.train_windows.len() {
            let w = d.train_window(i);
            assert_eq!(w.future[HORIZON - 1].x - w.history[0].x, 69.0, "a window never spans two pieces");
        }
        // Same seed: same split; another seed: another.
        let again = Dataset::from_trajectories(ts.clone(), vec![], cfg).unwrap();
        assert_eq!(again.val, d.val);
        let other = Dataset::from_trajectories(ts, vec![], DatasetConfig { seed: 4, ..Default::default() }).unwrap();
        assert_ne!(other.val, d.val);
    }

    #[test]
    fn a_short_remainder_joins_the_last_piece() {
        let t = synthetic_trajectory(1250, 0);
        let p = cut(&t, 600, 0.05);
        assert_eq!(p.iter().map(|p| p.len()).collect::<Vec<_>>(), vec![600, 650]);
        assert_eq!(p[1].t0_ns, 600 * 50 * MS);
        assert_eq!(p[1].states[0].x, 600.0);
    }

    #[test]
    fn too_little_data_and_bad_files_are_named() {
        let e = Dataset::from_trajectories(vec![synthetic_trajectory(69, 0)], vec![], DatasetConfig::default())
            .unwrap_err();
        assert!(e.to_string().contains("too little data"), "{e}");
        let e = Dataset::from_trajectories(vec![synthetic_trajectory(300, 0)], vec![], DatasetConfig::default())
            .unwrap_err();
        assert!(e.to_string().contains("need at least 2"), "{e}");
        let junk = tmp("junk");
        std::fs::write(&junk, b"not a recording at all").unwrap();
        let e = Dataset::from_recordings(std::slice::from_ref(&junk), DatasetConfig::default()).unwrap_err();
        assert!(e.to_string().contains("not an Optim-FKD recording"), "{e}");
        let _ = std::fs::remove_file(junk);
        assert!(matches!(Dataset::from_recordings(&[], DatasetConfig::default()), Err(DatasetError::NoData)));
    }
}
