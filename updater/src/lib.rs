//! Optim-FKD updater: turns each control plan into the executor's control queue.
//!
//! A plan's control `i` is meant for `[t(ξ) + i τ, t(ξ) + (i + 1) τ)`, where `t(ξ)` is the measurement time of
//! the state it was planned from. By the time the plan arrives, `γ = now − t(ξ)` has passed (sensor latency,
//! estimation, solve time, IPC): those controls are history. The updater drops the first `γ + ε` of the plan and
//! publishes the rest with **absolute** slot times, replacing the queue the executor had:
//!
//! - slot `j` of the queue holds plan control `k + j` and starts at `t(ξ) − ε + (k + j) τ`, where
//!   `k = ⌊(γ + ε) / τ⌋`: the slot that contains `now` comes first;
//! - `ε` (`[updater] epsilon_s`) shifts every control earlier by a fixed lead. The executor at its deadline `d`
//!   sends the slot that contains `d`, so it writes plan control `i` (planned for `T_i = t(ξ) + i τ`) at a `d`
//!   with `T_i − d` in `(ε − τ, ε]`. Which lead is best depends on how the model's rollout relates to the car's
//!   actuators (the simulated servo lags 0.04 s behind its rate-limited command, `[sim.servo]`; the VESC speed
//!   loop takes its own time, `[sim.esc]`). Measured in the lockstep, figure 8 at 2 m/s, Hausdorff / mean
//!   distance of the first lap (`fkd-eval follow --controllers NAME --paths paths/figure8.csv --speeds 2 --laps 2
//!   --config FILE` with `[updater] epsilon_s` and `[lockstep] latency_s` set in FILE; `--seed 1`, the
//!   bicycle and oracle rows `--seed 3`; runs with measured latency are not reproducible):
//!
//!   | controller | ε = 0.025 | ε = 0.05 | ε = 0.075 |
//!   |---|---|---|---|
//!   | optim-fkd, solve latency 4 ms (what the live optimizer takes) | 0.046 / 0.014 | 0.046 / 0.014 | 0.037 / 0.008 |
//!   | optim-fkd, latency 20 ms (the lockstep default) | 0.043 / 0.015 | 0.034 / 0.007 | 0.034 / 0.007 |
//!   | optim-fkd, measured latency | — | 0.047 / 0.014 | 0.034 / 0.008 |
//!   | optim-bicycle, 20 ms | 0.058 / 0.019 | 0.044 / 0.023 | 0.044 / 0.023 |
//!   | optim-oracle, 20 ms | 0.012 / 0.002 | 0.022 / 0.005 | 0.022 / 0.005 |
//!
//!   The shipped FKD (and the bicycle, which ignores the lag) want the control written about one period
//!   ahead of `T_i`: ε = 1.5 τ = 0.075 s centres `T_i − d` on τ, and is best at every latency. (With ε = τ the
//!   window is `(0, τ]`, which at the live solve latency of ~4 ms mostly falls near 0; that is what kept the live
//!   run 0.04–0.05 m off the path while the lockstep, charged 20 ms, drove 0.034 m.) The oracle rolls out the
//!   simulator itself, lag included, and is best with no lead (ε ≤ τ / 2). The default is 0.075 s: what the
//!   shipped model needs; set it per run for another model (`fkd-eval --config`).
//!
//! A plan whose remaining controls are fewer than `min_remaining` (it is too old: the optimizer is stuck or
//! far behind), is not finite, or is older than the last one forwarded, is dropped and counted; the executor
//! then runs out its current queue and its watchdog brakes.

use fkd_common::clock::s_to_ns;
use fkd_common::producer::{Admission, ProducerGate, ProducerId};
use fkd_common::{queue_source, ControlPlan, ControlQueue, MAX_STEPS};
use serde::Deserialize;

/// `[updater]`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UpdaterConfig {
    /// Fixed lead ε [s] (module docs).
    pub epsilon_s: f64,
    /// A plan with fewer controls left after the drop is not forwarded.
    pub min_remaining: u32,
    /// One optimizer at a time: another publisher's plans are ignored until the followed one has been
    /// silent for this long [s] (`fkd_common::producer`).
    pub handover_s: f64,
}

#[derive(Debug, thiserror::Error)]
#[error("updater parameter `{key}` = {value}: expected {expected}")]
pub struct UpdaterParamError {
    pub key: &'static str,
    pub value: f64,
    pub expected: &'static str,
}

