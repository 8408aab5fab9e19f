//! The reference a path follower tracks: the desired next states along the path at the desired speed, from
//! where the car was localized. Shared by every path-following planner (the IKD baseline, the optimizer), so
//! they all chase the same targets.

use fkd_common::geometry::wrap_angle;
use fkd_common::geometry::{Located, Path};
use fkd_common::State;

/// The path's speed at arc length `s` (linearly interpolated; laps wrap on a closed path), when the path has a
/// speed column.
pub fn path_speed_at(path: &Path, s: f64) -> Option<f64> {
    let v = path.speed.as_ref()?;
    let m = v.len();
    if m == 0 {
        return None;
    }
    let s = if path.closed { s.rem_euclid(path.length) } else { s.clamp(0.0, path.s[m - 1]) };
    let f = s / path.step;
    let i = (f.floor() as usize).min(m - 1);
    let j = if path.closed { (i + 1) % m } else { (i + 1).min(m - 1) };
    let t = (f - i as f64).clamp(0.0, 1.0);
    Some(v[i] + t * (v[j] - v[i]))
}

/// Fills `out` with the desired states at `t_origin + (i + 1) τ`, `i = 0..out.len()`: on the path at arc length
/// `located.progress + v τ (i + 1)`, heading along the tangent, `vx = v`, `vy = 0`, `ω = v · curvature`.
/// When the path has a speed column (a racing line with its speed profile), `v` is the path's speed where the
/// reference is (integrated step by step: `s ← s + v(s) τ`) and the argument `v` is ignored.
///
/// Headings are continuous and start from the branch of `theta_near` (the origin state's heading, which in the
/// state estimates counts whole turns), so `to_local` against the origin gives small relative headings.
/// On an open path the reference stops at the path's end: the states there hold the end point at rest
/// (`vx = ω = 0`). `v` below 0 is treated as 0.
pub fn reference_states(path: &Path, located: &Located, theta_near: f64, v: f64, tau_s: f64, out: &mut [State]) {
    let v = v.max(0.0);
    let end = if path.is_empty() { 0.0 } else { path.s[path.len() - 1] };
    let mut prev_h: Option<(f64, f64)> = None; // (path heading, continuous heading)
    let mut s_profile = located.progress;
    for (i, slot) in out.iter_mut().enumerate() {
        let (mut s, mut speed) = match path_speed_at(path, s_profile) {
            Some(vp) => {
                let vp = vp.max(0.0);
                s_profile += vp * tau_s;
                (s_profile, path_speed_at(path, s_profile).unwrap_or(vp).max(0.0))
            }
            None => (located.progress + v * tau_s * (i + 1) as f64, v),
        };
        if !path.closed && s >= end {
            s = end;
            speed = 0.0;
        }
        let (x, y, h, kappa) = path.at(s);
        let theta = match prev_h {
            None => theta_near + wrap_angle(h - theta_near),
            Some((ph, pt)) => pt + wrap_angle(h - ph),
        };
        prev_h = Some((h, theta));
        *slot = State { x, y, theta, vx: speed, vy: 0.0, omega: speed * kappa };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_common::geometry::{shapes, Localizer};

    #[test]
    fn reference_on_a_circle_advances_at_speed_with_continuous_heading() {
        // Counter-clockwise circle of radius 2 (rounded rectangle with r = half the size is a circle).
        let pts = shapes::rounded_rectangle(4.0, 4.0, 2.0, 0.02);
        let path = Path::from_points(&pts, true, 0.02);
        let mut loc = Localizer::new(1.0, 2.0);
        let (x0, y0, h0, _) = path.at(0.0);
        let located = loc.locate(&path, x0, y0, h0);
        let mut out = [State::default(); 10];
        // The car's heading counts 3 whole turns.
        let theta_near = h0 + 6.0 * std::f64::consts::PI;
        reference_states(&path, &located, theta_near, 2.0, 0.05, &mut out);
        for (i, s) in out.iter().enumerate() {
            let (x, y, _, _) = path.at(located.progress + 0.1 * (i + 1) as f64);
            assert!((s.x - x).abs() < 1e-9 && (s.y - y).abs() < 1e-9);
            // Heading advances by v tau / R = 0.05 rad per step from the car's branch.
            let want = theta_near + 0.05 * (i + 1) as f64;
            assert!((s.theta - want).abs() < 0.02, "{i}: {} vs {want}", s.theta);
            assert!((s.omega - 1.0).abs() < 0.05, "{i}: omega {}", s.omega);
            assert_eq!((s.vx, s.vy), (2.0, 0.0));
        }
    }

    #[test]
    fn open_path_reference_stops_at_the_end() {
        let pts: Vec<(f64, f64)> = (0..=20).map(|i| (i as f64 * 0.1, 0.0)).collect();
        let path = Path::from_points(&pts, false, 0.05);
        let mut loc = Localizer::new(1.0, 2.0);
        let located = loc.locate(&path, 1.8, 0.0, 0.0);
        let mut out = [State::default(); 10];
        reference_states(&path, &located, 0.0, 1.0, 0.05, &mut out);
        assert!((out[0].x - 1.85).abs() < 1e-6 && out[0].vx == 1.0);
        assert!((out[9].x - 2.0).abs() < 1e-9 && out[9].vx == 0.0);
    }

    #[test]
    fn a_speed_column_sets_the_reference_speed() {
        // 2 m straight line, speed 1 m/s over the first metre, 2 m/s after.
        let text: String =
            (0..=20).map(|i| format!("{},0,{}\n", i as f64 * 0.1, if i <= 10 { 1.0 } else { 2.0 })).collect();
        let path = Path::parse(&text, "profile", 0.05).unwrap();
        let mut loc = Localizer::new(1.0, 2.0);
        let located = loc.locate(&path, 0.0, 0.0, 0.0);
        let mut out = [State::default(); 14];
        reference_states(&path, &located, 0.0, 5.0, 0.1, &mut out);
        assert!((out[0].x - 0.1).abs() < 1e-9 && (out[0].vx - 1.0).abs() < 1e-9, "{:?}", out[0]);
        // Past 1.1 m the steps grow to 0.2 m.
        assert!((out[9].x - 1.0).abs() < 1e-9, "{:?}", out[9]);
        assert!(out[13].x > 1.6 && out[13].vx == 2.0, "{:?}", out[13]);
        assert!((out[13].x - out[12].x - 0.2).abs() < 1e-9);
    }
}
