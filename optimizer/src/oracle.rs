//! The oracle: [`SimOracle`], a [`ForwardModel`] that rolls control sequences out through the simulator's
//! true dynamics (`fkd_sim::plant::Car`, SimParams) behind the executor's own control mapping
//! (`fkd_executor::core::ExecutorCore`: speed clip and rate limits, κ = ω / max(|v|, 0.3), δ = atan(L κ),
//! steering rate limit, calibration to ERPM and servo, the same rounding the VESC frames apply). So it predicts
//! what the commanded `(v, ω)` really do to the simulated car: the bound on what any learned model can reach.
//! Deterministic and noise-free.
//!
//! **Hidden state.** The plant has state a [`State`] does not carry; from the newest history state ξ:
//! - pose and twist: ξ (rear-axle pose, continuous heading, body `vx, vy, ω`, converted to the centre of mass);
//! - steering angle (servo, its rate limiter and lag all at rest there): the kinematic `δ = atan(L ω / vx)`
//!   for `|vx| ≥ 0.3 m/s`, else 0 (under understeer at speed the true angle is somewhat larger);
//! - ESC: driving, its set-point at the present motor speed, the PI integral zero (the drag-balancing share
//!   of the integral builds up again within about 0.1 s);
//! - executor rate limiters: last commanded speed = ξ's `vx`, last steering = the δ above.
//!
//! The firmware's command timeout does not apply (the executor refreshes the motor command every period).

use fkd_common::config::{Calibration, ConfigFile};
use fkd_common::{actuation_mode, Control, ControlQueue, State};
use fkd_executor::core::{ExecutorConfig, ExecutorCore};
use fkd_sim::{Car, SimParams};

use crate::{ForwardModel, ModelError, HISTORY};
use fkd_learn::model::{check_rollout_shapes, history_of, steps_shared_with_first};

/// The simulated car behind the executor's mapping, stepped one control period at a time. The oracle's core,
/// and a car for closed-loop tests.
#[derive(Clone)]
pub struct SimCar {
    pub car: Car,
    pub exec: ExecutorCore,
    cal: Calibration,
    queue: ControlQueue,
    tau_ns: u64,
    substeps: u64,
    t_ns: u64,
}

impl SimCar {
    /// A car at rest at `params`' initial pose; one control lasts `tau_s`.
    pub fn new(params: &SimParams, exec: ExecutorConfig, cal: Calibration, tau_s: f64) -> Self {
        let tau_ns = (tau_s * 1e9).round() as u64;
        let substeps = ((tau_s * params.physics_hz).round() as u64).max(1);
        let queue = ControlQueue { len: 1, dt_ns: tau_ns, ..Default::default() };
        Self { car: Car::new(params), exec: ExecutorCore::new(exec, cal), cal, queue, tau_ns, substeps, t_ns: 0 }
    }

    /// From the built-in configuration (`[sim]`, `[executor]`, `[calibration]`).
    pub fn from_config(cfg: &ConfigFile, tau_s: f64) -> Result<Self, String> {
        let p = SimParams::from_config(cfg).map_err(|e| e.to_string())?;
        let e: ExecutorConfig = cfg.section("executor").map_err(|e| e.to_string())?;
        let c: Calibration = cfg.section("calibration").map_err(|e| e.to_string())?;
        Ok(Self::new(&p, e, c, tau_s))
    }

    /// Puts the car in state `s` with the hidden state estimated as the module doc says.
    pub fn set_state(&mut self, s: &State) {
        let steer = if s.vx.abs() >= 0.3 {
            (self.cal.wheelbase_m * s.omega / s.vx).atan().clamp(-self.cal.max_steer(), self.cal.max_steer())
        } else {
            0.0
        };
        // The ESC is driving (set_state then puts its set-point at the motor speed).
        let erpm = if s.vx == 0.0 { 0.0 } else { self.cal.erpm_for_speed(s.vx) };
        self.car.set_rpm(erpm.round());
        self.car.set_state(s, steer);
        self.exec.seed(s.vx, steer);
    }

    /// Applies `c` for one period as the executor would (DRIVE; a non-finite control brakes).
    pub fn step(&mut self, c: Control) {
        self.queue.controls[0] = c;
        self.queue.t_start_ns = self.t_ns;
        self.queue.t_pub_ns = self.t_ns; // a fresh queue every period (the executor ignores stale ones)
        let act = self.exec.step(Some(&self.queue), self.t_ns, self.t_ns);
        if act.mode == actuation_mode::BRAKE {
            self.car.set_brake(act.brake_current);
        } else {
            self.car.set_rpm(act.erpm.round());
        }
        // SET_SERVO_POS carries the position × 1000 as an integer.
        self.car.set_servo((act.servo * 1000.0).round() / 1000.0);
        for _ in 0..self.substeps {
            self.car.step();
        }
        self.t_ns += self.tau_ns;
    }

