//! The executor's pure core: which control applies now, the watchdog, limits, and the calibration from
//! `(v, omega)` to ERPM and servo position. No IO, no clock: times come in as arguments.

use fkd_common::actuation_mode::{BRAKE, DRIVE, HOLD};
use fkd_common::clock::s_to_ns;
use fkd_common::config::Calibration;
use fkd_common::vesc::{Packet, MAX_FRAME};
use fkd_common::{Actuation, Control, ControlQueue};
use serde::Deserialize;

/// `[executor]`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExecutorConfig {
    pub rate_hz: f64,
    pub max_staleness_s: f64,
    /// A queue published longer ago than this is not followed (its producer is gone or stuck).
    pub max_queue_age_s: f64,
    pub brake_current_a: f64,
    pub v_min_mps: f64,
    pub v_max_mps: f64,
    pub max_accel_mps2: f64,
    pub max_decel_mps2: f64,
    pub max_steer_rate_radps: f64,
    pub min_speed_for_steer_mps: f64,
    pub baud: u32,
    pub reconnect_min_s: f64,
    pub reconnect_max_s: f64,
    pub request_telemetry: bool,
}

/// A configuration value outside its range, named.
#[derive(Debug, thiserror::Error)]
#[error("executor parameter `{key}` = {value}: {expected}")]
pub struct ExecutorParamError {
    pub key: &'static str,
    pub value: f64,
    pub expected: &'static str,
}

impl ExecutorConfig {
    pub fn validate(&self) -> Result<(), ExecutorParamError> {
        let positive = [
            ("executor.rate_hz", self.rate_hz),
            ("executor.max_staleness_s", self.max_staleness_s),
            ("executor.max_queue_age_s", self.max_queue_age_s),
            ("executor.max_accel_mps2", self.max_accel_mps2),
            ("executor.max_decel_mps2", self.max_decel_mps2),
            ("executor.max_steer_rate_radps", self.max_steer_rate_radps),
            ("executor.min_speed_for_steer_mps", self.min_speed_for_steer_mps),
            ("executor.reconnect_min_s", self.reconnect_min_s),
            ("executor.reconnect_max_s", self.reconnect_max_s),
            ("executor.baud", self.baud as f64),
        ];
        for (key, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ExecutorParamError { key, value, expected: "expected a finite number > 0" });
            }
        }
        if !(self.brake_current_a.is_finite() && self.brake_current_a >= 0.0) {
            return Err(ExecutorParamError {
                key: "executor.brake_current_a",
                value: self.brake_current_a,
                expected: "expected a finite number >= 0",
            });
        }
        if !(self.v_min_mps <= 0.0 && self.v_max_mps > 0.0) {
            return Err(ExecutorParamError {
                key: "executor.v_min_mps",
                value: self.v_min_mps,
                expected: "expected v_min_mps <= 0 < v_max_mps",
            });
        }
        Ok(())
    }

    pub fn period_ns(&self) -> u64 {
        s_to_ns(1.0 / self.rate_hz)
    }
}

/// The executor's decision logic, one call per period.
#[derive(Debug, Clone)]
pub struct ExecutorCore {
    cfg: ExecutorConfig,
    cal: Calibration,
    period_s: f64,
    max_staleness_ns: u64,
    max_queue_age_ns: u64,
    /// The last valid control, the end of its slot, and its provenance.
    last_valid: Option<LastValid>,
    v_prev: f64,
    steer_prev: f64,
    seq: u64,
}

#[derive(Debug, Clone, Copy)]
struct LastValid {
    control: Control,
    valid_until_ns: u64,
    src_seq: u64,
    src_t_ns: u64,
    slot_t_ns: u64,
}

impl ExecutorCore {
    pub fn new(cfg: ExecutorConfig, cal: Calibration) -> Self {
        Self {
            period_s: 1.0 / cfg.rate_hz,
            max_staleness_ns: s_to_ns(cfg.max_staleness_s),
            max_queue_age_ns: s_to_ns(cfg.max_queue_age_s),
            cfg,
            cal,
            last_valid: None,
            v_prev: 0.0,
            steer_prev: 0.0,
            seq: 0,
        }
    }

    pub fn config(&self) -> &ExecutorConfig {
        &self.cfg
    }

