//! Teleoperation cores: the smooth random driving policy (data collection in simulation) and the gamepad
//! mapping (a real car). Both turn a state into a control `(v, omega)`; the binary publishes it as a control
//! queue through the executor's normal path.

use fkd_common::config::Calibration;
use fkd_common::geometry::wrap_angle;
use fkd_common::{Control, ControlQueue, State, MAX_STEPS};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Deserialize;

/// `[teleop]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TeleopConfig {
    pub rate_hz: f64,
    pub horizon_s: f64,
    pub max_state_age_s: f64,
    pub random: RandomConfig,
    pub gamepad: GamepadConfig,
}

/// `[teleop.random]`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomConfig {
    pub seed: u64,
    pub v_max_mps: f64,
    pub segment_min_s: f64,
    pub segment_max_s: f64,
    pub stop_probability: f64,
    /// Chance a segment's speed target is in reverse, uniform in `[-reverse_max_mps, -0.3]` (after the stop draw).
    pub reverse_probability: f64,
    pub reverse_max_mps: f64,
    pub accel_min_mps2: f64,
    pub accel_max_mps2: f64,
    pub lat_accel_max_mps2: f64,
    pub curvature_tau_s: f64,
    pub arena_center_x: f64,
    pub arena_center_y: f64,
    pub arena_half_x: f64,
    pub arena_half_y: f64,
    pub margin_m: f64,
    pub lookahead_s: f64,
    pub return_speed_mps: f64,
}

/// `[teleop.gamepad]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GamepadConfig {
    pub device: String,
    pub throttle_axis: u8,
    pub throttle_invert: bool,
    pub steer_axis: u8,
    pub steer_invert: bool,
    pub deadman_button: u8,
    pub v_max_mps: f64,
    pub allow_reverse: bool,
}

/// A `[teleop]` value that cannot work (the random policy would panic on an empty range, the loop would
/// never tick).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("teleop parameter `{key}` = {value}: expected {expected}")]
pub struct TeleopParamError {
    pub key: &'static str,
    pub value: f64,
    pub expected: &'static str,
}

impl TeleopConfig {
    /// Checks every number the loop and the policies use.
    pub fn validate(&self) -> Result<(), TeleopParamError> {
        let r = &self.random;
        let check = |key, value: f64, ok: bool, expected| {
            if value.is_finite() && ok {
                Ok(())
            } else {
                Err(TeleopParamError { key, value, expected })
            }
        };
        let positive = "a positive finite number";
        check("teleop.rate_hz", self.rate_hz, self.rate_hz > 0.0, positive)?;
        check("teleop.horizon_s", self.horizon_s, self.horizon_s > 0.0, positive)?;
        check("teleop.max_state_age_s", self.max_state_age_s, self.max_state_age_s > 0.0, positive)?;
        check("teleop.random.v_max_mps", r.v_max_mps, r.v_max_mps >= 0.3, "at least 0.3 (the lowest random speed)")?;
        check("teleop.random.segment_min_s", r.segment_min_s, r.segment_min_s > 0.0, positive)?;
        check(
            "teleop.random.segment_max_s",
            r.segment_max_s,
            r.segment_max_s >= r.segment_min_s,
            "at least teleop.random.segment_min_s",
        )?;
        check(
            "teleop.random.stop_probability",
            r.stop_probability,
            (0.0..=1.0).contains(&r.stop_probability),
            "a probability in [0, 1]",
        )?;
        check(
            "teleop.random.reverse_probability",
            r.reverse_probability,
            (0.0..=1.0).contains(&r.reverse_probability),
            "a probability in [0, 1]",
        )?;
        check(
            "teleop.random.reverse_max_mps",
            r.reverse_max_mps,
            r.reverse_max_mps >= 0.3 || r.reverse_probability == 0.0,
            "at least 0.3 (the lowest random reverse speed) when reverse_probability > 0",
        )?;
        check("teleop.random.accel_min_mps2", r.accel_min_mps2, r.accel_min_mps2 > 0.0, positive)?;
        check(
            "teleop.random.accel_max_mps2",
            r.accel_max_mps2,
            r.accel_max_mps2 >= r.accel_min_mps2,
            "at least teleop.random.accel_min_mps2",
        )?;
        check("teleop.random.lat_accel_max_mps2", r.lat_accel_max_mps2, r.lat_accel_max_mps2 > 0.0, positive)?;
        check("teleop.random.curvature_tau_s", r.curvature_tau_s, r.curvature_tau_s > 0.0, positive)?;
        check("teleop.random.arena_center_x", r.arena_center_x, true, "a finite number")?;
        check("teleop.random.arena_center_y", r.arena_center_y, true, "a finite number")?;
        check("teleop.random.arena_half_x", r.arena_half_x, r.arena_half_x > 0.0, positive)?;
        check("teleop.random.arena_half_y", r.arena_half_y, r.arena_half_y > 0.0, positive)?;
        check("teleop.random.margin_m", r.margin_m, r.margin_m >= 0.0, "a finite number >= 0")?;
        check("teleop.random.lookahead_s", r.lookahead_s, r.lookahead_s >= 0.0, "a finite number >= 0")?;
        check("teleop.random.return_speed_mps", r.return_speed_mps, r.return_speed_mps > 0.0, positive)?;
        check(
            "teleop.gamepad.v_max_mps",
            self.gamepad.v_max_mps,
            self.gamepad.v_max_mps >= 0.0,
            "a finite number >= 0",
        )?;
        Ok(())
    }
}

