//! Optim-FKD state estimator: turns the sensor stream (a tracking camera's pose + body twist, stamped at
//! measurement) into the state-estimate stream the optimizer and teleop read.
//!
//! Conventions of the published [`StateEstimate`]:
//! - `t_ns` is the **measurement** time of the sample (not the publish time), so consumers can compensate the
//!   sensor latency; `t_pub_ns` is when it was published; `src_seq` / `src_t_ns` are the sensor sample's
//!   `seq` and publish time;
//! - `theta` is **continuous** (unwrapped): it never jumps by 2 pi, it counts whole turns. Wrap it yourself
//!   if you need (-pi, pi];
//! - samples that are non-finite, out of order (older than the last one), duplicates (same measurement time),
//!   or stamped in the future are dropped and counted;
//! - when no sample arrives for `stale_after_s`, an estimate with the `STALE` flag (the last state, at its old
//!   measurement time) is published every `stale_repeat_s`: a dropout is never repeated as fresh.

use fkd_common::clock::s_to_ns;
use fkd_common::estimate_flags::{STALE, VALID};
use fkd_common::geometry::wrap_angle;
use fkd_common::{SensorSample, State, StateEstimate};
use serde::Deserialize;

/// `[estimator]`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimatorConfig {
    pub stale_after_s: f64,
    pub stale_repeat_s: f64,
    pub max_future_s: f64,
}

#[derive(Debug, thiserror::Error)]
#[error("estimator parameter `{key}` = {value}: expected a finite number > 0")]
pub struct EstimatorParamError {
    pub key: &'static str,
    pub value: f64,
}

impl EstimatorConfig {
    pub fn validate(&self) -> Result<(), EstimatorParamError> {
        for (key, value) in [
            ("estimator.stale_after_s", self.stale_after_s),
            ("estimator.stale_repeat_s", self.stale_repeat_s),
            ("estimator.max_future_s", self.max_future_s),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(EstimatorParamError { key, value });
            }
        }
        Ok(())
    }
}

/// Why a sample was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejected {
    NonFinite,
    OutOfOrder,
    Duplicate,
    FromTheFuture,
}

/// Counters of the estimator.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EstimatorStats {
    pub published: u64,
    pub stale_published: u64,
    pub non_finite: u64,
    pub out_of_order: u64,
    pub duplicates: u64,
    pub from_the_future: u64,
    /// Gaps in the sensor's sequence numbers (samples the sensor sent that never arrived).
    pub sensor_gaps: u64,
}

/// The estimator's pure core.
#[derive(Debug, Clone)]
pub struct EstimatorCore {
    stale_after_ns: u64,
    stale_repeat_ns: u64,
    max_future_ns: u64,
    last: Option<Last>,
    seq: u64,
    last_stale_pub_ns: u64,
    stats: EstimatorStats,
}

#[derive(Debug, Clone, Copy)]
struct Last {
    t_meas_ns: u64,
    sensor_seq: u64,
    sensor_t_pub_ns: u64,
    arrival_ns: u64,
    raw_theta: f64,
    state: State,
}

impl EstimatorCore {
    pub fn new(cfg: &EstimatorConfig) -> Self {
        Self {
            stale_after_ns: s_to_ns(cfg.stale_after_s),
            stale_repeat_ns: s_to_ns(cfg.stale_repeat_s),
            max_future_ns: s_to_ns(cfg.max_future_s),
            last: None,
            seq: 0,
            last_stale_pub_ns: 0,
            stats: EstimatorStats::default(),
        }
    }

    pub fn stats(&self) -> EstimatorStats {
        self.stats
    }

