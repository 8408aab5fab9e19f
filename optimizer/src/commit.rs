//! What the car executes before a new plan can take over: the **committed** controls of a plan.
//!
//! A plan starts at its origin state ξ, measured at `t(ξ)`. By the time it reaches the executor (`t(ξ)` +
//! sensor latency + estimation + solve + the hops), the car has been driven for a while by the controls the
//! executor already sent, and until the new queue arrives it keeps sending the old queue's slots. A planner
//! that optimizes those first steps as if they were free predicts from a state the car is not in, and puts its
//! corrections where they are never executed (the updater drops them): with a long latency and a slow servo
//! the car weaves (issue 13). [`Commitment`] tells the planner what those steps really are, from what the car
//! did: the `actuation` stream (the controls the executor sent, after its limits) and the queue in force.
//!
//! **Which control is in force at a step.** The training data labels step `i` (from `t_i` to `t_{i+1}`) with the
//! newest actuation sent at or before `t_i` (`fkd_learn::dataset`). The executor sends one control per period,
//! at send times `s_j` (its phase is read off the newest actuation). So for `T_i = t(ξ) + i τ`:
//! - `T_i` at or before the newest actuation: the actuation in force at `T_i` (history);
//! - later, with `s` the newest send time at or before `T_i`: if `s` is before the new plan can reach the
//!   executor (`t_arrive`), the old queue's slot at that period's deadline (the executor's own rule, before
//!   its rate limits), else the step is free: the new plan decides it. The committed steps end there.
//!
//! The planner then optimizes the steps after the committed ones; with the updater's lead ε = τ the executor
//! sends plan control `i` in the period before `T_i`, so it is in force at `T_i` exactly as in the data.
//!
//! Nothing is committed when the actuation stream is not recent (executor not running, braking watchdog, or
//! the first plan): the planner then optimizes every step, as before.

use fkd_common::{actuation_mode, Actuation, Control, ControlQueue, MAX_STEPS};

use crate::HISTORY;

/// Actuations kept (at 20 Hz: 3.2 s, more than any latency a plan could have).
const KEPT: usize = 64;

/// The committed controls of the next plan, from the executor's recent actuations and its queue.
#[derive(Debug, Clone)]
pub struct Commitment {
    tau_ns: u64,
    /// The newest actuations, oldest first: (write time, deadline, control in force after it).
    acts: Vec<(u64, u64, Control)>,
    queue: Option<Box<ControlQueue>>,
    /// An actuation older than this at the plan's origin: nothing is committed.
    max_age_ns: u64,
}

impl Commitment {
    /// For a plan step `tau_ns`; actuations older than `max_age_ns` at the origin time commit nothing.
    pub fn new(tau_ns: u64, max_age_ns: u64) -> Self {
        Self { tau_ns: tau_ns.max(1), acts: Vec::with_capacity(KEPT), queue: None, max_age_ns }
    }

    /// An executor actuation (`BRAKE` counts as the zero control, as in the training data).
    pub fn on_actuation(&mut self, a: &Actuation) {
        let c = if a.mode == actuation_mode::BRAKE { Control::default() } else { a.control };
        if !c.is_finite() {
            return;
        }
        if let Some(&(t_last, _, _)) = self.acts.last() {
            if a.t_ns <= t_last {
                return;
            }
        }
        if self.acts.len() == KEPT {
            self.acts.remove(0);
        }
        self.acts.push((a.t_ns, a.t_deadline_ns, c));
    }

    /// The queue the executor follows now (the newest published).
    pub fn on_queue(&mut self, q: &ControlQueue) {
        match &mut self.queue {
            Some(b) => **b = *q,
            None => self.queue = Some(Box::new(*q)),
        }
    }

    /// Forgets everything (a new run).
    pub fn reset(&mut self) {
        self.acts.clear();
        self.queue = None;
    }

    /// The controls in force over the 10 steps before the origin: `out[j]` at `t(ξ) - (HISTORY - j) τ` (the
    /// dataset's rule: the newest actuation sent at or before it). `false` (and `out` unspecified) when the
    /// newest actuation is older than the age limit at the origin or the kept ones do not reach back that far.
    pub fn past(&self, t_origin_ns: u64, out: &mut [Control; HISTORY]) -> bool {
        let Some(&(t_last, _, _)) = self.acts.last() else { return false };
        if t_last + self.max_age_ns < t_origin_ns {
            return false;
        }
        for (j, o) in out.iter_mut().enumerate() {
            let Some(t) = t_origin_ns.checked_sub((HISTORY - j) as u64 * self.tau_ns) else { return false };
            match self.acts.iter().rev().find(|(ta, _, _)| *ta <= t) {
                Some(&(_, _, c)) => *o = c,
                None => return false,
            }
        }
        true
    }