/// A smooth random driving policy inside a rectangular arena: piecewise targets for speed and curvature,
/// reached with random acceleration and first-order curvature smoothing, and a return mode that turns the
/// car back towards the centre before the point `lookahead_s` ahead leaves the arena.
#[derive(Debug, Clone)]
pub struct RandomPolicy {
    cfg: RandomConfig,
    kappa_max: f64,
    rng: StdRng,
    v: f64,
    kappa: f64,
    v_target: f64,
    kappa_target: f64,
    accel: f64,
    segment_left_s: f64,
    returning: bool,
    returns: u64,
}

impl RandomPolicy {
    pub fn new(cfg: RandomConfig, cal: &Calibration) -> Self {
        let kappa_max = cal.max_steer().tan() / cal.wheelbase_m;
        Self {
            cfg,
            kappa_max,
            rng: StdRng::seed_from_u64(cfg.seed),
            v: 0.0,
            kappa: 0.0,
            v_target: 0.0,
            kappa_target: 0.0,
            accel: cfg.accel_min_mps2,
            segment_left_s: 0.0,
            returning: false,
            returns: 0,
        }
    }

    /// Times the policy had to steer back into the arena.
    pub fn returns(&self) -> u64 {
        self.returns
    }

    /// The largest curvature allowed at speed `v`: the steering limit, and the lateral-acceleration cap.
    pub fn kappa_limit(&self, v: f64) -> f64 {
        let v2 = v * v;
        if v2 < 1e-6 {
            self.kappa_max
        } else {
            self.kappa_max.min(self.cfg.lat_accel_max_mps2 / v2)
        }
    }

