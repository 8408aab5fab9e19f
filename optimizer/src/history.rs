//! The state history a planner starts from: the newest valid estimates, resampled at τ so that the last
//! sample is the newest estimate itself (the origin state ξ, at its measurement time), the way the dataset
//! resamples recordings for training (linear interpolation between estimates; θ is continuous).

use fkd_common::estimate_flags::{STALE, VALID};
use fkd_common::{State, StateEstimate};

use crate::HISTORY;

/// Why no history can be formed.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum HistoryError {
    #[error("no valid state estimate yet")]
    Empty,
    #[error("only {have_ms:.0} ms of state history, {need_ms:.0} ms needed")]
    TooShort { have_ms: f64, need_ms: f64 },
    #[error("the state history has a {gap_ms:.0} ms gap (at most {max_ms:.0} ms allowed)")]
    Gap { gap_ms: f64, max_ms: f64 },
}

/// A fixed-capacity ring of the newest valid, fresh estimates (no allocation after [`StateHistory::new`]).
#[derive(Debug, Clone)]
pub struct StateHistory {
    ring: Vec<(u64, State)>,
    head: usize,
    len: usize,
    max_gap_ns: u64,
}

impl StateHistory {
    /// Keeps the newest `capacity` estimates; two consecutive estimates further apart than `max_gap_ns`
    /// break the history (the planner waits until it is whole again).
    pub fn new(capacity: usize, max_gap_ns: u64) -> Self {
        Self { ring: vec![(0, State::default()); capacity.max(2)], head: 0, len: 0, max_gap_ns }
    }

    pub fn clear(&mut self) {
        self.len = 0;
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The newest estimate's time and state.
    pub fn newest(&self) -> Option<(u64, State)> {
        (self.len > 0).then(|| self.get(self.len - 1))
    }

    /// `i`-th oldest kept estimate.
    fn get(&self, i: usize) -> (u64, State) {
        let cap = self.ring.len();
        self.ring[(self.head + cap - self.len + i) % cap]
    }

    /// Adds an estimate; stale, invalid, non-finite, older or duplicate ones are ignored (returns whether it
    /// was kept).
    pub fn push(&mut self, e: &StateEstimate) -> bool {
        if e.flags & VALID == 0 || e.flags & STALE != 0 || !e.state.to_array().iter().all(|v| v.is_finite()) {
            return false;
        }
        if self.newest().is_some_and(|(t, _)| e.t_ns <= t) {
            return false;
        }
        let cap = self.ring.len();
        self.ring[self.head] = (e.t_ns, e.state);
        self.head = (self.head + 1) % cap;
        self.len = (self.len + 1).min(cap);
        true
    }

    /// Writes the [`HISTORY`] states at `t0 − (HISTORY − 1 − k) τ`, `k = 0..HISTORY`, where `t0` is the newest
    /// estimate's time, and returns `t0`.
    pub fn resample(&self, tau_ns: u64, out: &mut [State; HISTORY]) -> Result<u64, HistoryError> {
        self.resample_into(tau_ns, out)
    }

    /// As [`StateHistory::resample`], for any number of states: `out[k]` at `t0 − (out.len() − 1 − k) τ`.
    pub fn resample_into(&self, tau_ns: u64, out: &mut [State]) -> Result<u64, HistoryError> {
        let (t0, _) = self.newest().ok_or(HistoryError::Empty)?;
        let span = (out.len().max(1) as u64 - 1) * tau_ns;
        let (oldest, _) = self.get(0);
        if t0 - oldest < span {
            return Err(HistoryError::TooShort { have_ms: (t0 - oldest) as f64 * 1e-6, need_ms: span as f64 * 1e-6 });
        }
        let start = t0 - span;
        // Index of the newest estimate at or before `start`, then walk forward.
        let mut i = (0..self.len).rev().find(|&i| self.get(i).0 <= start).unwrap_or(0);
        for (k, slot) in out.iter_mut().enumerate() {
            let t = start + k as u64 * tau_ns;
            while i + 1 < self.len && self.get(i + 1).0 <= t {
                i += 1;
            }
            let (ta, a) = self.get(i);
            if i + 1 == self.len || ta == t {
                *slot = a;
                continue;
            }
            let (tb, b) = self.get(i + 1);
            if tb - ta > self.max_gap_ns {
                return Err(HistoryError::Gap {
                    gap_ms: (tb - ta) as f64 * 1e-6,
                    max_ms: self.max_gap_ns as f64 * 1e-6,
                });
            }
            let w = (t - ta) as f64 / (tb - ta) as f64;
            let (a, b) = (a.to_array(), b.to_array());
            *slot = State::from_array(std::array::from_fn(|d| a[d] + w * (b[d] - a[d])));
        }
        Ok(t0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn est(t_ms: u64, x: f64) -> StateEstimate {
        StateEstimate {
            t_ns: t_ms * MS,
            state: State { x, y: 2.0 * x, theta: 0.1 * x, vx: 1.0, vy: 0.0, omega: 0.0 },
            flags: VALID,
            ..Default::default()
        }
    }

    #[test]
    fn resamples_at_tau_ending_at_the_newest_estimate() {
        let mut h = StateHistory::new(256, 100 * MS);
        // 200 Hz, x = t in seconds; the newest is at 1003 ms (not on the 50 ms grid).
        for k in 0..=200 {
            let t = 3 + 5 * k;
            assert!(h.push(&est(t, t as f64 * 1e-3)));
        }
        let mut out = [State::default(); HISTORY];
        let t0 = h.resample(50 * MS, &mut out).unwrap();
        assert_eq!(t0, 1003 * MS);
        for (k, s) in out.iter().enumerate() {
            let t = 1.003 - 0.05 * (HISTORY - 1 - k) as f64;
            assert!((s.x - t).abs() < 1e-12 && (s.y - 2.0 * t).abs() < 1e-12, "{k}: {s:?}");
        }
    }

    #[test]
    fn refuses_short_broken_or_empty_histories_and_ignores_bad_estimates() {
        let mut h = StateHistory::new(256, 30 * MS);
        let mut out = [State::default(); HISTORY];
        assert_eq!(h.resample(50 * MS, &mut out), Err(HistoryError::Empty));
        for k in 0..40 {
            h.push(&est(5 * k, 0.0));
        }
        assert!(matches!(h.resample(50 * MS, &mut out), Err(HistoryError::TooShort { .. })));
        for k in 40..100 {
            h.push(&est(5 * k, 0.0));
        }
        assert!(h.resample(50 * MS, &mut out).is_ok());
        // A 100 ms dropout inside the last 450 ms.
        h.push(&est(600, 0.0));
        for k in 0..20 {
            h.push(&est(605 + 5 * k, 0.0));
        }
        assert!(matches!(h.resample(50 * MS, &mut out), Err(HistoryError::Gap { .. })));
        let mut stale = est(2000, 0.0);
        stale.flags |= STALE;
        assert!(!h.push(&stale));
        assert!(!h.push(&est(10, 0.0)), "older than the newest");
        let mut nan = est(3000, 0.0);
        nan.state.vx = f64::NAN;
        assert!(!h.push(&nan));
        // Capacity: the oldest fall out.
        let mut h = StateHistory::new(4, 100 * MS);
        for k in 0..10 {
            h.push(&est(k, k as f64));
        }
        assert_eq!(h.len(), 4);
        assert_eq!(h.get(0).0, 6 * MS);
    }
}
