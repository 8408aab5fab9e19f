//! The model's systematic error, measured online and taken out of its predictions (`[optimizer.correction]`,
//! opt-in).
//!
//! A learned model is wrong by a little in a consistent way on a given car. On its own driving at 1.5 m/s the
//! shipped FKD predicts the car's displacement across its heading in a turn about 6 % short and its heading change
//! about 2 % long (measured with the hindcasts below), so its plans steer too much and the car cuts inside every
//! turn (docs/training.md "Why the default car is behind the bicycle optimizer"). The kinematic bicycle errs the
//! other way (it has no slip). The same kind of error, different in size and sign, is there on every retrained car.
//!
//! **The hindcast.** At each solve the planner is also given the last second of states and the controls the
//! executor sent over it ([`Hindcast`], filled by the process and the lockstep from what they keep anyway). The
//! raw model predicts the second half from the first with the controls executed — what it would have predicted
//! 0.5 s ago had it known them — and the prediction is compared with where the car got, in the frame of the
//! hindcast's origin state.
//!
//! **The gains** (ridge least squares over the hindcasts with exponential forgetting, `time_constant_s`, each
//! hindcast weighted by the time it stands for, each gain clamped to its `max_*_gain`, 0 turning it off):
//! - `along`: the car moved `1 + along` times the predicted distance;
//! - `course`: its direction of travel turned `1 + course` times the predicted heading change, fitted on the
//!   lateral error against how far that rotation moves the window's end across the origin's heading (fitted
//!   together with `along` where that is on: each moves the end both ways);
//! - `heading`: its heading turned `1 + heading` times the predicted change.
//!
//! Windows that hardly turn carry no weight in `course` and `heading` (their regressors are the turn itself),
//! and the ridge terms hold each gain at 0 until the hindcasts say otherwise. A hindcast more than 0.25 m or
//! 0.25 rad off is left out (the car was moved or hit, the estimate jumped, a slide): no ratio explains it.
//!
//! **The correction.** Every rollout of a solve is corrected before the objective sees it: each step's
//! displacement is turned by `course` times its heading change from the origin and scaled by `1 + along`, each
//! heading change from the origin scaled by `1 + heading`, the speeds by `1 + along` and the yaw rate by
//! `1 + heading`. It is a smooth function of the raw prediction, so the forward-difference Jacobian sees it as
//! part of the model, and it is the same on either turn direction. It is a ratio: an error that is not (the
//! model's lag at turn-in, a slide it does not expect) is beyond it, and the clamps bound what it can do there.
//! Measured (optimizer/README.md "Online model correction"): 11-18 % closer at 1.5 m/s on twelve retrained cars,
//! not better at 2.5 m/s, neutral at 3.5-6 m/s, hence off by default.

use fkd_common::geometry::wrap_angle;
use fkd_common::{Control, State};
use serde::Deserialize;

use crate::commit::Commitment;
use crate::history::StateHistory;
use crate::HISTORY;

/// `[optimizer.correction]`: see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CorrectionConfig {
    pub enabled: bool,
    /// A hindcast this old weighs e⁻¹ of a new one [s].
    pub time_constant_s: f64,
    /// The along gain is clamped to ±this (0: not corrected).
    pub max_along_gain: f64,
    /// The course gain is clamped to ±this (0: not corrected).
    pub max_course_gain: f64,
    /// The heading gain is clamped to ±this (0: not corrected).
    pub max_heading_gain: f64,
    /// Ridge weight holding the along and course gains at 0 [m² s]: 0.05 is 0.2 s of windows moving 0.5 m
    /// (along) or of windows whose course correction moves their end 0.5 m per unit gain (course).
    pub ridge_position_m2s: f64,
    /// Ridge weight holding the heading gain at 0 [rad² s]: 0.05 is 0.2 s of windows turning 0.5 rad.
    pub ridge_heading_rad2s: f64,
}

impl CorrectionConfig {
    /// No correction (the model's predictions as they are).
    pub const OFF: Self = Self {
        enabled: false,
        time_constant_s: 5.0,
        max_along_gain: 0.0,
        max_course_gain: 0.0,
        max_heading_gain: 0.0,
        ridge_position_m2s: 1.0,
        ridge_heading_rad2s: 1.0,
    };
}