    /// The control for the next `dt` seconds, given the car's state.
    pub fn step(&mut self, s: &State, dt: f64) -> Control {
        let c = self.cfg;
        self.segment_left_s -= dt;
        if self.segment_left_s <= 0.0 {
            self.segment_left_s = self.rng.random_range(c.segment_min_s..=c.segment_max_s);
            // The reverse draw only where reverse is asked for, so a configuration without it drives exactly as before.
            self.v_target = if self.rng.random_bool(c.stop_probability) {
                0.0
            } else if c.reverse_probability > 0.0 && self.rng.random_bool(c.reverse_probability) {
                -self.rng.random_range(0.3..=c.reverse_max_mps)
            } else {
                self.rng.random_range(0.3..=c.v_max_mps)
            };
            self.accel = self.rng.random_range(c.accel_min_mps2..=c.accel_max_mps2);
            // Curvature targets spread over the whole allowed range (squared to favour gentle turns a bit).
            let u: f64 = self.rng.random_range(-1.0..=1.0);
            self.kappa_target = u * u.abs().sqrt();
        }

        // Arena: look ahead along the heading (behind the car while it reverses).
        let ahead = if self.v < 0.0 {
            c.lookahead_s * s.vx.min(self.v).min(-0.5)
        } else {
            c.lookahead_s * s.vx.max(self.v).max(0.5)
        };
        let (sn, cs) = s.theta.sin_cos();
        let (ax, ay) = (s.x + ahead * cs, s.y + ahead * sn);
        let inside = |x: f64, y: f64, m: f64| {
            (x - c.arena_center_x).abs() < c.arena_half_x - m && (y - c.arena_center_y).abs() < c.arena_half_y - m
        };
        let to_centre = (c.arena_center_y - s.y).atan2(c.arena_center_x - s.x);
        let heading_err = wrap_angle(to_centre - s.theta);
        if !self.returning && !inside(ax, ay, c.margin_m) {
            self.returning = true;
            self.returns += 1;
        } else if self.returning && inside(ax, ay, c.margin_m) && heading_err.abs() < 0.5 {
            self.returning = false;
        }

        let (v_goal, kappa_goal) = if self.returning {
            let v = self.v_target.min(c.return_speed_mps).max(1.0);
            let k = self.kappa_limit(v);
            (v, (2.0 * heading_err).clamp(-k, k))
        } else {
            (self.v_target, self.kappa_target * self.kappa_limit(self.v_target.abs().max(self.v.abs())))
        };
        let dv = self.accel * dt;
        self.v += (v_goal - self.v).clamp(-dv, dv);
        let a = (dt / c.curvature_tau_s).min(1.0);
        self.kappa += a * (kappa_goal - self.kappa);
        let k = self.kappa_limit(self.v);
        self.kappa = self.kappa.clamp(-k, k);
        Control { v: self.v, omega: self.v * self.kappa }
    }
}

/// The state of a gamepad: axes in [-1, 1] and buttons.
#[derive(Debug, Clone, Copy, Default)]
pub struct PadState {
    pub axes: [f64; 16],
    pub buttons: [bool; 32],
}

/// The size of a Linux joystick event (`struct js_event`: u32 time, i16 value, u8 type, u8 number).
pub const JS_EVENT_SIZE: usize = 8;
const JS_EVENT_BUTTON: u8 = 0x01;
const JS_EVENT_AXIS: u8 = 0x02;
const JS_EVENT_INIT: u8 = 0x80;

/// A joystick event this reader cannot use (it is skipped; the pad state is unchanged).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PadError {
    #[error("joystick event {event:02x?}: type {kind:#04x}, expected 0x01 (button) or 0x02 (axis), optionally | 0x80 (init)")]
    UnknownType { event: [u8; JS_EVENT_SIZE], kind: u8 },
    #[error("joystick event {event:02x?}: {what} {number} is beyond the {count} {what} slots this reader keeps")]
    Number { event: [u8; JS_EVENT_SIZE], what: &'static str, number: u8, count: usize },
}

impl PadState {
    /// Applies one Linux joystick event (`struct js_event`: u32 time, i16 value, u8 type, u8 number). An
    /// event of another type, or for an axis or button beyond the ones kept, changes nothing and is an error.
    pub fn apply(&mut self, ev: &[u8; JS_EVENT_SIZE]) -> Result<(), PadError> {
        let value = i16::from_le_bytes([ev[4], ev[5]]);
        let kind = ev[6] & !JS_EVENT_INIT; // JS_EVENT_INIT marks the initial state
        let n = ev[7] as usize;
        let beyond = |what, count| PadError::Number { event: *ev, what, number: ev[7], count };
        match kind {
            JS_EVENT_BUTTON => {
                let b = self.buttons.get_mut(n).ok_or_else(|| beyond("button", 32))?;
                *b = value != 0;
            }
            JS_EVENT_AXIS => {
                let a = self.axes.get_mut(n).ok_or_else(|| beyond("axis", 16))?;
                *a = (value as f64 / 32767.0).clamp(-1.0, 1.0);
            }
            _ => return Err(PadError::UnknownType { event: *ev, kind: ev[6] }),
        }
        Ok(())
    }
}