    /// Fills `out` (cleared first) with the controls in force at `t(ξ) + i τ` for the steps a plan with origin
    /// `t_origin_ns` reaching the executor at `t_arrive_ns` cannot set (module docs); at most `max` of them.
    pub fn committed(&self, t_origin_ns: u64, t_arrive_ns: u64, max: usize, out: &mut Vec<Control>) {
        out.clear();
        let Some(&(t_last, d_last, last)) = self.acts.last() else { return };
        if t_last + self.max_age_ns < t_origin_ns {
            return;
        }
        // The actuation in force at t: the newest written at or before it.
        let in_force = |t: u64| self.acts.iter().rev().find(|(ta, _, _)| *ta <= t).map(|&(_, _, c)| c);
        // The executor writes each period this long after its deadline.
        let write_lag = t_last.saturating_sub(d_last);
        for i in 0..max.min(MAX_STEPS) {
            let t = t_origin_ns + i as u64 * self.tau_ns;
            let periods = t.saturating_sub(t_last) / self.tau_ns;
            let c = if periods == 0 {
                // Written already (the newest write at or before t).
                match in_force(t) {
                    Some(c) => c,
                    None => break, // before the actuations kept: unknown, leave it to the planner
                }
            } else {
                let send = t_last + periods * self.tau_ns;
                if send >= t_arrive_ns {
                    break;
                }
                let deadline = send - write_lag;
                match self.queue.as_ref() {
                    Some(q) if deadline < q.t_start_ns => last,
                    Some(q) => match q.slot_at(deadline) {
                        Some((_, c)) if c.is_finite() => c,
                        // The old queue has run out, or its slot is not finite (the executor never sends
                        // one): the executor's watchdog holds the car (brakes).
                        _ => Control::default(),
                    },
                    None => Control::default(),
                }
            };
            out.push(c);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TAU: u64 = 50_000_000;

    fn act(t_deadline: u64, v: f64) -> Actuation {
        Actuation {
            t_ns: t_deadline + 100_000,
            t_deadline_ns: t_deadline,
            control: Control { v, omega: 0.1 * v },
            mode: actuation_mode::DRIVE,
            ..Default::default()
        }
    }

    fn queue(t_start: u64, vs: &[f64]) -> ControlQueue {
        let mut q = ControlQueue { t_start_ns: t_start, dt_ns: TAU, len: vs.len() as u32, ..Default::default() };
        for (c, v) in q.controls.iter_mut().zip(vs) {
            *c = Control { v: *v, omega: 0.0 };
        }
        q
    }

    #[test]
    fn past_steps_come_from_the_actuations_and_future_ones_from_the_queue_until_the_plan_arrives() {
        let mut c = Commitment::new(TAU, 200_000_000);
        // Deadlines every 50 ms from 1.000 s; speeds 1, 2, 3, 4 (written 0.1 ms after each deadline).
        for (j, v) in [1.0, 2.0, 3.0, 4.0].iter().enumerate() {
            c.on_actuation(&act(1_000_000_000 + j as u64 * TAU, *v));
        }
        // The queue in force: slots of 50 ms from 1.140 s with speeds 10, 11, 12, ...
        c.on_queue(&queue(1_140_000_000, &[10.0, 11.0, 12.0, 13.0, 14.0, 15.0]));
        let mut out = Vec::new();
        // Origin 1.060 s (between the 2nd and 3rd write); the plan reaches the executor at 1.270 s.
        c.committed(1_060_000_000, 1_270_000_000, 20, &mut out);
        let v: Vec<f64> = out.iter().map(|c| c.v).collect();
        // t = 1.060 -> written 1.050: 2; 1.110 -> 1.100: 3; 1.160 -> 1.150: 4 (the last one written);
        // 1.210 -> sent 1.2001 at deadline 1.200 (before 1.270): the queue slot [1.190, 1.240): 11;
        // 1.260 -> sent 1.2501 (before 1.270): slot [1.240, 1.290): 12; 1.310 -> sent 1.3001 >= 1.270: free.
        assert_eq!(v, vec![2.0, 3.0, 4.0, 11.0, 12.0]);
        // At most `max`.
        c.committed(1_060_000_000, 1_270_000_000, 2, &mut out);
        assert_eq!(out.len(), 2);
    }

    #[test]
    fn the_past_controls_are_those_in_force_over_the_ten_steps_before_the_origin() {
        let mut c = Commitment::new(TAU, 200_000_000);
        let mut past = [Control::default(); HISTORY];
        assert!(!c.past(2_000_000_000, &mut past), "no actuation yet");
        // Speeds 1..=14 written 0.1 ms after deadlines 1.000, 1.050, ... 1.650 s.
        for j in 0..14 {
            c.on_actuation(&act(1_000_000_000 + j as u64 * TAU, (j + 1) as f64));
        }
        // Origin 1.620 s: step j starts at 1.620 - (10 - j) 0.05 = 1.120 + 0.05 j, in force: the write at or
        // before it, i.e. deadline 1.100 + 0.05 j (speed 3 + j).
        assert!(c.past(1_620_000_000, &mut past));
        let v: Vec<f64> = past.iter().map(|c| c.v).collect();
        assert_eq!(v, (3..=12).map(|v| v as f64).collect::<Vec<_>>());
        // Reaching back before the first write kept, or a stale stream: unknown.
        assert!(!c.past(1_400_000_000, &mut past));
        assert!(!c.past(2_000_000_000, &mut past), "the newest actuation is 0.35 s old at the origin");
    }

    #[test]
    fn nothing_is_committed_without_recent_actuations_and_a_run_out_queue_means_braking() {
        let mut c = Commitment::new(TAU, 200_000_000);
        let mut out = vec![Control::default(); 3];
        c.committed(1_000_000_000, 1_100_000_000, 20, &mut out);
        assert!(out.is_empty(), "no actuation yet");
        c.on_actuation(&act(1_000_000_000, 2.0));
        c.committed(1_500_000_000, 1_600_000_000, 20, &mut out);
        assert!(out.is_empty(), "the newest actuation is 0.5 s old");
        // Origin before every kept actuation: unknown, nothing committed.
        c.committed(900_000_000, 1_200_000_000, 20, &mut out);
        assert!(out.is_empty());
        // No queue: the steps after the last write are the watchdog's zero control.
        c.committed(1_000_200_000, 1_120_000_000, 20, &mut out);
        assert_eq!(out.len(), 3);
        assert_eq!(out[0].v, 2.0);
        assert_eq!(out[1], Control::default());
        // A braking period counts as the zero control; an older or repeated actuation is ignored.
        let mut b = act(1_050_000_000, 3.0);
        b.mode = actuation_mode::BRAKE;
        c.on_actuation(&b);
        c.on_actuation(&act(1_010_000_000, 9.0));
        c.committed(1_060_000_000, 1_061_000_000, 20, &mut out);
        assert_eq!(out, vec![Control::default()]);
    }

    #[test]
    fn a_queue_with_non_finite_controls_commits_the_watchdog_not_its_nans() {
        // A second publisher's queue of NaN controls (scripts/chaos, rogue-queue nan): the executor never sends
        // them; a committed NaN would make every rollout of the next plans non-finite (no plan for as long as
        // that queue is in force: 6 s measured before this rule).
        let mut c = Commitment::new(TAU, 200_000_000);
        c.on_actuation(&act(1_000_000_000, 2.0));
        c.on_queue(&queue(1_000_000_000, &[f64::NAN, f64::NAN, f64::NAN, f64::NAN]));
        let mut out = Vec::new();
        c.committed(1_001_000_000, 1_160_000_000, 20, &mut out);
        assert_eq!(out.len(), 4);
        assert!(out.iter().all(|c| c.is_finite()), "{out:?}");
        assert_eq!(out[1..], [Control::default(); 3]);
    }

    #[test]
    fn an_origin_just_after_the_last_write_keeps_that_write_even_when_the_queue_starts_later() {
        let mut c = Commitment::new(TAU, 200_000_000);
        c.on_actuation(&act(1_000_000_000, 2.0));
        // The newest queue was published after the last write and starts after it.
        c.on_queue(&queue(1_020_000_000, &[5.0, 6.0, 7.0]));
        let mut out = Vec::new();
        c.committed(1_001_000_000, 1_120_000_000, 20, &mut out);
        // 1.001: the write of 1.0001 (2); 1.051 -> sent 1.0501 at deadline 1.050: slot [1.020, 1.070): 5;
        // 1.101 -> sent 1.1001 at 1.100: slot [1.070, 1.120): 6; 1.151 -> 1.1501 >= 1.120: free.
        assert_eq!(out.iter().map(|c| c.v).collect::<Vec<_>>(), vec![2.0, 5.0, 6.0]);
        // A deadline before the queue's start: the last write is still in force.
        c.on_queue(&queue(1_200_000_000, &[5.0]));
        c.committed(1_001_000_000, 1_100_000_000, 20, &mut out);
        assert_eq!(out.iter().map(|c| c.v).collect::<Vec<_>>(), vec![2.0, 2.0]);
    }
}