    /// The rear-axle state with the continuous heading (as the estimator reports it).
    pub fn state(&self) -> State {
        State { theta: self.car.heading_unwrapped(), ..self.car.state() }
    }
}

/// The simulator's true dynamics as a [`ForwardModel`].
///
/// **Shared prefixes.** A candidate whose history equals candidate 0's and whose first `j` controls equal
/// candidate 0's ([`steps_shared_with_first`]; a forward-difference Jacobian's column changes one control) is in
/// candidate 0's plant state after those `j` steps, hidden state included, so its rollout starts there from a
/// copy of candidate 0's car instead of from ξ: the same states bit for bit (the plant is deterministic), about
/// half the plant steps of a Jacobian.
pub struct SimOracle {
    template: SimCar,
    car: SimCar,
    /// Candidate 0's car before each of its steps (`prefix[i]`: after `i` steps).
    prefix: Vec<SimCar>,
    tau_s: f64,
}

impl SimOracle {
    pub fn new(params: &SimParams, exec: ExecutorConfig, cal: Calibration, tau_s: f64) -> Self {
        let template = SimCar::new(params, exec, cal, tau_s);
        Self { car: template.clone(), prefix: Vec::new(), template, tau_s }
    }

    /// From `[sim]`, `[executor]` and `[calibration]` of `cfg`.
    /// `[optimizer.oracle] physics_hz` (when not 0) replaces the plant's integration rate: cheaper rollouts
    /// for long sweeps (`oracle_rate_changes_predictions_by_millimetres` measures what it changes).
    pub fn from_config(cfg: &ConfigFile, tau_s: f64) -> Result<Self, String> {
        let o: crate::config::OracleConfig = cfg.section("optimizer.oracle").map_err(|e| e.to_string())?;
        let mut p = SimParams::from_config(cfg).map_err(|e| e.to_string())?;
        if o.physics_hz > 0.0 {
            p.physics_hz = o.physics_hz;
        }
        let e: ExecutorConfig = cfg.section("executor").map_err(|e| e.to_string())?;
        let c: Calibration = cfg.section("calibration").map_err(|e| e.to_string())?;
        let template = SimCar::new(&p, e, c, tau_s);
        Ok(Self { car: template.clone(), prefix: Vec::new(), template, tau_s })
    }
}