/// Splits the bytes read from a joystick device into whole events: a read that ends inside an event keeps
/// the partial event for the next read, so the stream never slips out of step.
#[derive(Debug, Clone, Default)]
pub struct JsEvents {
    partial: [u8; JS_EVENT_SIZE],
    have: usize,
}

impl JsEvents {
    /// Feeds the bytes of one read; calls `on_event` for every complete event, in order.
    pub fn feed(&mut self, mut data: &[u8], mut on_event: impl FnMut(&[u8; JS_EVENT_SIZE])) {
        while !data.is_empty() {
            let take = (JS_EVENT_SIZE - self.have).min(data.len());
            self.partial[self.have..self.have + take].copy_from_slice(&data[..take]);
            self.have += take;
            data = &data[take..];
            if self.have == JS_EVENT_SIZE {
                on_event(&self.partial);
                self.have = 0;
            }
        }
    }

    /// Bytes of an incomplete event held for the next read.
    pub fn pending(&self) -> usize {
        self.have
    }
}

/// Gamepad → control: the deadman button must be held, else the control is a stop.
pub fn gamepad_control(pad: &PadState, g: &GamepadConfig, cal: &Calibration) -> Control {
    if !pad.buttons.get(g.deadman_button as usize).copied().unwrap_or(false) {
        return Control::default();
    }
    let sign = |inv: bool| if inv { -1.0 } else { 1.0 };
    let dead = |x: f64| if x.abs() < 0.05 { 0.0 } else { x };
    let mut throttle = dead(pad.axes.get(g.throttle_axis as usize).copied().unwrap_or(0.0)) * sign(g.throttle_invert);
    if !g.allow_reverse {
        throttle = throttle.max(0.0);
    }
    let steer = dead(pad.axes.get(g.steer_axis as usize).copied().unwrap_or(0.0)) * sign(g.steer_invert);
    let v = throttle * g.v_max_mps;
    let kappa = steer * cal.max_steer().tan() / cal.wheelbase_m;
    Control { v, omega: v * kappa }
}