    /// A sample arrived at `now_ns`: the estimate to publish, or why it was dropped.
    pub fn on_sample(&mut self, s: &SensorSample, now_ns: u64) -> Result<StateEstimate, Rejected> {
        if !s.state.is_finite() {
            self.stats.non_finite += 1;
            return Err(Rejected::NonFinite);
        }
        if s.t_meas_ns > now_ns + self.max_future_ns {
            self.stats.from_the_future += 1;
            return Err(Rejected::FromTheFuture);
        }
        if let Some(l) = self.last {
            if s.t_meas_ns == l.t_meas_ns || (s.seq == l.sensor_seq && s.t_meas_ns <= l.t_meas_ns) {
                self.stats.duplicates += 1;
                return Err(Rejected::Duplicate);
            }
            if s.t_meas_ns < l.t_meas_ns {
                self.stats.out_of_order += 1;
                return Err(Rejected::OutOfOrder);
            }
            if s.seq > l.sensor_seq + 1 {
                self.stats.sensor_gaps += s.seq - l.sensor_seq - 1;
            }
        }
        // Continuous heading: add the wrapped change since the last sample.
        let theta = match self.last {
            Some(l) => l.state.theta + wrap_angle(s.state.theta - l.raw_theta),
            None => s.state.theta,
        };
        let state = State { theta, ..s.state };
        self.last = Some(Last {
            t_meas_ns: s.t_meas_ns,
            sensor_seq: s.seq,
            sensor_t_pub_ns: s.t_pub_ns,
            arrival_ns: now_ns,
            raw_theta: s.state.theta,
            state,
        });
        self.stats.published += 1;
        Ok(self.estimate(state, s.t_meas_ns, now_ns, s.seq, s.t_pub_ns, VALID))
    }

    /// When [`EstimatorCore::on_idle`] has something to publish next if no sample arrives: the STALE
    /// deadline after the last sample, or the next repeat. `None` before the first sample (nothing to repeat).
    pub fn next_idle_deadline_ns(&self) -> Option<u64> {
        let l = self.last.as_ref()?;
        Some((l.arrival_ns + self.stale_after_ns).max(self.last_stale_pub_ns + self.stale_repeat_ns))
    }

    /// Nothing arrived: a `STALE` estimate when the sensor has been silent for `stale_after_s` (repeated
    /// every `stale_repeat_s`), else `None`.
    pub fn on_idle(&mut self, now_ns: u64) -> Option<StateEstimate> {
        let l = self.last?;
        if now_ns < l.arrival_ns + self.stale_after_ns || now_ns < self.last_stale_pub_ns + self.stale_repeat_ns {
            return None;
        }
        self.last_stale_pub_ns = now_ns;
        self.stats.stale_published += 1;
        Some(self.estimate(l.state, l.t_meas_ns, now_ns, l.sensor_seq, l.sensor_t_pub_ns, STALE))
    }

