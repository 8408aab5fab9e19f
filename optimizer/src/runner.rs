//! Small pieces the optimizer process and the lockstep run share around a planner: counting laps, and
//! keeping solve times without allocating.

use fkd_common::geometry::{Localizer, Path};
use fkd_common::State;

/// Counts laps of progress along a path from the first state it sees.
#[derive(Debug, Clone)]
pub struct LapWatch {
    path: Path,
    localizer: Localizer,
    laps: u32,
    start: Option<f64>,
    progress: f64,
}

impl LapWatch {
    pub fn new(path: Path, laps: u32) -> Self {
        Self { path, localizer: Localizer::new(0.5, 1.5), laps, start: None, progress: 0.0 }
    }

    /// Progress since the first state [m].
    pub fn progress(&self) -> f64 {
        self.progress
    }

    /// Feeds the newest state; true once `laps` path lengths of progress are driven (an open path: its end).
    pub fn update(&mut self, s: &State) -> bool {
        let p = self.localizer.locate(&self.path, s.x, s.y, s.theta).progress;
        let start = *self.start.get_or_insert(p);
        self.progress = p - start;
        let target =
            if self.path.closed { self.laps as f64 * self.path.length } else { self.path.length - start - 0.05 };
        self.progress >= target
    }
}

/// The last [`SolveTimes::CAPACITY`] solve times.
#[derive(Debug, Clone)]
pub struct SolveTimes {
    ring: Box<[u64; Self::CAPACITY]>,
    n: usize,
}

impl SolveTimes {
    pub const CAPACITY: usize = 4096;

    pub fn new() -> Self {
        Self { ring: Box::new([0; Self::CAPACITY]), n: 0 }
    }

    pub fn push(&mut self, ns: u64) {
        self.ring[self.n % Self::CAPACITY] = ns;
        self.n += 1;
    }

    /// The longest of the last `k` solve times [ns] (0 when none): what the next solve is expected to take at
    /// most, for the committed controls' arrival time.
    pub fn recent_max_ns(&self, k: usize) -> u64 {
        let m = self.len().min(k);
        (1..=m).map(|j| self.ring[(self.n - j) % Self::CAPACITY]).max().unwrap_or(0)
    }

    /// Solve times kept.
    pub fn len(&self) -> usize {
        self.n.min(Self::CAPACITY)
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// p50, p99 and max [ms] of the kept times (NaN when none).
    pub fn summary_ms(&self) -> (f64, f64, f64) {
        let mut v: Vec<u64> = self.ring[..self.len()].to_vec();
        if v.is_empty() {
            return (f64::NAN, f64::NAN, f64::NAN);
        }
        v.sort_unstable();
        let q = |f: f64| v[((v.len() - 1) as f64 * f).round() as usize] as f64 * 1e-6;
        (q(0.5), q(0.99), q(1.0))
    }
}

impl Default for SolveTimes {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_common::geometry::shapes;

    #[test]
    fn laps_are_counted_from_the_first_state_on_a_figure_8() {
        let pts = shapes::figure8(1.5, 3.0, 0.05);
        let path = Path::from_points(&pts, true, 0.05);
        let mut w = LapWatch::new(path.clone(), 2);
        let n = path.len();
        let mut done_at = None;
        // Drive the path twice and a bit from point 10, heading along it.
        for k in 0..(2 * n + 50) {
            let i = (10 + k) % n;
            let (x, y, th, _) = path.at(i as f64 * path.step);
            if w.update(&State { x, y, theta: th, ..Default::default() }) && done_at.is_none() {
                done_at = Some(k);
            }
        }
        let k = done_at.expect("two laps counted");
        assert!((k as i64 - 2 * n as i64).abs() <= 2, "done after {k} points, path has {n}");
    }

    #[test]
    fn solve_time_percentiles() {
        let mut t = SolveTimes::new();
        assert!(t.summary_ms().0.is_nan());
        for i in 1..=100u64 {
            t.push(i * 1_000_000);
        }
        let (p50, p99, max) = t.summary_ms();
        assert!((p50 - 50.0).abs() <= 1.0 && (p99 - 99.0).abs() <= 1.0 && max == 100.0, "{p50} {p99} {max}");
        for _ in 0..5000 {
            t.push(1);
        }
        assert_eq!(t.len(), SolveTimes::CAPACITY);
    }
}