impl UpdaterConfig {
    pub fn validate(&self) -> Result<(), UpdaterParamError> {
        if !(self.epsilon_s.is_finite() && (0.0..=1.0).contains(&self.epsilon_s)) {
            return Err(UpdaterParamError {
                key: "updater.epsilon_s",
                value: self.epsilon_s,
                expected: "a number of seconds in [0, 1]",
            });
        }
        if !(self.handover_s.is_finite() && self.handover_s > 0.0) {
            return Err(UpdaterParamError {
                key: "updater.handover_s",
                value: self.handover_s,
                expected: "a number of seconds > 0",
            });
        }
        if self.min_remaining == 0 || self.min_remaining as usize > MAX_STEPS {
            return Err(UpdaterParamError {
                key: "updater.min_remaining",
                value: self.min_remaining as f64,
                expected: "an integer in [1, 100]",
            });
        }
        Ok(())
    }
}

impl Default for UpdaterConfig {
    fn default() -> Self {
        Self { epsilon_s: 0.0, min_remaining: 1, handover_s: 0.3 }
    }
}

/// A plan whose origin lies further than this ahead of the updater's clock is dropped, and it does not move
/// the out-of-order mark: an origin is a measurement time, so on one clock it is never in the future. A single
/// plan stamped 5 s ahead (scripts/chaos, `rogue-plan` `future`) otherwise made every real plan "out of
/// order" for 5 s: the car stood for 6.4 s. As `[estimator].max_future_s` for samples.
pub const MAX_FUTURE_NS: u64 = 500_000_000;

/// Why a plan was not forwarded.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Dropped {
    #[error("plan {seq} is malformed (len {len}, dt {dt_ns} ns)")]
    Malformed { seq: u64, len: u32, dt_ns: u64 },
    #[error("plan {seq} holds a non-finite control at step {step}")]
    NonFinite { seq: u64, step: usize },
    #[error(
        "plan {seq} starts {ahead_ms:.0} ms in the future (at most 500 ms allowed): clocks apart, or a bad producer"
    )]
    Future { seq: u64, ahead_ms: f64 },
    #[error("plan {seq} starts at {t_origin_ns} ns, before the last forwarded plan's origin")]
    OutOfOrder { seq: u64, t_origin_ns: u64 },
    #[error("plan {seq} is {age_ms:.1} ms old: {remaining} controls left, at least {min} needed")]
    TooOld { seq: u64, age_ms: f64, remaining: usize, min: u32 },
}

/// Counters of the updater.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct UpdaterStats {
    pub forwarded: u64,
    pub dropped: u64,
    /// Plans of another publisher than the followed one.
    pub ignored: u64,
    /// The last forwarded plan's γ [s] and the number of controls dropped from it.
    pub last_gamma_s: f64,
    pub last_skipped: usize,
}

/// The updater's pure core.
#[derive(Debug, Clone)]
pub struct UpdaterCore {
    epsilon_ns: u64,
    min_remaining: u32,
    seq: u64,
    last_origin_ns: Option<u64>,
    stats: UpdaterStats,
    gate: ProducerGate,
}

impl UpdaterCore {
    pub fn new(cfg: &UpdaterConfig) -> Self {
        Self {
            epsilon_ns: s_to_ns(cfg.epsilon_s),
            min_remaining: cfg.min_remaining,
            seq: 0,
            last_origin_ns: None,
            stats: UpdaterStats::default(),
            gate: ProducerGate::new(s_to_ns(cfg.handover_s)),
        }
    }

    /// Whether a plan of publisher `from`, received at `now_ns`, is to be used: one optimizer at a time
    /// (`fkd_common::producer`). A take-over restarts the out-of-order mark: the order is per producer.
    pub fn admit(&mut self, from: ProducerId, now_ns: u64) -> Admission {
        let a = self.gate.admit(from, 0, now_ns);
        if matches!(a, Admission::TakeOver { .. }) {
            self.last_origin_ns = None;
        }
        a
    }

    pub fn stats(&self) -> UpdaterStats {
        UpdaterStats { ignored: self.gate.ignored(), ..self.stats }
    }

    /// The queue for `plan`, received at `now_ns` (module docs), or why there is none. `plan_pub_ns` is the
    /// plan's publish time (`t_pub_ns`), recorded as the queue's provenance.
    pub fn on_plan(&mut self, plan: &ControlPlan, now_ns: u64) -> Result<ControlQueue, Dropped> {
        let r = self.queue_of(plan, now_ns);
        match &r {
            Ok(_) => self.stats.forwarded += 1,
            Err(_) => self.stats.dropped += 1,
        }
        r
    }

