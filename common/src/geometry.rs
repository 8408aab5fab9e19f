//! Paths and the geometry of following them: loading a path from CSV, arc-length resampling with heading
//! and curvature, progress-aware localization (a figure 8 crosses itself), and the distances the
//! experiments report (symmetric Hausdorff, mean distance to the path).
//!
//! Path CSV: one point per line, `x,y` or `x,y,v` (metres, m/s), an optional header line `x,y[,v]`, `#`
//! comments. A line `# closed` declares a closed path: its last point must come back to its first (within
//! twice the mean point spacing); the closing segment is implied, a repeated first point is dropped.

use std::path::Path as FsPath;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PathError {
    #[error("{file}: cannot read: {reason}")]
    Read { file: String, reason: String },
    #[error("{file}, line {line}: {reason}")]
    Line { file: String, line: usize, reason: String },
    #[error("{file}: {found} points; a path needs at least {need}")]
    TooFew { file: String, found: usize, need: usize },
    #[error("{file}: points {a} and {b} (lines {line_a} and {line_b}) are the same point; remove one")]
    Duplicate { file: String, a: usize, b: usize, line_a: usize, line_b: usize },
    #[error("{file}: declared `# closed` but it ends {gap:.3} m from its start (expected within {tol:.3} m)")]
    NotClosed { file: String, gap: f64, tol: f64 },
    #[error("{file}: some points have a speed (third column) and others do not")]
    MixedSpeed { file: String },
    #[error("{file}: resampling step {step} m: expected a positive finite number of metres")]
    Step { file: String, step: f64 },
    #[error(
        "{file}: the path is {length:e} m long; resampled every {step} m that is more than the {MAX_PATH_POINTS} \
         points a path may have (coordinates in metres expected)"
    )]
    TooLong { file: String, length: f64, step: f64 },
}

/// The most points a resampled path may have (at a 5 cm step, 50 km): a file with huge coordinates is an
/// error, not an allocation of its length divided by the step.
pub const MAX_PATH_POINTS: usize = 1_000_000;

/// [`Path::project_near`] stops its Newton steps once the point is this close to the normal through the
/// projection [m] (a finite-difference Jacobian's step moves a state by ~1e-6 m: far above it).
const PROJECT_TOLERANCE_M: f64 = 1e-9;

/// A path resampled at a fixed arc-length step.
#[derive(Debug, Clone, PartialEq)]
pub struct Path {
    /// Resampled points.
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// Arc length of each point from the start [m].
    pub s: Vec<f64>,
    /// Heading of the tangent [rad], continuous.
    pub heading: Vec<f64>,
    /// Signed curvature [1/m] (positive: turning left).
    pub curvature: Vec<f64>,
    /// Speed per point when the file gives one.
    pub speed: Option<Vec<f64>>,
    pub closed: bool,
    /// Total length [m] (for a closed path including the closing segment).
    pub length: f64,
    pub step: f64,
}

/// Wraps an angle to (−π, π]. The one angle wrap of the workspace (headings are continuous in the state
/// estimates; differences of them are wrapped with this).
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    let w = (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI;
    if w <= -std::f64::consts::PI {
        w + two_pi
    } else {
        w
    }
}

impl Path {
    /// Reads a path CSV and resamples it every `step` metres.
    pub fn from_csv(file: &FsPath, step: f64) -> Result<Path, PathError> {
        let name = file.display().to_string();
        let text =
            std::fs::read_to_string(file).map_err(|e| PathError::Read { file: name.clone(), reason: e.to_string() })?;
        Self::parse(&text, &name, step)
    }