    /// Decides the actuation of the period whose deadline is `deadline_ns`, woken at `now_ns`, from the
    /// newest control queue (if any). `t_ns` is set to `now_ns`; the caller stamps it again once written.
    ///
    /// - a queue published more than `max_queue_age` before the deadline is ignored: a producer that died or
    ///   hangs is not followed to the end of its last queue (plans cover 1 s; the watchdog must act sooner);
    /// - a finite control in the slot that contains the deadline → DRIVE with it;
    /// - none, but the last valid slot ended no more than `max_staleness` ago → HOLD the last control;
    /// - otherwise → BRAKE with the servo centred (the watchdog), until fresh controls arrive.
    pub fn step(&mut self, queue: Option<&ControlQueue>, deadline_ns: u64, now_ns: u64) -> Actuation {
        let fresh = |q: &&ControlQueue| deadline_ns.saturating_sub(q.t_pub_ns) <= self.max_queue_age_ns;
        let slot = queue.filter(fresh).and_then(|q| {
            q.slot_at(deadline_ns).filter(|(_, c)| c.is_finite()).map(|(t, c)| LastValid {
                control: c,
                valid_until_ns: t + q.dt_ns,
                src_seq: q.seq,
                src_t_ns: q.t_pub_ns,
                slot_t_ns: t,
            })
        });
        let (mode, chosen) = match slot {
            Some(lv) => {
                self.last_valid = Some(lv);
                (DRIVE, Some(lv))
            }
            None => match self.last_valid {
                Some(lv) if deadline_ns <= lv.valid_until_ns + self.max_staleness_ns => (HOLD, Some(lv)),
                _ => (BRAKE, None),
            },
        };
        let mut act = match chosen {
            Some(lv) => self.drive(lv.control),
            None => self.brake(),
        };
        act.mode = mode;
        if let Some(lv) = chosen {
            act.src_seq = lv.src_seq;
            act.src_t_ns = lv.src_t_ns;
            act.slot_t_ns = lv.slot_t_ns;
        }
        act.seq = self.seq;
        self.seq += 1;
        act.t_deadline_ns = deadline_ns;
        act.t_wake_ns = now_ns;
        act.t_ns = now_ns;
        act
    }

    /// Sets the rate limiters' memory: the speed and steering angle last commanded (as if the car had been
    /// driven there). For simulating the executor from a state the car is already in (the optimizer's oracle).
    pub fn seed(&mut self, v_prev: f64, steer_prev: f64) {
        self.v_prev = v_prev;
        self.steer_prev = steer_prev;
    }

    /// The brake actuation (watchdog, shutdown): brake current, servo centred, speed and steering state reset.
    pub fn brake(&mut self) -> Actuation {
        self.v_prev = 0.0;
        self.steer_prev = 0.0;
        Actuation {
            control: Control::default(),
            steer: 0.0,
            erpm: 0.0,
            servo: self.cal.servo_for_steer(0.0).clamp(self.cal.servo_min, self.cal.servo_max),
            brake_current: self.cfg.brake_current_a,
            mode: BRAKE,
            ..Default::default()
        }
    }

    fn drive(&mut self, target: Control) -> Actuation {
        let c = &self.cfg;
        let v_cmd = target.v.clamp(c.v_min_mps, c.v_max_mps);
        let speeding_up = v_cmd * self.v_prev >= 0.0 && v_cmd.abs() > self.v_prev.abs();
        let dv = if speeding_up { c.max_accel_mps2 } else { c.max_decel_mps2 } * self.period_s;
        let v = self.v_prev + (v_cmd - self.v_prev).clamp(-dv, dv);

        // Curvature from the intended (v, omega), so the path is kept while the speed ramps.
        let v_for_curv = if v_cmd.abs() < c.min_speed_for_steer_mps {
            c.min_speed_for_steer_mps.copysign(if v_cmd == 0.0 { 1.0 } else { v_cmd })
        } else {
            v_cmd
        };
        let kappa = target.omega / v_for_curv;
        let max_steer = self.cal.max_steer();
        let steer_cmd = (self.cal.wheelbase_m * kappa).atan().clamp(-max_steer, max_steer);
        let ds = c.max_steer_rate_radps * self.period_s;
        let steer = self.steer_prev + (steer_cmd - self.steer_prev).clamp(-ds, ds);
        self.v_prev = v;
        self.steer_prev = steer;

        Actuation {
            // What the car is asked to do after limits: the training label.
            control: Control { v, omega: v * steer.tan() / self.cal.wheelbase_m },
            steer,
            erpm: if v == 0.0 { 0.0 } else { self.cal.erpm_for_speed(v) },
            servo: self.cal.servo_for_steer(steer).clamp(self.cal.servo_min, self.cal.servo_max),
            brake_current: 0.0,
            ..Default::default()
        }
    }
}