/// The longest time one hindcast stands for [s] (a pause in the solves does not make one window count more).
const MAX_WEIGHT_S: f64 = 0.1;

/// A hindcast whose end is farther than this from where the car got [m], or whose heading is farther off than
/// [`MAX_ERROR_RAD`], is not a model's ratio error but something else (the car was moved or hit, the estimate
/// jumped, a slide): it is left out of the fits. The model's largest measured at 2.5 m/s is 0.07 m.
const MAX_ERROR_M: f64 = 0.25;
const MAX_ERROR_RAD: f64 = 0.25;

/// One exponentially forgotten ridge fit of `residual = gain · regressor`.
#[derive(Debug, Clone, Copy, Default)]
struct Fit {
    xx: f64,
    xy: f64,
}

impl Fit {
    fn add(&mut self, keep: f64, w: f64, regressor: f64, residual: f64) {
        self.xx = keep * self.xx + w * regressor * regressor;
        self.xy = keep * self.xy + w * regressor * residual;
    }

    fn gain(&self, ridge: f64, max: f64) -> f64 {
        (self.xy / (self.xx + ridge)).clamp(-max, max)
    }
}

/// The along and course gains fitted together (each moves the end of a turning window both along and across
/// the origin's heading): `residual_k = along · x_k0 + course · x_k1` for the along and the lateral row.
#[derive(Debug, Clone, Copy, Default)]
struct Fit2 {
    xx: [[f64; 2]; 2],
    xy: [f64; 2],
}

impl Fit2 {
    fn add(&mut self, keep: f64, w: f64, x: [f64; 2], residual: f64) {
        for i in 0..2 {
            for j in 0..2 {
                self.xx[i][j] = keep * self.xx[i][j] + w * x[i] * x[j];
            }
            self.xy[i] = keep * self.xy[i] + w * x[i] * residual;
        }
    }

    fn gains(&self, ridge: f64) -> [f64; 2] {
        let (a, b, c, d) = (self.xx[0][0] + ridge, self.xx[0][1], self.xx[1][0], self.xx[1][1] + ridge);
        let det = a * d - b * c;
        [(d * self.xy[0] - b * self.xy[1]) / det, (a * self.xy[1] - c * self.xy[0]) / det]
    }
}

/// The gains of the correction (module docs): in a hindcast, the car moved `1 + along` times the predicted
/// distance, its course turned `1 + course` times the predicted heading change, and its heading turned
/// `1 + heading` times.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Gains {
    pub along: f64,
    pub course: f64,
    pub heading: f64,
}

/// The online estimate of the gains (module docs). No allocation.
#[derive(Debug, Clone, Copy)]
pub struct Correction {
    cfg: CorrectionConfig,
    last_t_ns: Option<u64>,
    /// Along and course together (used when both are corrected).
    position: Fit2,
    /// Course alone, from the lateral row (used when the along gain is off: the along row carries the speed's
    /// errors, which would leak into it).
    course: Fit,
    heading: Fit,
    gains: Gains,
    hindcasts: u64,
    rejected: u64,
}

/// `(x, y)` relative to `o`, in `o`'s frame: (along its heading, to its left).
fn in_frame(o: &State, x: f64, y: f64) -> (f64, f64) {
    rotated_into(o.theta, x - o.x, y - o.y)
}

/// The vector `(dx, dy)` in a frame facing `theta`: (along it, to its left).
fn rotated_into(theta: f64, dx: f64, dy: f64) -> (f64, f64) {
    let (s, c) = theta.sin_cos();
    (c * dx + s * dy, -s * dx + c * dy)
}

impl Correction {
    pub fn new(cfg: CorrectionConfig) -> Self {
        Self {
            cfg,
            last_t_ns: None,
            position: Fit2::default(),
            course: Fit::default(),
            heading: Fit::default(),
            gains: Gains::default(),
            hindcasts: 0,
            rejected: 0,
        }
    }

    pub fn enabled(&self) -> bool {
        let c = &self.cfg;
        c.enabled && (c.max_along_gain > 0.0 || c.max_course_gain > 0.0 || c.max_heading_gain > 0.0)
    }

    /// The gains in force.
    pub fn gains(&self) -> Gains {
        self.gains
    }

    /// Hindcasts taken since the last reset.
    pub fn hindcasts(&self) -> u64 {
        self.hindcasts
    }