/// A queue holding `c` from the current slot boundary for `slots` slots, from an operator (it takes over
/// from autonomy at once: `fkd_common::producer`).
pub fn constant_queue(seq: u64, now_ns: u64, tau_ns: u64, slots: usize, c: Control) -> ControlQueue {
    let slots = slots.clamp(1, MAX_STEPS);
    let mut q = ControlQueue {
        seq,
        t_pub_ns: now_ns,
        t_start_ns: now_ns - now_ns % tau_ns,
        dt_ns: tau_ns,
        len: slots as u32,
        source: fkd_common::queue_source::OPERATOR,
        ..Default::default()
    };
    q.controls[..slots].fill(c);
    q
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_common::config::ConfigFile;

    fn setup() -> (RandomConfig, Calibration) {
        let c = ConfigFile::builtin();
        (c.section("teleop.random").unwrap(), c.section("calibration").unwrap())
    }

    /// Drives an ideal unicycle with the policy's controls.
    fn drive(p: &mut RandomPolicy, seconds: f64) -> Vec<(State, Control)> {
        let dt = 0.05;
        let mut s = State::default();
        let mut out = Vec::new();
        for _ in 0..(seconds / dt) as usize {
            let c = p.step(&s, dt);
            s.theta += c.omega * dt;
            s.x += c.v * s.theta.cos() * dt;
            s.y += c.v * s.theta.sin() * dt;
            s.vx = c.v;
            s.omega = c.omega;
            out.push((s, c));
        }
        out
    }

    #[test]
    fn covers_speeds_steering_and_braking_and_stays_in_the_arena() {
        let (cfg, cal) = setup();
        let cfg = RandomConfig { reverse_probability: 0.1, ..cfg };
        let mut p = RandomPolicy::new(cfg, &cal);
        let run = drive(&mut p, 1800.0);
        let vmax = run.iter().map(|(_, c)| c.v).fold(0.0, f64::max);
        assert!(vmax >= 4.0, "max speed {vmax}");
        let kmax = cal.max_steer().tan() / cal.wheelbase_m;
        let low = run.iter().filter(|(_, c)| c.v > 0.3 && c.v < 1.5).map(|(_, c)| c.omega / c.v);
        let (kmin_seen, kmax_seen) = low.fold((0.0f64, 0.0f64), |(a, b), k| (a.min(k), b.max(k)));
        assert!(kmax_seen > 0.9 * kmax && kmin_seen < -0.9 * kmax, "curvature range {kmin_seen}..{kmax_seen}");
        let brakes = run.windows(2).filter(|w| w[1].1.v < w[0].1.v - 0.1).count();
        let stops = run.iter().filter(|(_, c)| c.v < 0.05).count();
        assert!(brakes > 100 && stops > 100, "braking periods {brakes}, stopped periods {stops}");
        // Speed bands all visited.
        for band in [(0.0, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 4.0)] {
            let n = run.iter().filter(|(_, c)| c.v >= band.0 && c.v < band.1).count();
            assert!(n > run.len() / 50, "band {band:?}: {n} periods");
        }
        // Reversing (the connector plans reverse manoeuvres): some of the time, never faster than asked.
        let reversing = run.iter().filter(|(_, c)| c.v < -0.2).count() as f64 / run.len() as f64;
        assert!((0.01..0.2).contains(&reversing), "reversing {:.1} % of the time", 100.0 * reversing);
        let vmin = run.iter().map(|(_, c)| c.v).fold(0.0, f64::min);
        assert!(vmin >= -cfg.reverse_max_mps - 1e-9 && vmin < -0.5 * cfg.reverse_max_mps, "min speed {vmin}");
        for (s, _) in &run {
            assert!(s.x.abs() < cfg.arena_half_x && s.y.abs() < cfg.arena_half_y, "left the arena at {s:?}");
        }
        assert!(p.returns() > 10);
        // Without reverse (the default): never below zero.
        let (fwd, _) = setup();
        assert_eq!(fwd.reverse_probability, 0.0);
        assert!(drive(&mut RandomPolicy::new(fwd, &cal), 600.0).iter().all(|(_, c)| c.v >= 0.0));
    }

    #[test]
    fn controls_are_smooth_and_seeded() {
        let (cfg, cal) = setup();
        let a = drive(&mut RandomPolicy::new(cfg, &cal), 120.0);
        let b = drive(&mut RandomPolicy::new(cfg, &cal), 120.0);
        assert_eq!(a.iter().map(|x| x.1).collect::<Vec<_>>(), b.iter().map(|x| x.1).collect::<Vec<_>>());
        for w in a.windows(2) {
            assert!((w[1].1.v - w[0].1.v).abs() <= cfg.accel_max_mps2 * 0.05 + 1e-9);
        }
    }

    fn js_config() -> proptest::test_runner::Config {
        proptest::test_runner::Config {
            cases: 300,
            rng_seed: proptest::test_runner::RngSeed::Fixed(0x_15_12),
            failure_persistence: None,
            ..Default::default()
        }
    }

    proptest::proptest! {
        #![proptest_config(js_config())]

        /// Random bytes from the device in random reads: whole events only, a partial one kept for the next
        /// read, every event applied or a typed error naming it; axes stay in [-1, 1].
        #[test]
        fn random_joystick_bytes_in_random_reads(
            bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..400),
            reads in proptest::collection::vec(1usize..20, 1..50),
        ) {
            let mut pad = PadState::default();
            let mut js = JsEvents::default();
            let mut whole = Vec::new();
            let mut rest = &bytes[..];
            for n in reads.iter().cycle() {
                if rest.is_empty() {
                    break;
                }
                let (now, later) = rest.split_at((*n).min(rest.len()));
                rest = later;
                js.feed(now, |ev| {
                    whole.push(*ev);
                    if let Err(e) = pad.apply(ev) {
                        let msg = e.to_string();
                        assert!(msg.contains("joystick event") && msg.contains(&format!("{:02x?}", ev)), "{msg}");
                    }
                });
            }
            proptest::prop_assert_eq!(whole.len(), bytes.len() / JS_EVENT_SIZE);
            proptest::prop_assert_eq!(js.pending(), bytes.len() % JS_EVENT_SIZE);
            for (k, ev) in whole.iter().enumerate() {
                proptest::prop_assert_eq!(&ev[..], &bytes[k * JS_EVENT_SIZE..(k + 1) * JS_EVENT_SIZE]);
            }
            proptest::prop_assert!(pad.axes.iter().all(|a| (-1.0..=1.0).contains(a)));
        }
    }

    #[test]
    fn joystick_events_split_across_reads_and_bad_events() {
        let mut pad = PadState::default();
        let mut js = JsEvents::default();
        let ev = [1, 0, 0, 0, 0x00, 0x80, 0x02, 0]; // axis 0 at -32768
        js.feed(&ev[..3], |_| panic!("a partial event"));
        assert_eq!(js.pending(), 3);
        let mut n = 0;
        js.feed(&ev[3..], |e| {
            pad.apply(e).unwrap();
            n += 1;
        });
        assert_eq!((n, js.pending(), pad.axes[0]), (1, 0, -1.0));
        let e = pad.apply(&[0, 0, 0, 0, 1, 0, 0x04, 0]).unwrap_err().to_string();
        assert!(e.contains("type 0x04") && e.contains("expected 0x01 (button) or 0x02 (axis)"), "{e}");
        let e = pad.apply(&[0, 0, 0, 0, 1, 0, 0x02, 16]).unwrap_err().to_string();
        assert!(e.contains("axis 16 is beyond the 16 axis slots"), "{e}");
        assert!(pad.apply(&[0, 0, 0, 0, 1, 0, 0x81, 31]).is_ok() && pad.buttons[31]);
    }

    #[test]
    fn bad_teleop_values_are_named() {
        let c = ConfigFile::builtin();
        let ok: TeleopConfig = c.section("teleop").unwrap();
        ok.validate().unwrap();
        let mut t = ok.clone();
        t.random.stop_probability = 1.5; // rand's random_bool panics on it
        let e = t.validate().unwrap_err().to_string();
        assert!(e.contains("`teleop.random.stop_probability` = 1.5") && e.contains("[0, 1]"), "{e}");
        let mut t = ok.clone();
        t.random.segment_max_s = t.random.segment_min_s / 2.0; // an empty range: random_range panics
        assert!(t.validate().unwrap_err().to_string().contains("segment_max_s"));
        let mut t = ok;
        t.rate_hz = f64::NAN;
        assert!(t.validate().unwrap_err().to_string().contains("`teleop.rate_hz` = NaN"));
    }

    #[test]
    fn gamepad_needs_the_deadman_button() {
        let c = ConfigFile::builtin();
        let g: GamepadConfig = c.section("teleop.gamepad").unwrap();
        let cal: Calibration = c.section("calibration").unwrap();
        let mut pad = PadState::default();
        let ev = |value: i16, kind: u8, n: u8| {
            let v = value.to_le_bytes();
            [0, 0, 0, 0, v[0], v[1], kind, n]
        };
        pad.apply(&ev(-32767, 0x02, 1)).unwrap(); // full forward
        pad.apply(&ev(-16000, 0x02 | 0x80, 3)).unwrap(); // half left (init event)
        assert_eq!(gamepad_control(&pad, &g, &cal), Control::default(), "no deadman: stop");
        pad.apply(&ev(1, 0x01, 4)).unwrap();
        let c = gamepad_control(&pad, &g, &cal);
        assert!((c.v - 2.0).abs() < 1e-9 && c.omega > 0.0, "{c:?}");
        pad.apply(&ev(0, 0x01, 4)).unwrap();
        assert_eq!(gamepad_control(&pad, &g, &cal), Control::default());
    }
}