    /// Parses path CSV text (`name` is used in messages).
    pub fn parse(text: &str, name: &str, step: f64) -> Result<Path, PathError> {
        if !(step.is_finite() && step > 0.0) {
            return Err(PathError::Step { file: name.to_string(), step });
        }
        let mut pts: Vec<(f64, f64, Option<f64>, usize)> = Vec::new();
        let mut closed = false;
        for (i, raw) in text.lines().enumerate() {
            let line = raw.trim();
            if line.is_empty() {
                continue;
            }
            if let Some(c) = line.strip_prefix('#') {
                if c.trim().eq_ignore_ascii_case("closed") {
                    closed = true;
                }
                continue;
            }
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            if pts.is_empty() && fields.first().is_some_and(|f| f.eq_ignore_ascii_case("x")) {
                continue; // header
            }
            let bad = |reason: String| PathError::Line { file: name.to_string(), line: i + 1, reason };
            if fields.len() < 2 || fields.len() > 3 {
                return Err(bad(format!("expected `x,y` or `x,y,v`, found {} fields in {line:?}", fields.len())));
            }
            let mut vals = [0.0f64; 3];
            for (k, f) in fields.iter().enumerate() {
                vals[k] = f.parse::<f64>().map_err(|_| bad(format!("{f:?} is not a number")))?;
                if !vals[k].is_finite() {
                    return Err(bad(format!("{f:?} is not a finite number")));
                }
            }
            if fields.len() == 3 && vals[2] < 0.0 {
                return Err(bad(format!("speed {} is negative", vals[2])));
            }
            pts.push((vals[0], vals[1], (fields.len() == 3).then_some(vals[2]), i + 1));
        }
        let need = 3;
        if pts.len() < need {
            return Err(PathError::TooFew { file: name.to_string(), found: pts.len(), need });
        }
        if pts.iter().any(|p| p.2.is_some()) && pts.iter().any(|p| p.2.is_none()) {
            return Err(PathError::MixedSpeed { file: name.to_string() });
        }
        if closed {
            let seg: f64 = pts.windows(2).map(|w| (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1)).sum();
            let tol = 2.0 * seg / (pts.len() - 1) as f64;
            let (f, l) = (pts[0], pts[pts.len() - 1]);
            let gap = (l.0 - f.0).hypot(l.1 - f.1);
            if gap > tol {
                return Err(PathError::NotClosed { file: name.to_string(), gap, tol });
            }
            if gap < 1e-9 {
                pts.pop();
            }
        }
        for (i, w) in pts.windows(2).enumerate() {
            if (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1) < 1e-9 {
                return Err(PathError::Duplicate {
                    file: name.to_string(),
                    a: i,
                    b: i + 1,
                    line_a: w[0].3,
                    line_b: w[1].3,
                });
            }
        }
        let mut length: f64 = pts.windows(2).map(|w| (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1)).sum();
        if closed {
            let (f, l) = (pts[0], pts[pts.len() - 1]);
            length += (l.0 - f.0).hypot(l.1 - f.1);
        }
        if !(length.is_finite() && length / step < MAX_PATH_POINTS as f64) {
            return Err(PathError::TooLong { file: name.to_string(), length, step });
        }
        let xs: Vec<(f64, f64, Option<f64>)> = pts.iter().map(|p| (p.0, p.1, p.2)).collect();
        Ok(Self::resample(&xs, closed, step))
    }

    /// Builds a path from points (no duplicates), resampled every `step` metres.
    pub fn from_points(points: &[(f64, f64)], closed: bool, step: f64) -> Path {
        let xs: Vec<(f64, f64, Option<f64>)> = points.iter().map(|&(x, y)| (x, y, None)).collect();
        Self::resample(&xs, closed, step)
    }

    fn resample(pts: &[(f64, f64, Option<f64>)], closed: bool, step: f64) -> Path {
        let mut p: Vec<(f64, f64, Option<f64>)> = pts.to_vec();
        if closed {
            p.push(pts[0]);
        }
        let mut cum = vec![0.0];
        for w in p.windows(2) {
            let d = (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1);
            cum.push(cum.last().unwrap() + d);
        }
        let length = *cum.last().unwrap();
        let n = ((length / step).round() as usize).max(2);
        let ds = length / n as f64;
        let count = if closed { n } else { n + 1 };
        let (mut x, mut y, mut s, mut v) = (Vec::with_capacity(count), Vec::new(), Vec::new(), Vec::new());
        let mut seg = 0;
        for k in 0..count {
            let sk = k as f64 * ds;
            while seg + 2 < cum.len() && cum[seg + 1] < sk {
                seg += 1;
            }
            let t = ((sk - cum[seg]) / (cum[seg + 1] - cum[seg])).clamp(0.0, 1.0);
            let (a, b) = (p[seg], p[seg + 1]);
            x.push(a.0 + t * (b.0 - a.0));
            y.push(a.1 + t * (b.1 - a.1));
            s.push(sk);
            if let (Some(va), Some(vb)) = (a.2, b.2) {
                v.push(va + t * (vb - va));
            }
        }
        let m = x.len();
        let at = |i: isize| -> usize {
            if closed {
                i.rem_euclid(m as isize) as usize
            } else {
                i.clamp(0, m as isize - 1) as usize
            }
        };
        let mut heading = Vec::with_capacity(m);
        for i in 0..m as isize {
            let (a, b) = (at(i - 1), at(i + 1));
            heading.push((y[b] - y[a]).atan2(x[b] - x[a]));
        }
        for i in 1..m {
            heading[i] = heading[i - 1] + wrap_angle(heading[i] - heading[i - 1]);
        }
        let mut curvature = Vec::with_capacity(m);
        for i in 0..m as isize {
            let (a, b) = (at(i - 1), at(i + 1));
            let dh = wrap_angle(heading[b] - heading[a]);
            let dsab = if closed || (i > 0 && (i as usize) < m - 1) { 2.0 * ds } else { ds };
            curvature.push(dh / dsab);
        }
        Path { x, y, s, heading, curvature, speed: (!v.is_empty()).then_some(v), closed, length, step: ds }
    }