    /// Hindcasts left out since the last reset: too far off to be the model's ratio error (`MAX_ERROR_M`).
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Forgets every hindcast (a new run, or the car was moved): the gains are 0 again.
    pub fn reset(&mut self) {
        *self = Self::new(self.cfg);
    }

    /// One hindcast at `t_ns` (its newest state's time): from `origin`, the raw model predicted `predicted`
    /// (step by step) where the car reached `actual` at its end. Hindcasts not newer than the last are ignored.
    pub fn update(&mut self, t_ns: u64, origin: &State, predicted: &[State], actual: &State) {
        let Some(end) = predicted.last() else { return };
        if !(self.enabled() && origin.is_finite() && actual.is_finite() && predicted.iter().all(State::is_finite)) {
            return;
        }
        let w = match self.last_t_ns {
            Some(t) if t_ns <= t => return,
            Some(t) => ((t_ns - t) as f64 * 1e-9).min(MAX_WEIGHT_S),
            None => MAX_WEIGHT_S,
        };
        self.last_t_ns = Some(t_ns);
        let (ap, lp) = in_frame(origin, end.x, end.y);
        let (aa, la) = in_frame(origin, actual.x, actual.y);
        let heading_error = wrap_angle(actual.theta - end.theta);
        if (aa - ap).hypot(la - lp) > MAX_ERROR_M || heading_error.abs() > MAX_ERROR_RAD {
            self.rejected += 1;
            return;
        }
        self.hindcasts += 1;
        let keep = (-w / self.cfg.time_constant_s).exp();
        // How far the corrections of `apply` move the end along and across the origin's heading per unit gain
        // (their derivatives at 0): the along gain scales every step's displacement, the course gain turns
        // each by its heading change from the origin.
        let (mut turn_along, mut turn_lateral) = (0.0, 0.0);
        let mut prev = *origin;
        for s in predicted {
            let turn = 0.5 * ((s.theta - origin.theta) + (prev.theta - origin.theta));
            let (a, l) = rotated_into(origin.theta, s.x - prev.x, s.y - prev.y);
            (turn_along, turn_lateral) = (turn_along - turn * l, turn_lateral + turn * a);
            prev = *s;
        }
        self.position.add(keep, w, [ap, turn_along], aa - ap);
        self.position.add(1.0, w, [lp, turn_lateral], la - lp);
        self.course.add(keep, w, turn_lateral, la - lp);
        let tp = wrap_angle(end.theta - origin.theta);
        self.heading.add(keep, w, tp, wrap_angle(actual.theta - origin.theta) - tp);
        let c = &self.cfg;
        let (along, course) = if c.max_along_gain > 0.0 {
            let [h, g] = self.position.gains(c.ridge_position_m2s);
            (h.clamp(-c.max_along_gain, c.max_along_gain), g.clamp(-c.max_course_gain, c.max_course_gain))
        } else {
            (0.0, self.course.gain(c.ridge_position_m2s, c.max_course_gain))
        };
        self.gains = Gains { along, course, heading: self.heading.gain(c.ridge_heading_rad2s, c.max_heading_gain) };
    }

    /// Corrects rollouts from `origin` in place: `states` holds candidates of `n` states each, one after another.
    /// Each step's displacement is turned by `course` times its heading change from the origin and scaled by
    /// `1 + along`, each heading change from the origin is scaled by `1 + heading`; the velocities follow
    /// (body frame: vx and vy by `1 + along`, the yaw rate by `1 + heading`).
    pub fn apply(&self, origin: &State, states: &mut [State], n: usize) {
        if !self.enabled() || self.gains == Gains::default() || n == 0 {
            return;
        }
        apply_gains(self.gains, origin, states, n);
    }
}

fn apply_gains(g: Gains, origin: &State, states: &mut [State], n: usize) {
    for cand in states.chunks_mut(n) {
        let (mut raw_prev, mut out_prev) = (*origin, *origin);
        for s in cand.iter_mut() {
            let raw = *s;
            let turn = 0.5 * ((raw.theta - origin.theta) + (raw_prev.theta - origin.theta));
            let (sin, cos) = (g.course * turn).sin_cos();
            let (dx, dy) = ((raw.x - raw_prev.x) * (1.0 + g.along), (raw.y - raw_prev.y) * (1.0 + g.along));
            s.x = out_prev.x + cos * dx - sin * dy;
            s.y = out_prev.y + sin * dx + cos * dy;
            s.theta = origin.theta + (1.0 + g.heading) * (raw.theta - origin.theta);
            s.vx = raw.vx * (1.0 + g.along);
            s.vy = raw.vy * (1.0 + g.along);
            s.omega = raw.omega * (1.0 + g.heading);
            raw_prev = raw;
            out_prev = *s;
        }
    }
}

