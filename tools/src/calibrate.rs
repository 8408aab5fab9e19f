//! Calibration from constant-control runs: the ERPM map and the servo map of `[calibration]`, estimated from
//! what the executor sent (the `actuation` stream) and how the car moved (the `state` stream).
//!
//! A *segment* is a run of executor periods that drove (`DRIVE`) with the same ERPM and servo position, as
//! `fkd-const-control` gives once the rate limits have settled. Over each segment that lasts long enough, the
//! first `settle_s` are skipped (the car speeding up, the servo moving) and the valid state estimates of the
//! rest are averaged: the steady forward speed `vx` and yaw rate `omega`. Then, by least squares over the
//! segments:
//! - `ERPM = erpm_per_mps * vx + erpm_offset` (the ERPM sent against the speed reached), over the
//!   segments that drove nearly straight (|steer| <= `straight_steer_rad`): in a turn the tires slip more
//!   and the same ERPM drives the car slower (2-3 % at 1 m/s and 0.3 rad in the simulator);
//! - `servo = servo_per_rad * steer + servo_offset`, with the steering angle the car actually drove,
//!   `steer = atan(L * omega / vx)` (the kinematic single-track curvature; L = `wheelbase_m`).
//!
//! The runs that determine it: a few speeds straight ahead and a few turn rates at a low speed (low lateral
//! acceleration keeps the kinematic curvature honest), each for several seconds — docs/calibration.md.

use std::fmt::Write as _;
use std::path::Path;

use fkd_common::actuation_mode::DRIVE;
use fkd_common::config::{Calibration, ConfigFile};
use fkd_common::estimate_flags::VALID;
use fkd_common::record::{Reader, Record, RecordError};
use fkd_common::{Actuation, StateEstimate};

#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("{0}")]
    Param(String),
    #[error("{what}: {found} usable constant-control segments, need at least 2 with different {varied} (drive the fkd-const-control steps of docs/calibration.md)")]
    NotEnough { what: &'static str, found: usize, varied: &'static str },
}

/// How segments are found and used.
#[derive(Debug, Clone, Copy)]
pub struct CalibrateParams {
    /// Skipped at the start of each segment [s].
    pub settle_s: f64,
    /// Shortest averaging window after the settling time [s].
    pub min_window_s: f64,
    /// Segments slower than this [m/s] are not used (the motor's deadband, the steering angle undefined).
    pub min_speed_mps: f64,
    /// Wheelbase L [m].
    pub wheelbase_m: f64,
    /// Segments that steered more than this [rad] are not used for the ERPM map.
    pub straight_steer_rad: f64,
}

impl CalibrateParams {
    pub fn validate(&self) -> Result<(), CalibrateError> {
        for (name, v) in [
            ("--settle", self.settle_s),
            ("--min-window", self.min_window_s),
            ("--min-speed", self.min_speed_mps),
            ("--wheelbase", self.wheelbase_m),
            ("--straight-steer", self.straight_steer_rad),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(CalibrateError::Param(format!("{name} {v}: expected a non-negative number")));
            }
        }
        if self.min_window_s <= 0.0 || self.wheelbase_m <= 0.0 {
            return Err(CalibrateError::Param(format!(
                "--min-window {} / --wheelbase {}: expected positive numbers",
                self.min_window_s, self.wheelbase_m
            )));
        }
        Ok(())
    }
}

/// One steady constant-control segment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    pub t_start_ns: u64,
    pub t_end_ns: u64,
    pub erpm: f64,
    pub servo: f64,
    /// Mean forward speed and yaw rate over the window after settling.
    pub vx: f64,
    pub omega: f64,
    /// State estimates averaged.
    pub samples: usize,
}

/// A fitted line `y = slope * x + offset` with its root-mean-square residual.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Line {
    pub slope: f64,
    pub offset: f64,
    pub rms: f64,
}