    pub fn len(&self) -> usize {
        self.x.len()
    }

    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// The point at arc length `s` (wrapped for closed paths, clamped for open ones), interpolated:
    /// `(x, y, heading, curvature)`.
    pub fn at(&self, s: f64) -> (f64, f64, f64, f64) {
        let m = self.len();
        let s = if self.closed { s.rem_euclid(self.length) } else { s.clamp(0.0, self.s[m - 1]) };
        let f = s / self.step;
        let i = (f.floor() as usize).min(m - 1);
        let j = if self.closed { (i + 1) % m } else { (i + 1).min(m - 1) };
        let t = f - i as f64;
        let lerp = |a: f64, b: f64| a + t * (b - a);
        let h = self.heading[i] + t * wrap_angle(self.heading[j] - self.heading[i]);
        (lerp(self.x[i], self.x[j]), lerp(self.y[i], self.y[j]), h, lerp(self.curvature[i], self.curvature[j]))
    }

    /// The point of the path nearest to `(x, y)` in the neighbourhood of progress `s_guess` (laps included):
    /// a few Newton steps on the along-track offset from there, each at most `max_step_m`, so where a figure
    /// 8 crosses itself the projection stays on the guess's branch. Smooth in `(x, y)` (a finite-difference
    /// Jacobian through it sees no jumps). Returns the progress, the signed lateral offset (positive left),
    /// and the path's heading and curvature there.
    pub fn project_near(&self, s_guess: f64, x: f64, y: f64, max_step_m: f64) -> Projected {
        let mut s = s_guess;
        for _ in 0..3 {
            let (px, py, h, kappa) = self.at(s);
            let (sn, cs) = h.sin_cos();
            let (dx, dy) = (x - px, y - py);
            let along = dx * cs + dy * sn;
            let lateral = -dx * sn + dy * cs;
            if along.abs() < PROJECT_TOLERANCE_M {
                // Converged (a good guess, as a rollout's next state gives): this point is the answer.
                return Projected { progress: s, lateral, heading: h, kappa };
            }
            // d(along)/ds = -(1 - kappa lateral): the offset moves with the curvature's centre.
            let d = (1.0 - kappa * lateral).max(0.2);
            s += (along / d).clamp(-max_step_m, max_step_m);
            if !self.closed {
                s = s.clamp(0.0, self.s[self.len() - 1]);
            }
        }
        let (px, py, heading, kappa) = self.at(s);
        let lateral = -(x - px) * heading.sin() + (y - py) * heading.cos();
        Projected { progress: s, lateral, heading, kappa }
    }

    /// The highest speed at `progress` from which braking at `decel` [m/s²] reaches every point up to
    /// `preview_m` ahead no faster than its corner speed `sqrt(lat_accel / |κ|)` [m/s] (a path-based speed
    /// profile from a lateral-acceleration limit: a controller that does not know the tires slows for the
    /// corners with it). Infinite on a straight.
    pub fn corner_speed_cap(&self, progress: f64, lat_accel: f64, decel: f64, preview_m: f64) -> f64 {
        let n = (preview_m / self.step).ceil().max(0.0) as usize;
        let mut cap = f64::INFINITY;
        for k in 0..=n {
            let d = k as f64 * self.step;
            let s = progress + d;
            if !self.closed && s > self.s[self.len() - 1] {
                break;
            }
            let kappa = self.at(s).3.abs();
            if kappa > 1e-9 {
                cap = cap.min((lat_accel / kappa + 2.0 * decel * d).sqrt());
            }
        }
        cap
    }