    fn queue_of(&mut self, plan: &ControlPlan, now_ns: u64) -> Result<ControlQueue, Dropped> {
        let len = plan.len as usize;
        if len == 0 || len > MAX_STEPS || plan.dt_ns == 0 {
            return Err(Dropped::Malformed { seq: plan.seq, len: plan.len, dt_ns: plan.dt_ns });
        }
        if let Some(step) = plan.controls[..len].iter().position(|c| !c.is_finite()) {
            return Err(Dropped::NonFinite { seq: plan.seq, step });
        }
        if plan.t_origin_ns > now_ns.saturating_add(MAX_FUTURE_NS) {
            return Err(Dropped::Future { seq: plan.seq, ahead_ms: (plan.t_origin_ns - now_ns) as f64 * 1e-6 });
        }
        if self.last_origin_ns.is_some_and(|t| plan.t_origin_ns < t) {
            return Err(Dropped::OutOfOrder { seq: plan.seq, t_origin_ns: plan.t_origin_ns });
        }
        // Slot times are relative to t(ξ) − ε; before it (a plan from the future, clocks apart) nothing is dropped.
        let base = plan.t_origin_ns.saturating_sub(self.epsilon_ns);
        let skip = (now_ns.saturating_sub(base) / plan.dt_ns) as usize;
        let remaining = len.saturating_sub(skip);
        if remaining < self.min_remaining as usize {
            return Err(Dropped::TooOld {
                seq: plan.seq,
                age_ms: now_ns.saturating_sub(plan.t_origin_ns) as f64 * 1e-6,
                remaining,
                min: self.min_remaining,
            });
        }
        self.last_origin_ns = Some(plan.t_origin_ns);
        self.seq += 1;
        self.stats.last_gamma_s = now_ns.saturating_sub(plan.t_origin_ns) as f64 * 1e-9;
        self.stats.last_skipped = skip;
        let mut q = ControlQueue {
            seq: self.seq,
            t_pub_ns: now_ns,
            src_seq: plan.seq,
            src_t_ns: plan.t_pub_ns,
            t_start_ns: base + skip as u64 * plan.dt_ns,
            dt_ns: plan.dt_ns,
            len: remaining as u32,
            source: queue_source::AUTONOMY,
            ..Default::default()
        };
        q.controls[..remaining].copy_from_slice(&plan.controls[skip..len]);
        Ok(q)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_common::Control;
    use proptest::prelude::*;

    const TAU: u64 = 50_000_000;

    fn plan(seq: u64, t_origin_ns: u64, len: usize) -> ControlPlan {
        let mut p = ControlPlan {
            seq,
            t_pub_ns: t_origin_ns + 1,
            t_origin_ns,
            dt_ns: TAU,
            len: len as u32,
            ..Default::default()
        };
        for i in 0..len {
            p.controls[i] = Control { v: i as f64, omega: -(i as f64) };
        }
        p
    }

    #[test]
    fn drops_the_elapsed_controls_and_keeps_absolute_times() {
        let mut u = UpdaterCore::new(&UpdaterConfig::default());
        // 70 ms after t(xi): control 0 is over, control 1 (50..100 ms) is current.
        let q = u.on_plan(&plan(3, 1_000_000_000, 20), 1_070_000_000).unwrap();
        assert_eq!(q.t_start_ns, 1_050_000_000);
        assert_eq!(q.len, 19);
        assert_eq!(q.controls[0].v, 1.0);
        assert_eq!((q.src_seq, q.src_t_ns, q.t_pub_ns), (3, 1_000_000_001, 1_070_000_000));
        assert_eq!(q.slot_at(1_070_000_000), Some((1_050_000_000, Control { v: 1.0, omega: -1.0 })));
        assert_eq!(q.t_end_ns(), 1_000_000_000 + 20 * TAU);
        assert!((u.stats().last_gamma_s - 0.07).abs() < 1e-12);
    }

    #[test]
    fn plans_of_a_second_optimizer_are_ignored_and_a_restarted_one_takes_over() {
        let mut u = UpdaterCore::new(&UpdaterConfig::default());
        let t0 = 1_000_000_000;
        assert!(u.admit(1, t0).accepted());
        assert!(u.on_plan(&plan(1, t0 + 100_000_000, 20), t0 + 110_000_000).is_ok());
        assert_eq!(u.admit(2, t0 + 120_000_000), Admission::Ignore { followed: 1 });
        assert_eq!(u.stats().ignored, 1);
        // Publisher 1 is killed; its successor's first plan starts earlier than the last one forwarded
        // (it planned from an older estimate) and is forwarded all the same: the order is per producer.
        assert_eq!(u.admit(3, t0 + 500_000_000), Admission::TakeOver { previous: Some(1), preempted: false });
        let q = u.on_plan(&plan(1, t0 + 90_000_000, 20), t0 + 500_000_000).unwrap();
        assert_eq!(q.source, queue_source::AUTONOMY);
    }

    #[test]
    fn epsilon_leads_every_control() {
        let mut u = UpdaterCore::new(&UpdaterConfig { epsilon_s: 0.03, min_remaining: 1, ..Default::default() });
        // gamma + eps = 100 ms: two controls over; slot times 30 ms early.
        let q = u.on_plan(&plan(1, 1_000_000_000, 20), 1_070_000_000).unwrap();
        assert_eq!(q.t_start_ns, 1_000_000_000 - 30_000_000 + 2 * TAU);
        assert_eq!(q.controls[0].v, 2.0);
        assert_eq!(q.len, 18);
    }

    #[test]
    fn rejects_old_malformed_non_finite_and_out_of_order_plans() {
        let mut u = UpdaterCore::new(&UpdaterConfig { epsilon_s: 0.0, min_remaining: 4, ..Default::default() });
        assert!(matches!(
            u.on_plan(&plan(1, 1_000_000_000, 20), 1_000_000_000 + 17 * TAU),
            Err(Dropped::TooOld { remaining: 3, .. })
        ));
        assert!(u.on_plan(&plan(2, 1_000_000_000, 20), 1_000_000_000 + 16 * TAU).is_ok());
        assert!(matches!(u.on_plan(&plan(3, 999_000_000, 20), 1_000_000_000), Err(Dropped::OutOfOrder { .. })));
        let mut p = plan(4, 2_000_000_000, 20);
        p.controls[5].omega = f64::NAN;
        assert_eq!(u.on_plan(&p, 2_000_000_000), Err(Dropped::NonFinite { seq: 4, step: 5 }));
        assert!(matches!(u.on_plan(&plan(5, 2_000_000_000, 0), 2_000_000_000), Err(Dropped::Malformed { .. })));
        let mut p = plan(6, 2_000_000_000, 20);
        p.len = 1000;
        assert!(matches!(u.on_plan(&p, 2_000_000_000), Err(Dropped::Malformed { .. })));
        assert_eq!(u.stats().forwarded, 1);
        assert_eq!(u.stats().dropped, 5);
    }

    #[test]
    fn a_plan_from_the_future_is_dropped_and_does_not_block_the_real_ones() {
        let mut u = UpdaterCore::new(&UpdaterConfig { epsilon_s: 0.0, min_remaining: 1, ..Default::default() });
        let now = 10_000_000_000;
        assert!(matches!(u.on_plan(&plan(1, now + 5_000_000_000, 20), now), Err(Dropped::Future { seq: 1, .. })));
        // The real plan after it is not "out of order".
        assert!(u.on_plan(&plan(2, now - 20_000_000, 20), now).is_ok());
        // Up to MAX_FUTURE_NS ahead is still taken (clocks a little apart).
        assert!(u.on_plan(&plan(3, now + MAX_FUTURE_NS, 20), now).is_ok());
    }

    #[test]
    fn config_errors_name_the_key() {
        let e = UpdaterConfig { epsilon_s: -0.1, min_remaining: 1, ..Default::default() }.validate().unwrap_err();
        assert!(e.to_string().contains("updater.epsilon_s"), "{e}");
        let e = UpdaterConfig { epsilon_s: 0.0, min_remaining: 0, ..Default::default() }.validate().unwrap_err();
        assert!(e.to_string().contains("updater.min_remaining"), "{e}");
    }

    proptest! {
        /// Whatever the delay, the queue's slot at `now` holds the plan control meant for `now + eps`.
        #[test]
        fn current_slot_is_the_plan_control_for_now(gamma_ms in 0u64..900, eps_ms in 0u64..100, len in 1usize..=100) {
            let eps = eps_ms as f64 * 1e-3;
            let mut u = UpdaterCore::new(&UpdaterConfig { epsilon_s: eps, min_remaining: 1, ..Default::default() });
            let t0 = 5_000_000_000u64;
            let now = t0 + gamma_ms * 1_000_000;
            let want = ((gamma_ms + eps_ms) * 1_000_000 / TAU) as usize;
            match u.on_plan(&plan(1, t0, len), now) {
                Ok(q) => {
                    prop_assert!(want < len);
                    let (_, c) = q.slot_at(now).expect("a slot for now");
                    prop_assert_eq!(c.v, want as f64);
                    prop_assert_eq!(q.t_end_ns(), t0 - eps_ms * 1_000_000 + len as u64 * TAU);
                }
                Err(Dropped::TooOld { .. }) => prop_assert!(want >= len),
                Err(e) => prop_assert!(false, "{}", e),
            }
        }
    }
}