/// Least squares through the points; `None` with fewer than 2 distinct x.
pub fn fit_line(points: &[(f64, f64)]) -> Option<Line> {
    let n = points.len() as f64;
    if points.len() < 2 {
        return None;
    }
    let mx = points.iter().map(|p| p.0).sum::<f64>() / n;
    let my = points.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let spread = points.iter().map(|p| (p.0 - mx).abs()).fold(0.0, f64::max);
    if !(sxx > 0.0 && spread > 1e-9 * (1.0 + mx.abs())) {
        return None;
    }
    let slope = sxy / sxx;
    let offset = my - slope * mx;
    let rms = (points.iter().map(|p| (p.1 - slope * p.0 - offset).powi(2)).sum::<f64>() / n).sqrt();
    Some(Line { slope, offset, rms })
}

/// The estimated calibration.
#[derive(Debug, Clone)]
pub struct Fit {
    pub segments: Vec<Segment>,
    pub erpm: Line,
    pub servo: Line,
    pub wheelbase_m: f64,
}

impl Fit {
    /// The `[calibration]` override file (the fitted keys only; the rest keep their values).
    pub fn to_toml(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "# fkd-calibrate: {} constant-control segments", self.segments.len());
        let _ = writeln!(s, "# ERPM fit rms {:.1} ERPM, servo fit rms {:.4}", self.erpm.rms, self.servo.rms);
        let _ = writeln!(s, "[calibration]");
        let _ = writeln!(s, "erpm_per_mps = {:.1}", self.erpm.slope);
        let _ = writeln!(s, "erpm_offset = {:.1}", self.erpm.offset);
        let _ = writeln!(s, "servo_per_rad = {:.4}", self.servo.slope);
        let _ = writeln!(s, "servo_offset = {:.4}", self.servo.offset);
        s
    }
}

/// Finds the steady segments of a run (actuations and state estimates, each in time order).
pub fn segments(actuations: &[Actuation], states: &[StateEstimate], p: &CalibrateParams) -> Vec<Segment> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < actuations.len() {
        let a = actuations[i];
        let mut j = i + 1;
        if a.mode == DRIVE {
            while j < actuations.len()
                && actuations[j].mode == DRIVE
                && actuations[j].erpm == a.erpm
                && actuations[j].servo == a.servo
            {
                j += 1;
            }
            let (t0, t1) = (a.t_ns, actuations[j - 1].t_ns);
            let from = t0 + (p.settle_s * 1e9) as u64;
            if t1 >= from + (p.min_window_s * 1e9) as u64 {
                let lo = states.partition_point(|s| s.t_ns < from);
                let hi = states.partition_point(|s| s.t_ns <= t1);
                let used: Vec<&StateEstimate> = states[lo..hi].iter().filter(|s| s.flags & VALID != 0).collect();
                if !used.is_empty() {
                    let n = used.len() as f64;
                    out.push(Segment {
                        t_start_ns: t0,
                        t_end_ns: t1,
                        erpm: a.erpm,
                        servo: a.servo,
                        vx: used.iter().map(|s| s.state.vx).sum::<f64>() / n,
                        omega: used.iter().map(|s| s.state.omega).sum::<f64>() / n,
                        samples: used.len(),
                    });
                }
            }
        }
        i = j;
    }
    out
}

/// Fits both maps from the segments.
pub fn fit(segments: Vec<Segment>, p: &CalibrateParams) -> Result<Fit, CalibrateError> {
    let moving: Vec<&Segment> = segments.iter().filter(|s| s.vx.abs() >= p.min_speed_mps).collect();
    let steer = |s: &Segment| (p.wheelbase_m * s.omega / s.vx).atan();
    let erpm_points: Vec<(f64, f64)> =
        moving.iter().filter(|s| steer(s).abs() <= p.straight_steer_rad).map(|s| (s.vx, s.erpm)).collect();
    let erpm = fit_line(&erpm_points).ok_or(CalibrateError::NotEnough {
        what: "ERPM map",
        found: erpm_points.len(),
        varied: "speeds straight ahead",
    })?;
    let servo_points: Vec<(f64, f64)> = moving.iter().map(|s| (steer(s), s.servo)).collect();
    let servo = fit_line(&servo_points).ok_or(CalibrateError::NotEnough {
        what: "servo map",
        found: servo_points.len(),
        varied: "turn rates",
    })?;
    Ok(Fit { segments, erpm, servo, wheelbase_m: p.wheelbase_m })
}