/// The frames of one period: motor command, servo, and optionally `GET_VALUES`.
pub fn encode_frames(act: &Actuation, request_telemetry: bool, out: &mut [u8; 3 * MAX_FRAME]) -> usize {
    let motor = if act.mode == BRAKE {
        Packet::SetCurrentBrakeMa((act.brake_current * 1000.0).round() as i32)
    } else {
        Packet::SetRpm(act.erpm.round() as i32)
    };
    let mut n = 0;
    let mut packets = [Some(motor), Some(Packet::SetServoPos(act.servo)), None];
    if request_telemetry {
        packets[2] = Some(Packet::GetValuesRequest);
    }
    for p in packets.into_iter().flatten() {
        // These three short frames always fit.
        n += p.encode_frame(&mut out[n..]).unwrap_or(0);
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_common::config::ConfigFile;
    use fkd_common::vesc::FrameDecoder;

    const MS: u64 = 1_000_000;

    fn core() -> ExecutorCore {
        let cfg = ConfigFile::builtin();
        ExecutorCore::new(cfg.section("executor").unwrap(), cfg.section("calibration").unwrap())
    }

    fn queue(seq: u64, t_start: u64, n: usize, c: Control) -> ControlQueue {
        let mut q = ControlQueue {
            seq,
            t_pub_ns: t_start,
            t_start_ns: t_start,
            dt_ns: 50 * MS,
            len: n as u32,
            ..Default::default()
        };
        for i in 0..n {
            q.controls[i] = c;
        }
        q
    }

    fn decode(bytes: &[u8]) -> Vec<Packet> {
        let mut d = FrameDecoder::new();
        let mut v = Vec::new();
        d.feed(bytes, |p| v.push(Packet::decode(p).unwrap()));
        v
    }

    #[test]
    fn no_queue_brakes_with_the_servo_centred() {
        let mut c = core();
        let a = c.step(None, 1000 * MS, 1001 * MS);
        assert_eq!(a.mode, BRAKE);
        assert_eq!(a.servo, 0.5);
        assert_eq!(a.brake_current, 20.0);
        assert_eq!(a.t_wake_ns - a.t_deadline_ns, MS);
        let mut buf = [0u8; 3 * MAX_FRAME];
        let n = encode_frames(&a, true, &mut buf);
        assert_eq!(
            decode(&buf[..n]),
            [Packet::SetCurrentBrakeMa(20000), Packet::SetServoPos(0.5), Packet::GetValuesRequest]
        );
    }

    #[test]
    fn calibration_maps_v_and_omega_to_erpm_and_servo() {
        let mut c = core();
        let mut q = queue(3, 0, 100, Control { v: 1.0, omega: 0.5 });
        // Run until the rate limits are through (the producer republishing every period).
        let mut a = c.step(Some(&q), 0, 0);
        for k in 1..20 {
            q.t_pub_ns = k * 50 * MS;
            a = c.step(Some(&q), k * 50 * MS, k * 50 * MS);
        }
        assert_eq!(a.mode, DRIVE);
        assert_eq!(a.src_seq, 3);
        assert!((a.erpm - (5356.0 + 180.0)).abs() < 1e-9);
        let steer = (0.324f64 * 0.5).atan();
        assert!((a.steer - steer).abs() < 1e-12);
        assert!((a.servo - (-0.9015 * steer + 0.5)).abs() < 1e-12);
        assert!((a.control.omega - 0.5).abs() < 1e-9 && (a.control.v - 1.0).abs() < 1e-12);
    }

    #[test]
    fn speed_and_steering_are_rate_limited_and_clipped() {
        let mut c = core();
        let mut q = queue(1, 0, 100, Control { v: 50.0, omega: 100.0 });
        let a = c.step(Some(&q), 0, 0);
        assert!((a.control.v - 6.0 * 0.05).abs() < 1e-12, "first period: max_accel * tau");
        assert!((a.steer - 6.0 * 0.05).abs() < 1e-12, "first period: max steer rate * tau");
        let mut a = a;
        for k in 1..100 {
            q.t_pub_ns = k * 50 * MS;
            a = c.step(Some(&q), k * 50 * MS, k * 50 * MS);
        }
        assert_eq!(a.control.v, 6.0);
        assert!((a.servo - 0.05).abs() < 1e-12, "servo clipped at its range: {}", a.servo);
    }

    #[test]
    fn watchdog_holds_then_brakes_then_recovers() {
        let mut c = core();
        // 4 slots from t = 0: valid until 200 ms.
        let q = queue(7, 0, 4, Control { v: 1.0, omega: 0.0 });
        assert_eq!(c.step(Some(&q), 150 * MS, 150 * MS).mode, DRIVE);
        assert_eq!(c.step(Some(&q), 200 * MS, 200 * MS).mode, HOLD);
        assert_eq!(c.step(Some(&q), 400 * MS, 400 * MS).mode, HOLD);
        let b = c.step(Some(&q), 450 * MS, 450 * MS);
        assert_eq!(b.mode, BRAKE);
        assert_eq!(b.erpm, 0.0);
        // A fresh queue drives again, ramping from rest.
        let q2 = queue(8, 450 * MS, 10, Control { v: 1.0, omega: 0.0 });
        let d = c.step(Some(&q2), 500 * MS, 500 * MS);
        assert_eq!(d.mode, DRIVE);
        assert!((d.control.v - 0.3).abs() < 1e-12);
    }

    #[test]
    fn a_queue_nobody_republishes_is_dropped_after_max_queue_age() {
        let mut c = core();
        // A 1 s plan published at 0; its producer dies. Followed while younger than 0.3 s, then held for
        // max_staleness (0.2 s) after the last slot driven, then the watchdog brakes — long before 1 s.
        let q = queue(5, 0, 20, Control { v: 2.0, omega: 0.0 });
        assert_eq!(c.step(Some(&q), 300 * MS, 300 * MS).mode, DRIVE);
        assert_eq!(c.step(Some(&q), 350 * MS, 350 * MS).mode, HOLD);
        assert_eq!(c.step(Some(&q), 550 * MS, 550 * MS).mode, HOLD);
        assert_eq!(c.step(Some(&q), 600 * MS, 600 * MS).mode, BRAKE);
        // Republished (a restarted producer): driven again.
        let mut q2 = q;
        q2.t_pub_ns = 650 * MS;
        assert_eq!(c.step(Some(&q2), 650 * MS, 650 * MS).mode, DRIVE);
    }

    #[test]
    fn non_finite_controls_are_never_sent() {
        let mut c = core();
        let q = queue(1, 0, 10, Control { v: f64::NAN, omega: 0.0 });
        let a = c.step(Some(&q), 0, 0);
        assert_eq!(a.mode, BRAKE);
        let q = queue(1, 0, 10, Control { v: 1.0, omega: f64::INFINITY });
        assert_eq!(c.step(Some(&q), 0, 0).mode, BRAKE);
    }

    #[test]
    fn a_queue_starting_in_the_future_is_not_used_early() {
        let mut c = core();
        let q = queue(1, 1000 * MS, 10, Control { v: 1.0, omega: 0.0 });
        assert_eq!(c.step(Some(&q), 900 * MS, 900 * MS).mode, BRAKE);
        assert_eq!(c.step(Some(&q), 1000 * MS, 1000 * MS).mode, DRIVE);
    }

    #[test]
    fn reverse_steers_the_same_curvature() {
        let mut c = core();
        let mut q = queue(1, 0, 100, Control { v: -0.5, omega: -0.25 });
        let mut a = c.step(Some(&q), 0, 0);
        for k in 1..20 {
            q.t_pub_ns = k * 50 * MS;
            a = c.step(Some(&q), k * 50 * MS, k * 50 * MS);
        }
        // curvature = omega / v = 0.5 either way
        assert!((a.steer - (0.324f64 * 0.5).atan()).abs() < 1e-12);
        assert!(a.erpm < 0.0);
    }

    #[test]
    fn config_validation_names_the_key() {
        let mut cfg: ExecutorConfig = ConfigFile::builtin().section("executor").unwrap();
        cfg.rate_hz = 0.0;
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("executor.rate_hz"), "{e}");
    }
}
