//! The `ForwardModel` trait: what the optimizer (and the evaluation) asks of any dynamics model, and the two
//! models that need no learning: the kinematic bicycle (the ablation) and constant velocity (the floor).
//! The learned FKD over ONNX Runtime implements the same trait (`onnx_model::OnnxFkd`); the simulator's true dynamics
//! do too (the oracle, with the optimizer issue).

use fkd_common::{Control, State};

/// States of history a model call sees (t_model / tau = 0.5 s / 0.05 s).
pub const HISTORY: usize = 10;
/// Steps one model call predicts.
pub const CHUNK: usize = 10;
/// Floats per state and per control in the model's tensors.
pub const STATE_DIM: usize = 6;
pub const CONTROL_DIM: usize = 2;

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{what}: got {got}, expected {expected}")]
    Shape { what: &'static str, got: usize, expected: String },
    #[error("the model produced a non-finite state at candidate {candidate}, step {step}")]
    NonFinite { candidate: usize, step: usize },
    #[error("model {path}: {reason}")]
    Load { path: String, reason: String },
    #[error("model inference failed: {0}")]
    Runtime(String),
}

/// A dynamics model: rolls out control sequences from state histories, many candidates per call.
pub trait ForwardModel {
    /// A short name for tables and logs.
    fn name(&self) -> &str;

    /// The control step the model was made for [s].
    fn tau_s(&self) -> f64;

    /// For each candidate `b` in `0..batch` (`batch = controls.len() / n`): rolls `controls[b*n..(b+1)*n]`
    /// out from `histories[b]` (or from `histories[0]` for every candidate when one history is given) and
    /// writes the `n` predicted states, world frame, to `out[b*n..(b+1)*n]`. Histories are the last
    /// [`HISTORY`] states at `tau`, oldest first, newest last; `controls[b*n + i]` applies over step `i`.
    /// `past[b]` (or `past[0]` for all) are the controls executed over the history's steps, oldest first
    /// (`past[b][HISTORY - 1]` drove the car into the newest state); a model that does not use them (the
    /// paper's FKD layout v1, the bicycle) ignores them. Where they are not known, pass
    /// [`crate::features::implied_past_controls`].
    fn rollout(
        &mut self,
        histories: &[[State; HISTORY]],
        past: &[[Control; HISTORY]],
        controls: &[Control],
        n: usize,
        out: &mut [State],
    ) -> Result<(), ModelError>;
}

/// Checks the shapes of a `rollout` call; returns the batch size.
pub fn check_rollout_shapes(
    histories: &[[State; HISTORY]],
    past: &[[Control; HISTORY]],
    controls: &[Control],
    n: usize,
    out: &[State],
) -> Result<usize, ModelError> {
    if n == 0 || controls.is_empty() || !controls.len().is_multiple_of(n) {
        return Err(ModelError::Shape {
            what: "controls",
            got: controls.len(),
            expected: format!("a non-zero multiple of n = {n}"),
        });
    }
    let batch = controls.len() / n;
    if histories.len() != 1 && histories.len() != batch {
        return Err(ModelError::Shape { what: "histories", got: histories.len(), expected: format!("1 or {batch}") });
    }
    if past.len() != 1 && past.len() != batch {
        return Err(ModelError::Shape { what: "past controls", got: past.len(), expected: format!("1 or {batch}") });
    }
    if out.len() != controls.len() {
        return Err(ModelError::Shape { what: "out", got: out.len(), expected: format!("{}", controls.len()) });
    }
    Ok(batch)
}

/// Candidate `b`'s history: its own, or the one shared by all candidates.
pub fn history_of(histories: &[[State; HISTORY]], b: usize) -> &[State; HISTORY] {
    &histories[if histories.len() == 1 { 0 } else { b }]
}

/// Candidate `b`'s past controls: its own, or the ones shared by all candidates.
pub fn past_of(past: &[[Control; HISTORY]], b: usize) -> &[Control; HISTORY] {
    &past[if past.len() == 1 { 0 } else { b }]
}

/// The leading steps candidate `b` shares with candidate 0 in a `rollout` call: where its history and past
/// controls are candidate 0's, the number of its first controls equal to candidate 0's (`n` if all are); 0 for
/// candidate 0 itself or another origin. A deterministic model gives these steps candidate 0's states, so it
/// need not roll them out again (a forward-difference Jacobian's column changes one control: the oracle's
/// plant copies, the FKD's chunks).
pub fn steps_shared_with_first(
    histories: &[[State; HISTORY]],
    past: &[[Control; HISTORY]],
    controls: &[Control],
    n: usize,
    b: usize,
) -> usize {
    if b == 0 || history_of(histories, b) != history_of(histories, 0) || past_of(past, b) != past_of(past, 0) {
        return 0;
    }
    (0..n).find(|&i| controls[b * n + i] != controls[i]).unwrap_or(n)
}

/// The kinematic bicycle: the car does exactly the commanded `(v, omega)`, within the steering limit
/// (`|omega| <= |v| * kappa_max`), integrated exactly along arcs. No slip, no lag, no speed dynamics: the
/// model the paper's learned one is compared against.
#[derive(Debug, Clone)]
pub struct KinematicBicycle {
    pub tau_s: f64,
    /// Largest curvature the steering allows: tan(max steer) / wheelbase [1/m].
    pub kappa_max: f64,
}

impl KinematicBicycle {
    pub fn new(tau_s: f64, wheelbase_m: f64, max_steer_rad: f64) -> Self {
        Self { tau_s, kappa_max: max_steer_rad.tan() / wheelbase_m }
    }