/// The wheelbase of the recording's configuration (its header holds the merged configuration of the run).
pub fn recorded_wheelbase(file: &Path) -> Result<f64, CalibrateError> {
    let r = Reader::open(file)?;
    let cfg = ConfigFile::parse(&r.header().config_toml, &format!("the configuration in {}", file.display()))
        .and_then(|c| c.section::<Calibration>("calibration"))
        .map_err(|e| CalibrateError::Param(format!("{e} (give --wheelbase)")))?;
    Ok(cfg.wheelbase_m)
}

/// Reads the recording `file` and fits the calibration.
pub fn calibrate_file(file: &Path, p: &CalibrateParams) -> Result<Fit, CalibrateError> {
    p.validate()?;
    let (mut act, mut st) = (Vec::new(), Vec::new());
    for rec in Reader::open(file)? {
        match rec {
            Record::Actuation(a) => act.push(a),
            Record::State(s) => st.push(s),
            _ => {}
        }
    }
    act.sort_by_key(|a| a.t_ns);
    st.sort_by_key(|s| s.t_ns);
    fit(segments(&act, &st, p), p)
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_common::State;

    const P: CalibrateParams = CalibrateParams {
        settle_s: 1.0,
        min_window_s: 1.0,
        min_speed_mps: 0.3,
        wheelbase_m: 0.3,
        straight_steer_rad: 0.1,
    };

    #[test]
    fn a_line_through_exact_points_is_found_and_one_x_is_not_enough() {
        let l = fit_line(&[(1.0, 5536.0), (2.0, 10892.0), (3.0, 16248.0)]).unwrap();
        assert!((l.slope - 5356.0).abs() < 1e-9 && (l.offset - 180.0).abs() < 1e-9 && l.rms < 1e-9, "{l:?}");
        assert!(fit_line(&[(1.0, 1.0), (1.0, 2.0)]).is_none());
        assert!(fit_line(&[(1.0, 1.0)]).is_none());
    }

    /// Two steps of 3 s at 20 Hz with a state every 5 ms: the first second of each is skipped.
    #[test]
    fn segments_average_the_settled_part_of_each_step() {
        let mut act = Vec::new();
        let mut st = Vec::new();
        for (k, (erpm, servo, vx)) in [(5536.0, 0.5, 1.0), (10892.0, 0.6, 2.0)].into_iter().enumerate() {
            let t0 = k as u64 * 3_000_000_000;
            for i in 0..60u64 {
                act.push(Actuation { t_ns: t0 + i * 50_000_000, erpm, servo, mode: DRIVE, ..Default::default() });
            }
            for i in 0..600u64 {
                // Still speeding up in the first second.
                let v = if i < 200 { 0.0 } else { vx };
                let state = State { vx: v, omega: 0.1 * vx, ..Default::default() };
                st.push(StateEstimate { t_ns: t0 + i * 5_000_000, state, flags: VALID, ..Default::default() });
            }
        }
        let s = segments(&act, &st, &P);
        assert_eq!(s.len(), 2, "{s:?}");
        assert_eq!((s[0].vx, s[1].vx), (1.0, 2.0));
        assert!((s[1].omega - 0.2).abs() < 1e-12);
        // Braking periods end a segment and are never one.
        act[30].mode = fkd_common::actuation_mode::BRAKE;
        assert_eq!(segments(&act, &st, &P).len(), 1);
        let e = fit(s[..1].to_vec(), &P).unwrap_err().to_string();
        assert!(e.contains("ERPM map") && e.contains("1 usable"), "{e}");
    }
}