    /// Points as `(x, y)` pairs (for distances and plots).
    pub fn points(&self) -> Vec<(f64, f64)> {
        self.x.iter().zip(&self.y).map(|(&x, &y)| (x, y)).collect()
    }
}

/// Progress-aware localization on a path: the nearest point is searched only in a window around the last
/// progress, so where a figure 8 crosses itself the car stays on the branch it is on.
#[derive(Debug, Clone)]
pub struct Localizer {
    /// Progress [m] along the path, unbounded for closed paths (laps add the length).
    progress: Option<f64>,
    pub back_m: f64,
    pub ahead_m: f64,
}

/// Where a point is relative to the path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Located {
    /// Progress [m] (laps included).
    pub progress: f64,
    /// Arc length on the path [0, length).
    pub s: f64,
    /// Signed lateral error [m], positive left of the path.
    pub lateral: f64,
}

impl Localizer {
    pub fn new(back_m: f64, ahead_m: f64) -> Self {
        Self { progress: None, back_m, ahead_m }
    }

    /// Localizes a car at `(x, y)` heading `theta`. The first call searches the whole path, among the points
    /// whose tangent is within 90 degrees of `theta` (at a crossing, the branch the car drives along);
    /// later calls search `[progress - back_m, progress + ahead_m]`.
    pub fn locate(&mut self, path: &Path, x: f64, y: f64, theta: f64) -> Located {
        let m = path.len();
        let (from, to, first) = match self.progress {
            None => (0.0, path.length, true),
            Some(p) => (p - self.back_m, p + self.ahead_m, false),
        };
        let (mut best, mut best_d2) = (from, f64::INFINITY);
        let steps = (((to - from) / path.step).ceil() as usize).max(1);
        for k in 0..=steps {
            let s = from + k as f64 * path.step;
            if !path.closed && (s < 0.0 || s > path.s[m - 1]) {
                continue;
            }
            let (px, py, h, _) = path.at(s);
            if first && wrap_angle(h - theta).abs() > std::f64::consts::FRAC_PI_2 {
                continue;
            }
            let d2 = (px - x).powi(2) + (py - y).powi(2);
            if d2 < best_d2 {
                best_d2 = d2;
                best = s;
            }
        }
        // Refine on the segment around the best sample.
        let (px, py, h, _) = path.at(best);
        let (tx, ty) = h.sin_cos();
        let (tx, ty) = (ty, tx);
        let along = (x - px) * tx + (y - py) * ty;
        let progress = best + along.clamp(-path.step, path.step);
        let (qx, qy, qh, _) = path.at(progress);
        let lateral = -(x - qx) * qh.sin() + (y - qy) * qh.cos();
        self.progress = Some(progress);
        let s = if path.closed { progress.rem_euclid(path.length) } else { progress };
        Located { progress, s, lateral }
    }
}

/// A point projected on a path ([`Path::project_near`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projected {
    /// Progress [m] (laps included, as the guess).
    pub progress: f64,
    /// Signed lateral offset [m], positive left of the path.
    pub lateral: f64,
    /// The path's heading [rad] and curvature [1/m] at the projection.
    pub heading: f64,
    pub kappa: f64,
}

/// Distance from a point to the segment `a`–`b`.
pub fn point_segment_distance(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let l2 = dx * dx + dy * dy;
    let t = if l2 == 0.0 { 0.0 } else { (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / l2).clamp(0.0, 1.0) };
    (p.0 - a.0 - t * dx).hypot(p.1 - a.1 - t * dy)
}

