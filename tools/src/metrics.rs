//! Lap metrics of a driven ground-truth trace against the path it followed.
//!
//! The trace is split into laps by the progress-aware localizer's progress: lap `k` runs from where progress
//! first reached `p_start + k · length` to where it first reached `p_start + (k + 1) · length`, `p_start` the
//! progress at the trace's first sample; lap 0's clock starts when the car starts moving along the path
//! (progress 1 cm past the start), so the wait for a first plan is not in the lap time. An open path has at
//! most one lap (start to end). Per lap: the symmetric Hausdorff distance between the lap's trace and the path,
//! the mean distance from the driven points to the path, the 95th percentile and the largest |lateral error|,
//! and the lap time. A run whose trace is ever more than `fail_distance_m` from the path is marked failed.

use fkd_common::geometry::{distance_to_polyline, hausdorff, mean_distance, Localizer, Path};
use fkd_common::GroundTruth;
use serde::Serialize;

/// One pose of the driven trace.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub t_ns: u64,
    pub x: f64,
    pub y: f64,
    pub theta: f64,
}

impl From<&GroundTruth> for Pose {
    fn from(g: &GroundTruth) -> Self {
        Pose { t_ns: g.t_ns, x: g.state.x, y: g.state.y, theta: g.state.theta }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LapMetrics {
    pub lap: usize,
    /// Start time of the lap relative to the trace's first sample [s].
    pub t_start_s: f64,
    pub lap_time_s: f64,
    pub hausdorff_m: f64,
    pub mean_distance_m: f64,
    pub p95_lateral_m: f64,
    pub max_lateral_m: f64,
    pub samples: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunMetrics {
    /// Complete laps.
    pub laps: Vec<LapMetrics>,
    /// Progress along the path over the whole trace [m].
    pub progress_m: f64,
    /// Largest distance from any driven point to the path [m].
    pub max_distance_m: f64,
    /// `max_distance_m > fail_distance_m`.
    pub failed: bool,
    pub fail_distance_m: f64,
}

impl RunMetrics {
    /// The mean of a per-lap figure over the complete laps (NaN without one).
    pub fn mean(&self, f: impl Fn(&LapMetrics) -> f64) -> f64 {
        if self.laps.is_empty() {
            return f64::NAN;
        }
        self.laps.iter().map(f).sum::<f64>() / self.laps.len() as f64
    }
}

/// The `q`-quantile (0..=1, nearest rank) of `v` (sorted in place); 0 for an empty slice.
pub fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1]
}

/// Lap metrics of `trace` (time-ordered) on `path` (module docs). `localizer_back_m` / `ahead_m`: the
/// localizer's window (wide enough for the distance driven between two samples).
pub fn lap_metrics(path: &Path, trace: &[Pose], fail_distance_m: f64, localizer: Localizer) -> RunMetrics {
    let mut loc = localizer;
    let pts = path.points();
    let located: Vec<_> = trace.iter().map(|p| loc.locate(path, p.x, p.y, p.theta)).collect();
    let max_distance_m = trace.iter().map(|p| distance_to_polyline((p.x, p.y), &pts, path.closed)).fold(0.0, f64::max);
    let mut laps = Vec::new();
    let progress_m = located.last().map_or(0.0, |l| l.progress) - located.first().map_or(0.0, |l| l.progress);
    if let Some(first) = located.first() {
        let p0 = first.progress;
        let lap_len = if path.closed { path.length } else { path.s[path.len() - 1] - first.s };
        let t_first = trace[0].t_ns;
        // Lap 0 starts when the car starts moving along the path.
        let mut start = located.iter().position(|l| l.progress > p0 + 0.01).map_or(located.len(), |i| i - 1);
        let mut k = 0;
        while start < located.len() {
            let goal = p0 + (k + 1) as f64 * lap_len - if path.closed { 0.0 } else { 0.01 };
            let Some(end) = (start..located.len()).find(|&i| located[i].progress >= goal) else {
                break;
            };
            let lap_trace: Vec<(f64, f64)> = trace[start..=end].iter().map(|p| (p.x, p.y)).collect();
            let mut lat: Vec<f64> = located[start..=end].iter().map(|l| l.lateral.abs()).collect();
            let max_lateral_m = lat.iter().copied().fold(0.0, f64::max);
            laps.push(LapMetrics {
                lap: k,
                t_start_s: (trace[start].t_ns - t_first) as f64 * 1e-9,
                lap_time_s: (trace[end].t_ns - trace[start].t_ns) as f64 * 1e-9,
                hausdorff_m: hausdorff(&lap_trace, &pts, path.closed),
                mean_distance_m: mean_distance(&lap_trace, &pts, path.closed),
                p95_lateral_m: quantile(&mut lat, 0.95),
                max_lateral_m,
                samples: lap_trace.len(),
            });
            k += 1;
            start = end;
            if !path.closed {
                break;
            }
        }
    }
    RunMetrics { laps, progress_m, max_distance_m, failed: max_distance_m > fail_distance_m, fail_distance_m }
}

/// [`lap_metrics`] of a ground-truth trace with the default window (1 m back, 2 m ahead) and a 1 m failure
/// distance.
pub fn truth_lap_metrics(path: &Path, truth: &[GroundTruth]) -> RunMetrics {
    let poses: Vec<Pose> = truth.iter().map(Pose::from).collect();
    lap_metrics(path, &poses, 1.0, Localizer::new(1.0, 2.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_common::geometry::shapes;
    use std::f64::consts::PI;

    const R: f64 = 2.0;

    fn circle() -> Path {
        // A rounded square whose corner radius is half its side is a circle of radius R, counter-clockwise,
        // starting at (0, -R) heading +x.
        Path::from_points(&shapes::rounded_rectangle(2.0 * R, 2.0 * R, R, 0.01), true, 0.02)
    }

    /// A car on the circle at radius `R + offset(angle)` at speed `v`, sampled at 100 Hz for `laps` laps.
    fn drive(laps: f64, v: f64, offset: impl Fn(f64) -> f64) -> Vec<Pose> {
        let mut out = Vec::new();
        let mut a: f64 = 0.0;
        let mut t = 0u64;
        while a < laps * 2.0 * PI {
            let r = R + offset(a);
            // Angle measured from -y, counter-clockwise.
            out.push(Pose { t_ns: t, x: r * a.sin(), y: -r * a.cos(), theta: a });
            a += v * 0.01 / r;
            t += 10_000_000;
        }
        out
    }

    #[test]
    fn a_constant_offset_gives_that_distance_every_lap_and_the_lap_time() {
        let path = circle();
        let trace = drive(2.5, 2.0, |_| 0.1);
        let m = lap_metrics(&path, &trace, 1.0, Localizer::new(1.0, 2.0));
        assert_eq!(m.laps.len(), 2, "{m:?}");
        assert!(!m.failed);
        for l in &m.laps {
            assert!((l.hausdorff_m - 0.1).abs() < 0.01, "{l:?}");
            assert!((l.mean_distance_m - 0.1).abs() < 0.005, "{l:?}");
            assert!((l.p95_lateral_m - 0.1).abs() < 0.005, "{l:?}");
            // One lap of the path at radius R + 0.1 at 2 m/s.
            let want = 2.0 * PI * (R + 0.1) / 2.0;
            assert!((l.lap_time_s - want).abs() < 0.05, "{} vs {want}", l.lap_time_s);
        }
        assert!((m.progress_m - 2.5 * path.length).abs() < 0.1, "{}", m.progress_m);
    }

    #[test]
    fn a_bump_in_the_second_lap_shows_in_that_lap_only_and_the_percentile_ignores_a_short_one() {
        let path = circle();
        // Lap 2 (angles 2pi..4pi): a 0.5 m bump over 0.1 rad (1.6 % of the lap), else on the path.
        let bump = |a: f64| if (a - 3.0 * PI).abs() < 0.05 { 0.5 } else { 0.0 };
        let m = lap_metrics(&path, &drive(2.2, 1.0, bump), 1.0, Localizer::new(1.0, 2.0));
        assert_eq!(m.laps.len(), 2);
        assert!(m.laps[0].hausdorff_m < 0.01, "{:?}", m.laps[0]);
        assert!((m.laps[1].hausdorff_m - 0.5).abs() < 0.01, "{:?}", m.laps[1]);
        assert!((m.laps[1].max_lateral_m - 0.5).abs() < 0.01);
        assert!(m.laps[1].p95_lateral_m < 0.01, "p95 over a 1.6 % bump: {:?}", m.laps[1]);
        assert!(m.laps[1].mean_distance_m > 0.005 && m.laps[1].mean_distance_m < 0.02);
        assert!(!m.failed);
    }

    #[test]
    fn leaving_the_path_by_more_than_the_limit_fails_the_run_and_a_short_trace_has_no_lap() {
        let path = circle();
        let m =
            lap_metrics(&path, &drive(0.9, 1.0, |a| if a > 3.0 { 1.2 } else { 0.0 }), 1.0, Localizer::new(1.0, 2.0));
        assert!(m.failed);
        assert!(m.max_distance_m > 1.19);
        assert!(m.laps.is_empty());
        // A path point the trace never came near makes the symmetric distance large even if every driven
        // point is on the path: the lap is the whole path, so a trace that stops short has no lap at all.
        let m = lap_metrics(&path, &drive(0.5, 1.0, |_| 0.0), 1.0, Localizer::new(1.0, 2.0));
        assert!(m.laps.is_empty() && !m.failed);
    }

    #[test]
    fn quantile_is_nearest_rank() {
        let mut v: Vec<f64> = (1..=100).rev().map(|i| i as f64).collect();
        assert_eq!(quantile(&mut v, 0.95), 95.0);
        assert_eq!(quantile(&mut v, 1.0), 100.0);
        assert_eq!(quantile(&mut [], 0.5), 0.0);
    }
}