impl ForwardModel for SimOracle {
    fn name(&self) -> &str {
        "sim oracle"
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
        if self.prefix.len() < n {
            self.prefix.resize(n, self.template.clone());
        }
        for b in 0..batch {
            let xi = history_of(histories, b)[HISTORY - 1];
            let shared = steps_shared_with_first(histories, past, controls, n, b);
            if shared == n {
                out.copy_within(0..n, b * n);
                continue;
            }
            out.copy_within(0..shared, b * n);
            if shared > 0 {
                self.car.clone_from(&self.prefix[shared]);
            } else {
                self.car.clone_from(&self.template);
                self.car.set_state(&xi);
            }
            for i in shared..n {
                if b == 0 {
                    self.prefix[i].clone_from(&self.car);
                }
                self.car.step(controls[b * n + i]);
                let s = self.car.state();
                if !s.is_finite() {
                    return Err(ModelError::NonFinite { candidate: b, step: i });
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

    #[test]
    fn oracle_rate_changes_predictions_by_millimetres() {
        // 1 s of hard driving (5 m/s, steering sweeping past the friction limit) at the plant's 1 kHz and at
        // the cheaper 500 Hz of [optimizer.oracle] physics_hz: the states differ by millimetres (at 250 Hz by
        // 0.21 m: the tires at the limit are stiff for the integrator).
        let base = ConfigFile::builtin();
        let mut fast = base.clone();
        fast.apply_str("[optimizer.oracle]\nphysics_hz = 500.0\n", "test").unwrap();
        let s0 = State { vx: 4.0, ..Default::default() };
        let n = 20;
        let c: Vec<Control> = (0..n).map(|i| Control { v: 5.0, omega: 5.0 * 1.5 * (0.3 * i as f64).sin() }).collect();
        let roll = |cfg: &ConfigFile| {
            let mut o = SimOracle::from_config(cfg, 0.05).unwrap();
            let mut out = vec![State::default(); n];
            o.rollout(&[[s0; HISTORY]], &[[Control::default(); HISTORY]], &c, n, &mut out).unwrap();
            out
        };
        let (a, b) = (roll(&base), roll(&fast));
        let worst = a.iter().zip(&b).map(|(p, q)| (p.x - q.x).hypot(p.y - q.y)).fold(0.0, f64::max);
        let lateral = a.iter().map(|s| (s.vx * s.omega).abs()).fold(0.0, f64::max);
        assert!(lateral > 8.0, "the run reaches the friction limit: {lateral} m/s²");
        assert!(worst < 0.005, "largest position difference {worst} m");
    }

    #[test]
    fn the_oracle_holds_a_steady_circle_and_is_deterministic() {
        let cfg = ConfigFile::builtin();
        let mut o = SimOracle::from_config(&cfg, 0.05).unwrap();
        // Steady on a 2 m circle at 1 m/s (the plant's radius is the kinematic one within a few % here).
        let s0 = State { x: 0.0, y: 0.0, theta: 0.3, vx: 1.0, vy: 0.0, omega: 0.5 };
        let h = [[s0; HISTORY]];
        let p = [[Control { v: 1.0, omega: 0.5 }; HISTORY]];
        let n = 20;
        let c = vec![Control { v: 1.0, omega: 0.5 }; n];
        let mut a = vec![State::default(); n];
        let mut b = vec![State::default(); n];
        o.rollout(&h, &p, &c, n, &mut a).unwrap();
        o.rollout(&h, &p, &c, n, &mut b).unwrap();
        assert_eq!(a, b, "deterministic");
        let end = a[n - 1];
        assert!((end.vx - 1.0).abs() < 0.05, "speed held: {end:?}");
        assert!((end.theta - (0.3 + 0.5)).abs() < 0.08, "turned 0.5 rad in 1 s: {end:?}");
        // Centre of the circle: 2 m to the left of the start.
        let (cx, cy) = (-2.0 * 0.3f64.sin(), 2.0 * 0.3f64.cos());
        for s in &a {
            let r = (s.x - cx).hypot(s.y - cy);
            assert!((r - 2.0).abs() < 0.06, "radius {r} at {s:?}");
        }
    }

    #[test]
    fn the_oracle_brakes_with_the_esc_ramp() {
        let mut o = SimOracle::from_config(&ConfigFile::builtin(), 0.05).unwrap();
        let s0 = State { vx: 3.0, ..Default::default() };
        let n = 60;
        let mut out = vec![State::default(); n];
        o.rollout(&[[s0; HISTORY]], &[[Control::default(); HISTORY]], &vec![Control::default(); n], n, &mut out)
            .unwrap();
        // The executor ramps the command down at 8 m/s²: about 0.4 s to zero.
        assert!(out[3].vx > 1.0, "{:?}", out[3]);
        // The speed loop overshoots through zero (its integral), then settles at rest: the true plant's way.
        assert!(out[12].vx < 0.0 && out.iter().all(|s| s.vx > -0.5), "{:?}", out[12]);
        assert!(out[n - 1].vx.abs() < 0.01 && (0.4..1.0).contains(&out[n - 1].x), "{:?}", out[n - 1]);
    }

    #[test]
    fn candidates_sharing_candidate_0s_first_controls_get_their_own_rollouts() {
        // A batch shaped like a Jacobian at the friction limit: candidate 0, candidates that change one control
        // at step 0 / 7 / 19, one equal to candidate 0, one from another origin with candidate 0's controls.
        // Each equals its rollout alone, bit for bit (the shared prefix is a copy of candidate 0's car, hidden
        // state included), and a changed control at step j leaves steps < j as candidate 0's.
        let mut o = SimOracle::from_config(&ConfigFile::builtin(), 0.05).unwrap();
        let n = 20;
        let s0 = State { vx: 4.0, omega: 2.0, ..Default::default() };
        let s1 = State { vy: 0.1, ..s0 };
        let base: Vec<Control> = (0..n).map(|i| Control { v: 5.0, omega: 7.0 * (0.3 * i as f64).sin() }).collect();
        let changed = |j: usize| {
            let mut c = base.clone();
            c[j].omega += 0.5;
            c
        };
        let cands = [
            (s0, base.clone()),
            (s0, changed(0)),
            (s0, changed(7)),
            (s0, changed(19)),
            (s0, base.clone()),
            (s1, base.clone()),
        ];
        let hist: Vec<[State; HISTORY]> = cands.iter().map(|(s, _)| [*s; HISTORY]).collect();
        let past = vec![[Control::default(); HISTORY]; cands.len()];
        let controls: Vec<Control> = cands.iter().flat_map(|(_, c)| c.iter().copied()).collect();
        let mut batch = vec![State::default(); cands.len() * n];
        o.rollout(&hist, &past, &controls, n, &mut batch).unwrap();
        for (b, (s, c)) in cands.iter().enumerate() {
            let mut alone = vec![State::default(); n];
            SimOracle::from_config(&ConfigFile::builtin(), 0.05)
                .unwrap()
                .rollout(&[[*s; HISTORY]], &past[..1], c, n, &mut alone)
                .unwrap();
            assert_eq!(&batch[b * n..(b + 1) * n], &alone[..], "candidate {b}");
        }
        let lateral = batch[..n].iter().map(|s| (s.vx * s.omega).abs()).fold(0.0, f64::max);
        assert!(lateral > 8.0, "the run reaches the friction limit: {lateral} m/s²");
        assert_eq!(&batch[2 * n..2 * n + 7], &batch[..7], "steps before the changed control are candidate 0's");
        assert_ne!(batch[2 * n + 7], batch[7], "the changed control's step differs");
        assert_ne!(batch[5 * n], batch[0], "another origin shares nothing");
    }
}