/// Distance from a point to a polyline (closed: including the closing segment).
pub fn distance_to_polyline(p: (f64, f64), line: &[(f64, f64)], closed: bool) -> f64 {
    let mut best = f64::INFINITY;
    for w in line.windows(2) {
        best = best.min(point_segment_distance(p, w[0], w[1]));
    }
    if closed && line.len() > 2 {
        best = best.min(point_segment_distance(p, line[line.len() - 1], line[0]));
    }
    if line.len() == 1 {
        best = (p.0 - line[0].0).hypot(p.1 - line[0].1);
    }
    best
}

/// The symmetric Hausdorff distance between a driven trace (polyline, open) and a path: the largest of
/// every trace point's distance to the path and every path point's distance to the trace.
pub fn hausdorff(trace: &[(f64, f64)], path: &[(f64, f64)], path_closed: bool) -> f64 {
    let a = trace.iter().map(|&p| distance_to_polyline(p, path, path_closed)).fold(0.0, f64::max);
    let b = path.iter().map(|&p| distance_to_polyline(p, trace, false)).fold(0.0, f64::max);
    a.max(b)
}

/// The mean distance from the trace's points to the path (what AMRL's scripts called "Hausdorff").
pub fn mean_distance(trace: &[(f64, f64)], path: &[(f64, f64)], path_closed: bool) -> f64 {
    if trace.is_empty() {
        return 0.0;
    }
    trace.iter().map(|&p| distance_to_polyline(p, path, path_closed)).sum::<f64>() / trace.len() as f64
}