    fn step(&self, s: &State, c: &Control) -> State {
        let v = c.v;
        let lim = v.abs() * self.kappa_max;
        let w = c.omega.clamp(-lim, lim);
        let t = self.tau_s;
        let th = s.theta;
        let (x, y) = if w.abs() < 1e-9 {
            (s.x + v * t * th.cos(), s.y + v * t * th.sin())
        } else {
            let r = v / w;
            (s.x + r * ((th + w * t).sin() - th.sin()), s.y - r * ((th + w * t).cos() - th.cos()))
        };
        State { x, y, theta: th + w * t, vx: v, vy: 0.0, omega: w }
    }
}

impl ForwardModel for KinematicBicycle {
    fn name(&self) -> &str {
        "kinematic bicycle"
    }
    fn tau_s(&self) -> f64 {
        self.tau_s
    }
    fn rollout(
        &mut self,
        histories: &[[State; HISTORY]],
        past: &[[Control; HISTORY]],
        controls: &[Control],
        n: usize,
        out: &mut [State],
    ) -> Result<(), ModelError> {
        let batch = check_rollout_shapes(histories, past, controls, n, out)?;
        for b in 0..batch {
            let mut s = history_of(histories, b)[HISTORY - 1];
            for i in 0..n {
                s = self.step(&s, &controls[b * n + i]);
                out[b * n + i] = s;
            }
        }
        Ok(())
    }
}

/// Constant velocity: the newest state's body twist held, controls ignored (the floor any model must beat).
#[derive(Debug, Clone)]
pub struct ConstantVelocity {
    pub tau_s: f64,
}

impl ForwardModel for ConstantVelocity {
    fn name(&self) -> &str {
        "constant velocity"
    }
    fn tau_s(&self) -> f64 {
        self.tau_s
    }
    fn rollout(
        &mut self,
        histories: &[[State; HISTORY]],
        past: &[[Control; HISTORY]],
        controls: &[Control],
        n: usize,
        out: &mut [State],
    ) -> Result<(), ModelError> {
        let batch = check_rollout_shapes(histories, past, controls, n, out)?;
        for b in 0..batch {
            let s0 = history_of(histories, b)[HISTORY - 1];
            let mut s = s0;
            let sub = 10;
            let h = self.tau_s / sub as f64;
            for i in 0..n {
                for _ in 0..sub {
                    let (sn, cs) = s.theta.sin_cos();
                    s.x += (s0.vx * cs - s0.vy * sn) * h;
                    s.y += (s0.vx * sn + s0.vy * cs) * h;
                    s.theta += s0.omega * h;
                }
                out[b * n + i] = s;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NO_PAST: [Control; HISTORY] = [Control { v: 0.0, omega: 0.0 }; HISTORY];

    fn hist(s: State) -> [State; HISTORY] {
        [s; HISTORY]
    }

    #[test]
    fn bicycle_drives_the_commanded_circle() {
        let mut m = KinematicBicycle::new(0.05, 0.324, 0.49);
        let n = 126; // 6.3 s at 1 m/s on a 2 m radius: one full lap is 4 pi s
        let controls = vec![Control { v: 1.0, omega: 0.5 }; n];
        let mut out = vec![State::default(); n];
        m.rollout(&[hist(State::default())], &[NO_PAST], &controls, n, &mut out).unwrap();
        for s in &out {
            let r = s.x.hypot(s.y - 2.0);
            assert!((r - 2.0).abs() < 1e-9, "radius {r}");
        }
        assert!((out[n - 1].theta - 0.5 * 0.05 * n as f64).abs() < 1e-9);
    }

    #[test]
    fn bicycle_respects_the_steering_limit_and_batches() {
        let mut m = KinematicBicycle::new(0.05, 0.324, 0.49);
        let controls = [Control { v: 1.0, omega: 10.0 }, Control { v: 2.0, omega: 0.0 }];
        let mut out = [State::default(); 2];
        m.rollout(&[hist(State::default())], &[NO_PAST], &controls, 1, &mut out).unwrap();
        assert!((out[0].omega - m.kappa_max).abs() < 1e-12);
        assert!((out[1].x - 0.1).abs() < 1e-12 && out[1].y == 0.0);
    }

    #[test]
    fn constant_velocity_ignores_controls() {
        let mut m = ConstantVelocity { tau_s: 0.05 };
        let s0 = State { vx: 2.0, ..Default::default() };
        let mut out = [State::default(); 20];
        m.rollout(&[hist(s0)], &[NO_PAST], &[Control { v: 0.0, omega: 3.0 }; 20], 20, &mut out).unwrap();
        assert!((out[19].x - 2.0).abs() < 1e-9 && out[19].theta == 0.0);
    }

    #[test]
    fn shapes_are_checked_with_clear_errors() {
        let mut m = ConstantVelocity { tau_s: 0.05 };
        let mut out = [State::default(); 3];
        let e = m.rollout(&[hist(State::default()); 2], &[NO_PAST], &[Control::default(); 3], 3, &mut out).unwrap_err();
        assert!(e.to_string().contains("histories"), "{e}");
        let e = m.rollout(&[hist(State::default())], &[NO_PAST], &[Control::default(); 3], 2, &mut out).unwrap_err();
        assert!(e.to_string().contains("multiple of n = 2"), "{e}");
        let e = m.rollout(&[hist(State::default())], &[NO_PAST; 2], &[Control::default(); 3], 1, &mut out).unwrap_err();
        assert!(e.to_string().contains("past controls"), "{e}");
    }
}