    fn estimate(
        &mut self,
        state: State,
        t_ns: u64,
        now_ns: u64,
        src_seq: u64,
        src_t_ns: u64,
        flags: u32,
    ) -> StateEstimate {
        let e = StateEstimate { seq: self.seq, t_ns, t_pub_ns: now_ns, src_seq, src_t_ns, state, flags, _pad: 0 };
        self.seq += 1;
        e
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_idle_deadline_is_when_on_idle_publishes() {
        let mut c = core();
        assert_eq!(c.next_idle_deadline_ns(), None, "nothing to repeat before the first sample");
        c.on_sample(&sample(0, 1_000, 0.0), 1_031 * MS).unwrap();
        let d = c.next_idle_deadline_ns().unwrap();
        assert!(c.on_idle(d - 1).is_none(), "nothing before the deadline");
        assert!(c.on_idle(d).is_some(), "a STALE estimate at the deadline");
        let d2 = c.next_idle_deadline_ns().unwrap();
        assert!(d2 > d, "the next deadline is the repeat");
        assert!(c.on_idle(d2 - 1).is_none());
        assert!(c.on_idle(d2).is_some());
    }
    use fkd_common::config::ConfigFile;
    use proptest::prelude::*;
    use std::f64::consts::PI;

    const MS: u64 = 1_000_000;

    fn core() -> EstimatorCore {
        EstimatorCore::new(&ConfigFile::builtin().section("estimator").unwrap())
    }

    fn sample(seq: u64, t_ms: u64, theta: f64) -> SensorSample {
        SensorSample {
            seq,
            t_meas_ns: t_ms * MS,
            t_pub_ns: t_ms * MS + 30 * MS,
            state: State { x: seq as f64, theta, ..Default::default() },
        }
    }

    #[test]
    fn estimates_carry_measurement_time_and_provenance() {
        let mut c = core();
        let e = c.on_sample(&sample(4, 100, 0.1), 131 * MS).unwrap();
        assert_eq!((e.seq, e.t_ns, e.t_pub_ns, e.src_seq, e.src_t_ns), (0, 100 * MS, 131 * MS, 4, 130 * MS));
        assert_eq!(e.flags, VALID);
        assert_eq!(e.state.x, 4.0);
    }

    #[test]
    fn heading_is_continuous_across_pi() {
        let mut c = core();
        let mut thetas = Vec::new();
        // Turning left through +pi: the sensor wraps to -pi, the estimate keeps counting.
        for i in 0..40u64 {
            let true_theta = 2.9 + 0.02 * i as f64;
            let e = c.on_sample(&sample(i, 5 * i + 5, wrap_angle(true_theta)), (5 * i + 40) * MS).unwrap();
            thetas.push(e.state.theta);
            assert!((e.state.theta - true_theta).abs() < 1e-9, "{} vs {true_theta}", e.state.theta);
        }
        assert!(thetas.windows(2).all(|w| (w[1] - w[0]).abs() < 0.1));
        assert!(*thetas.last().unwrap() > PI);
    }

    #[test]
    fn bad_samples_are_dropped_and_counted() {
        let mut c = core();
        c.on_sample(&sample(10, 100, 0.0), 130 * MS).unwrap();
        assert_eq!(c.on_sample(&sample(10, 100, 0.0), 131 * MS), Err(Rejected::Duplicate));
        assert_eq!(c.on_sample(&sample(9, 95, 0.0), 131 * MS), Err(Rejected::OutOfOrder));
        let mut nan = sample(11, 105, 0.0);
        nan.state.vx = f64::NAN;
        assert_eq!(c.on_sample(&nan, 135 * MS), Err(Rejected::NonFinite));
        assert_eq!(c.on_sample(&sample(12, 10_000, 0.0), 140 * MS), Err(Rejected::FromTheFuture));
        let e = c.on_sample(&sample(13, 110, 0.0), 140 * MS).unwrap();
        assert_eq!(e.seq, 1, "dropped samples do not consume estimate sequence numbers");
        let s = c.stats();
        assert_eq!((s.duplicates, s.out_of_order, s.non_finite, s.from_the_future, s.published), (1, 1, 1, 1, 2));
        assert_eq!(s.sensor_gaps, 2, "sensor seq 11 and 12 never arrived valid");
    }

    #[test]
    fn a_dropout_is_marked_stale_not_repeated_as_fresh() {
        let mut c = core();
        assert_eq!(c.on_idle(0), None, "nothing to report before the first sample");
        c.on_sample(&sample(0, 100, 0.5), 130 * MS).unwrap();
        assert_eq!(c.on_idle(170 * MS), None, "40 ms of silence is not a dropout yet");
        let s = c.on_idle(181 * MS).expect("stale after 50 ms");
        assert_eq!(s.flags, STALE);
        assert_eq!(s.t_ns, 100 * MS, "the stale estimate keeps its old measurement time");
        assert_eq!(c.on_idle(200 * MS), None, "repeated every 50 ms, not every poll");
        assert!(c.on_idle(232 * MS).is_some());
        let fresh = c.on_sample(&sample(1, 230, 0.5), 260 * MS).unwrap();
        assert_eq!(fresh.flags, VALID);
        assert_eq!(c.on_idle(270 * MS), None);
    }

    proptest! {
        #[test]
        fn published_times_strictly_increase_whatever_arrives(
            samples in proptest::collection::vec((0u64..50, 0u64..400, -10.0..10.0f64, any::<bool>()), 1..200)
        ) {
            let mut c = core();
            let mut last_t = None;
            let mut last_theta: Option<f64> = None;
            for (seq, t, theta, nan) in samples {
                let mut s = sample(seq, t, theta);
                if nan { s.state.y = f64::INFINITY; }
                if let Ok(e) = c.on_sample(&s, 1_000 * MS) {
                    prop_assert!(e.state.is_finite());
                    if let Some(lt) = last_t { prop_assert!(e.t_ns > lt); }
                    if let Some(lth) = last_theta { prop_assert!((e.state.theta - lth).abs() <= PI + 1e-9); }
                    last_t = Some(e.t_ns);
                    last_theta = Some(e.state.theta);
                }
            }
        }
    }
}