/// The inputs of one hindcast: the last `2 HISTORY` states at τ (the newest is the next plan's origin), the
/// controls the executor sent over the second half, and those over the first half where they are known (the
/// input of a model of layout v2). Filled by the process and the lockstep from what they already keep.
#[derive(Debug, Clone)]
pub struct Hindcast {
    states: [State; 2 * HISTORY],
    before_past: [Control; HISTORY],
    before_known: bool,
    executed: [Control; HISTORY],
    t_origin_ns: u64,
}

impl Default for Hindcast {
    fn default() -> Self {
        Self::new()
    }
}

impl Hindcast {
    pub fn new() -> Self {
        Self {
            states: [State::default(); 2 * HISTORY],
            before_past: [Control::default(); HISTORY],
            before_known: false,
            executed: [Control::default(); HISTORY],
            t_origin_ns: 0,
        }
    }

    /// Fills it from the state history and the executor's actuations; `false` (nothing to hindcast) when the
    /// history is shorter than `2 HISTORY` steps of `tau_ns` or the controls over its second half are not known.
    pub fn fill(&mut self, history: &StateHistory, commitment: &Commitment, tau_ns: u64) -> bool {
        let Ok(t0) = history.resample_into(tau_ns, &mut self.states) else { return false };
        if !commitment.past(t0, &mut self.executed) {
            return false;
        }
        self.before_known =
            t0.checked_sub(HISTORY as u64 * tau_ns).is_some_and(|t| commitment.past(t, &mut self.before_past));
        self.t_origin_ns = t0;
        true
    }

    /// The newest state's time (the next plan's origin).
    pub fn t_origin_ns(&self) -> u64 {
        self.t_origin_ns
    }

    /// The first half: the hindcast's history (its last state is the hindcast's origin).
    pub fn before(&self) -> &[State; HISTORY] {
        self.states[..HISTORY].try_into().expect("HISTORY states")
    }

    /// The second half: what the car did (the next plan's history).
    pub fn after(&self) -> &[State; HISTORY] {
        self.states[HISTORY..].try_into().expect("HISTORY states")
    }

    /// The controls in force over the first half, where known.
    pub fn before_past(&self) -> Option<&[Control; HISTORY]> {
        self.before_known.then_some(&self.before_past)
    }