/// The evaluation paths, generated from their geometry (see `paths/README.md`).
pub mod shapes {
    /// A rounded rectangle centred on the origin: `width` × `height` with corner radius `r`, counter-clockwise,
    /// starting in the middle of the bottom edge heading +x.
    pub fn rounded_rectangle(width: f64, height: f64, r: f64, step: f64) -> Vec<(f64, f64)> {
        let (hw, hh) = (width / 2.0 - r, height / 2.0 - r);
        let mut pts = Vec::new();
        let line = |pts: &mut Vec<(f64, f64)>, a: (f64, f64), b: (f64, f64)| {
            let n = (((b.0 - a.0).hypot(b.1 - a.1)) / step).ceil().max(1.0) as usize;
            for k in 0..n {
                let t = k as f64 / n as f64;
                pts.push((a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1)));
            }
        };
        let arc = |pts: &mut Vec<(f64, f64)>, c: (f64, f64), a0: f64| {
            let n = ((r * std::f64::consts::FRAC_PI_2) / step).ceil().max(2.0) as usize;
            for k in 0..n {
                let a = a0 + std::f64::consts::FRAC_PI_2 * k as f64 / n as f64;
                pts.push((c.0 + r * a.cos(), c.1 + r * a.sin()));
            }
        };
        use std::f64::consts::PI;
        line(&mut pts, (0.0, -hh - r), (hw, -hh - r));
        arc(&mut pts, (hw, -hh), -PI / 2.0);
        line(&mut pts, (hw + r, -hh), (hw + r, hh));
        arc(&mut pts, (hw, hh), 0.0);
        line(&mut pts, (hw, hh + r), (-hw, hh + r));
        arc(&mut pts, (-hw, hh), PI / 2.0);
        line(&mut pts, (-hw - r, hh), (-hw - r, -hh));
        arc(&mut pts, (-hw, -hh), PI);
        line(&mut pts, (-hw, -hh - r), (0.0, -hh - r));
        pts
    }

    /// A figure 8 of two circles of radius `r` centred at `(+-d, 0)` joined by the two straight lines through
    /// the origin tangent to both (they cross at the origin at +-asin(r / d)). Starts at the origin heading
    /// up-right, goes clockwise round the right circle, back through the origin, counter-clockwise round the
    /// left one. Needs `d > r`.
    pub fn figure8(r: f64, d: f64, step: f64) -> Vec<(f64, f64)> {
        use std::f64::consts::PI;
        let alpha = (r / d).asin();
        let l = (d * d - r * r).sqrt();
        let mut pts = Vec::new();
        let seg = |pts: &mut Vec<(f64, f64)>, a: (f64, f64), b: (f64, f64)| {
            let n = (((b.0 - a.0).hypot(b.1 - a.1)) / step).ceil().max(1.0) as usize;
            for k in 0..n {
                let t = k as f64 / n as f64;
                pts.push((a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1)));
            }
        };
        let arc = |pts: &mut Vec<(f64, f64)>, c: (f64, f64), a0: f64, sweep: f64| {
            let n = ((r * sweep.abs()) / step).ceil().max(2.0) as usize;
            for k in 0..n {
                let a = a0 + sweep * k as f64 / n as f64;
                pts.push((c.0 + r * a.cos(), c.1 + r * a.sin()));
            }
        };
        let (ca, sa) = (alpha.cos(), alpha.sin());
        let sweep = PI + 2.0 * alpha; // the long way round each circle
        seg(&mut pts, (0.0, 0.0), (l * ca, l * sa));
        arc(&mut pts, (d, 0.0), PI / 2.0 + alpha, -sweep);
        seg(&mut pts, (l * ca, -l * sa), (0.0, 0.0));
        seg(&mut pts, (0.0, 0.0), (-l * ca, l * sa));
        arc(&mut pts, (-d, 0.0), PI / 2.0 - alpha, sweep);
        seg(&mut pts, (-l * ca, -l * sa), (0.0, 0.0));
        pts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn circle(r: f64, n: usize) -> Vec<(f64, f64)> {
        (0..n)
            .map(|k| {
                let a = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
                (r * a.cos(), r * a.sin())
            })
            .collect()
    }

    #[test]
    fn a_circle_has_constant_curvature_and_its_length() {
        let p = Path::from_points(&circle(2.0, 400), true, 0.05);
        assert!((p.length - 2.0 * std::f64::consts::PI * 2.0).abs() < 0.01, "{}", p.length);
        for k in &p.curvature {
            assert!((k - 0.5).abs() < 0.01, "curvature {k}");
        }
        let (x, y, h, _) = p.at(p.length / 4.0);
        assert!(x.abs() < 0.01 && (y - 2.0).abs() < 0.01 && (wrap_angle(h - std::f64::consts::PI)).abs() < 0.02);
    }

    #[test]
    fn a_point_projects_on_its_circle_from_a_guess_a_metre_away_and_keeps_its_laps() {
        // Radius 2 circle: a point at radius 2.3, angle a, projects to progress 2a (+ the guess's laps) with
        // lateral -0.3 (outside a left turn is right of the path) from a guess 0.8 m off.
        let p = Path::from_points(&circle(2.0, 400), true, 0.05);
        for a in [0.3, 1.7, 3.0, 5.5] {
            let (x, y) = (2.3 * f64::cos(a), 2.3 * f64::sin(a));
            let laps = 2.0 * p.length;
            for off in [-0.8, 0.8] {
                let q = p.project_near(laps + 2.0 * a + off, x, y, 0.5);
                assert!((q.progress - laps - 2.0 * a).abs() < 0.01, "angle {a}, guess offset {off}: {q:?}");
                assert!((q.lateral + 0.3).abs() < 0.005 && (q.kappa - 0.5).abs() < 0.01, "{q:?}");
            }
        }
    }

    #[test]
    fn the_corner_speed_cap_brakes_ahead_of_a_turn() {
        // A 5 m straight into a radius-2 circle arc: on the arc the cap is sqrt(a r); 2 m before it, braking
        // at 4 m/s² allows sqrt(a r + 2 * 4 * 2); beyond the preview nothing binds.
        let mut pts: Vec<(f64, f64)> = (0..100).map(|i| (-5.0 + 0.05 * i as f64, -2.0)).collect();
        pts.extend((0..=300).map(|i| {
            let a = -std::f64::consts::FRAC_PI_2 + std::f64::consts::PI * i as f64 / 300.0;
            (2.0 * a.cos(), 2.0 * a.sin())
        }));
        let p = Path::from_points(&pts, false, 0.05);
        let arc = p.corner_speed_cap(6.0, 8.0, 4.0, 3.0);
        assert!((arc - 4.0).abs() < 0.1, "on the arc: {arc}");
        let before = p.corner_speed_cap(3.0, 8.0, 4.0, 3.0);
        assert!((before - f64::sqrt(16.0 + 16.0)).abs() < 0.3, "2 m before: {before}");
        assert!(p.corner_speed_cap(0.5, 8.0, 4.0, 3.0).is_infinite());
    }

    #[test]
    fn csv_errors_are_named() {
        let e = Path::parse("x,y\n0,0\n1,0\n", "a.csv", 0.1).unwrap_err().to_string();
        assert!(e.contains("a.csv") && e.contains("2 points"), "{e}");
        let e = Path::parse("0,0\n1,nan\n2,0\n", "b.csv", 0.1).unwrap_err().to_string();
        assert!(e.contains("b.csv, line 2") && e.contains("finite"), "{e}");
        let e = Path::parse("0,0\n1,0\n1,0\n2,0\n", "c.csv", 0.1).unwrap_err().to_string();
        assert!(e.contains("same point") && e.contains("lines 2 and 3"), "{e}");
        let e = Path::parse("# closed\n0,0\n1,0\n1,1\n5,5\n", "d.csv", 0.1).unwrap_err().to_string();
        assert!(e.contains("does not close") || e.contains("ends"), "{e}");
        let e = Path::parse("0,0,1\n1,0\n2,0,1\n", "e.csv", 0.1).unwrap_err().to_string();
        assert!(e.contains("speed"), "{e}");
        let e = Path::parse("0,0\n1\n2,0\n", "f.csv", 0.1).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("fields"), "{e}");
        let ok = Path::parse("x,y,v\n0,0,1\n1,0,2\n2,0,3\n", "g.csv", 0.1).unwrap();
        assert!((ok.speed.as_ref().unwrap()[10] - 2.0).abs() < 1e-9 && !ok.closed);
    }

    #[test]
    fn localization_keeps_to_its_branch_through_the_figure8_crossing() {
        let p = Path::from_points(&shapes::figure8(1.5, 3.0, 0.02), true, 0.05);
        let mut loc = Localizer::new(1.0, 2.0);
        let mut last = None;
        // Drive along the path, slightly off it, through two laps (four passes of the crossing).
        let mut s = 0.0;
        while s < 2.0 * p.length {
            let (x, y, h, _) = p.at(s);
            let (ox, oy) = (x - 0.1 * h.sin(), y + 0.1 * h.cos());
            let l = loc.locate(&p, ox, oy, h);
            assert!((l.progress - s).abs() < 0.06, "progress {} at s {s}", l.progress);
            assert!((l.lateral - 0.1).abs() < 0.01, "lateral {}", l.lateral);
            if let Some(prev) = last {
                assert!(l.progress > prev);
            }
            last = Some(l.progress);
            s += 0.1;
        }
    }

    #[test]
    fn hausdorff_and_mean_distance() {
        let path = circle(2.0, 720);
        let mut trace: Vec<(f64, f64)> = circle(2.1, 360);
        trace.push(trace[0]); // the driven trace of a whole lap comes back to its start
        let h = hausdorff(&trace, &path, true);
        assert!((h - 0.1).abs() < 1e-3, "{h}");
        assert!((mean_distance(&trace, &path, true) - 0.1).abs() < 1e-3);
        // A trace that covers only half the path: the uncovered half counts.
        let half: Vec<(f64, f64)> = path[..360].to_vec();
        // (0, -2) is 2 sqrt 2 from the nearest end of the upper half.
        assert!((hausdorff(&half, &path, true) - 8.0f64.sqrt()).abs() < 0.01);
    }

    #[test]
    fn shipped_shapes_are_well_formed() {
        let rr = Path::from_points(&shapes::rounded_rectangle(8.0, 4.0, 1.5, 0.02), true, 0.05);
        let max_k = rr.curvature.iter().fold(0.0f64, |a, k| a.max(k.abs()));
        assert!((max_k - 1.0 / 1.5).abs() < 0.05, "{max_k}");
        let f8 = Path::from_points(&shapes::figure8(1.5, 3.0, 0.02), true, 0.05);
        let turn = f8.heading[f8.len() - 1] - f8.heading[0];
        assert!(turn.abs() < 0.2, "a figure 8 turns both ways and ends where it started: {turn}");
        let max_k = f8.curvature.iter().fold(0.0f64, |a, k| a.max(k.abs()));
        assert!((max_k - 1.0 / 1.5).abs() < 0.05, "{max_k}");
        let expected = 4.0 * (9.0f64 - 2.25).sqrt() + 2.0 * 1.5 * (std::f64::consts::PI + 2.0 * 0.5f64.asin());
        assert!((f8.length - expected).abs() < 0.02, "length {} vs {expected}", f8.length);
    }
}