    /// The controls in force over the second half, step by step.
    pub fn executed(&self) -> &[Control; HISTORY] {
        &self.executed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn on() -> CorrectionConfig {
        CorrectionConfig {
            enabled: true,
            time_constant_s: 5.0,
            max_along_gain: 0.2,
            max_course_gain: 0.2,
            max_heading_gain: 0.2,
            ridge_position_m2s: 0.001,
            ridge_heading_rad2s: 0.001,
        }
    }

    /// An arc from `o`: heading change `turn` over `n` steps of `len` metres each.
    fn arc(o: &State, turn: f64, len: f64, n: usize) -> Vec<State> {
        let mut out = Vec::new();
        let (mut x, mut y, mut th) = (o.x, o.y, o.theta);
        for _ in 0..n {
            let mid = th + 0.5 * turn / n as f64;
            x += len * mid.cos();
            y += len * mid.sin();
            th += turn / n as f64;
            out.push(State { x, y, theta: th, vx: len / 0.05, vy: 0.0, omega: turn / n as f64 / 0.05 });
        }
        out
    }

    /// What the car drove: `predicted` corrected by `g`.
    fn driven(g: Gains, o: &State, predicted: &[State]) -> Vec<State> {
        let mut a = predicted.to_vec();
        apply_gains(g, o, &mut a, predicted.len());
        a
    }

    const TRUE: Gains = Gains { along: 0.01, course: 0.05, heading: -0.03 };

    #[test]
    fn the_gains_converge_to_those_of_the_car() {
        let mut c = Correction::new(on());
        // Left and right turns from origins facing every way.
        for k in 0..500u64 {
            let sign = if (k / 50) % 2 == 0 { 1.0 } else { -1.0 };
            let o = State { x: 0.3 * k as f64, y: -2.0, theta: 0.01 * k as f64, ..Default::default() };
            let p = arc(&o, sign * 0.5, 0.075, 10);
            let a = *driven(TRUE, &o, &p).last().unwrap();
            c.update(k * 20_000_000, &o, &p, &a);
        }
        let g = c.gains();
        assert!((g.along - TRUE.along).abs() < 0.001, "{g:?}");
        assert!((g.course - TRUE.course).abs() < 0.003, "{g:?}");
        assert!((g.heading - TRUE.heading).abs() < 0.001, "{g:?}");
        c.reset();
        assert_eq!(c.gains(), Gains::default());
        assert_eq!(c.hindcasts(), 0);
    }

    #[test]
    fn straight_driving_says_nothing_about_the_turn_and_the_clamps_hold() {
        let mut c = Correction::new(on());
        let o = State::default();
        for k in 0..200u64 {
            let p = arc(&o, 0.0, 0.075, 10);
            // Heading and lateral noise on a straight line.
            let mut a = p[9];
            let e = if k % 2 == 0 { 1.0 } else { -1.0 };
            (a.theta, a.y) = (0.01 * e, 0.005 * e);
            c.update(k * 20_000_000, &o, &p, &a);
        }
        assert_eq!(c.gains().heading, 0.0, "no turn predicted: no heading gain");
        assert_eq!(c.gains().course, 0.0, "no turn predicted: no course gain");
        // A car that turns a third more than predicted: the gains stop at their clamps.
        for k in 200..400u64 {
            let p = arc(&o, 0.3, 0.075, 10);
            let a = arc(&o, 0.4, 0.075, 10)[9];
            c.update(k * 20_000_000, &o, &p, &a);
        }
        assert_eq!((c.gains().course, c.gains().heading), (0.2, 0.2));
        // The car moved by hand (0.5 m off the prediction): left out, the gains stay.
        let before = (c.gains(), c.hindcasts());
        let mut moved = arc(&o, 0.3, 0.075, 10)[9];
        moved.x += 0.5;
        c.update(400 * 20_000_000, &o, &arc(&o, 0.3, 0.075, 10), &moved);
        assert_eq!((c.gains(), c.hindcasts(), c.rejected()), (before.0, before.1, 1));
        // Off: nothing is learnt, nothing is corrected.
        let off = CorrectionConfig { max_along_gain: 0.0, max_course_gain: 0.0, max_heading_gain: 0.0, ..on() };
        let mut off = Correction::new(off);
        off.update(0, &o, &arc(&o, 0.3, 0.075, 10), &arc(&o, 0.6, 0.075, 10)[9]);
        assert_eq!(off.gains(), Gains::default());
        assert!(!off.enabled());
        let mut states = arc(&o, 0.3, 0.075, 10);
        let raw = states.clone();
        off.apply(&o, &mut states, 10);
        assert_eq!(states, raw);
    }

    #[test]
    fn the_correction_moves_a_predicted_rollout_onto_the_driven_one() {
        let mut c = Correction::new(on());
        let o = State { x: 1.0, y: 2.0, theta: 2.5, ..Default::default() };
        for k in 0..2000u64 {
            let p = arc(&o, 0.4, 0.06, 10);
            c.update(k * 20_000_000, &o, &p, &driven(TRUE, &o, &p)[9]);
        }
        // Two candidates of 20 steps (longer than the hindcasts): a left and a right arc.
        let raw: Vec<State> = arc(&o, 0.8, 0.06, 20).into_iter().chain(arc(&o, -0.8, 0.06, 20)).collect();
        let mut states = raw.clone();
        c.apply(&o, &mut states, 20);
        for (cand, want) in
            [(&states[..20], driven(TRUE, &o, &raw[..20])), (&states[20..], driven(TRUE, &o, &raw[20..]))]
        {
            for (s, w) in cand.iter().zip(&want) {
                assert!((s.x - w.x).abs() < 1e-3 && (s.y - w.y).abs() < 1e-3, "{s:?} against {w:?}");
                assert!((s.theta - w.theta).abs() < 1e-3, "{s:?} against {w:?}");
            }
        }
    }
}
