//! The executor's pure core: which control applies now, the watchdog, limits, and the calibration from
//! `(v, omega)` to ERPM and servo position. No IO, no clock: times come in as arguments.

use fkd_common::actuation_mode::{BRAKE, DRIVE, HOLD};
use fkd_common::clock::s_to_ns;
use fkd_common::config::Calibration;
use fkd_common::producer::{Admission, ProducerGate, ProducerId};
use fkd_common::queue_source;
use fkd_common::vesc::{Packet, MAX_FRAME};
use fkd_common::{Actuation, Control, ControlQueue};
use serde::Deserialize;

/// `[executor]`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExecutorConfig {
    pub rate_hz: f64,
    pub max_staleness_s: f64,
    /// A queue published longer ago than its producer's rhythm allows (twice the longest of its recent
    /// publication intervals, at least `min_queue_age_s`, at most `max_queue_age_s`) is not followed: its
    /// producer is gone or stuck, and the watchdog brakes at once.
    pub min_queue_age_s: f64,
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
            ("executor.min_queue_age_s", self.min_queue_age_s),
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
        if self.min_queue_age_s > self.max_queue_age_s {
            return Err(ExecutorParamError {
                key: "executor.min_queue_age_s",
                value: self.min_queue_age_s,
                expected: "expected min_queue_age_s <= max_queue_age_s",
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
    min_queue_age_ns: u64,
    max_queue_age_ns: u64,
    /// The followed queues' publication times seen, for the producer's rhythm: the last one and the
    /// intervals between the last [`GAPS`] distinct ones.
    last_pub_ns: Option<u64>,
    gaps: [u64; GAPS],
    gap_next: usize,
    /// The last valid control, the end of its slot, and its provenance.
    last_valid: Option<LastValid>,
    v_prev: f64,
    steer_prev: f64,
    seq: u64,
    /// Which publisher on `queue` is followed (one at a time), and its source.
    gate: ProducerGate,
    source: u32,
}

/// Publication intervals the queue-age limit is taken over.
const GAPS: usize = 16;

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
            min_queue_age_ns: s_to_ns(cfg.min_queue_age_s),
            max_queue_age_ns: s_to_ns(cfg.max_queue_age_s),
            last_pub_ns: None,
            gaps: [0; GAPS],
            gap_next: 0,
            cfg,
            cal,
            last_valid: None,
            v_prev: 0.0,
            steer_prev: 0.0,
            seq: 0,
            // A producer silent for longer than a queue is followed may be replaced: whatever it sent last
            // is no longer driven anyway.
            gate: ProducerGate::new(s_to_ns(cfg.max_queue_age_s)),
            source: queue_source::UNSPECIFIED,
        }
    }

    /// Whether a well-formed queue of publisher `from`, received at `now_ns`, is to be followed: one
    /// producer at a time, an operator's queue taking over from autonomy at once, any other producer only
    /// after the followed one was silent for `max_queue_age` (`fkd_common::producer`). The caller keeps
    /// the queue only when this is accepted, and logs take-overs and ignored producers.
    pub fn admit(&mut self, queue: &ControlQueue, from: ProducerId, now_ns: u64) -> Admission {
        let a = self.gate.admit(from, queue_source::rank(queue.source), now_ns);
        if a.accepted() {
            self.source = queue.source;
        }
        a
    }

    /// The producer gate on `queue` (followed producer, counts).
    pub fn gate(&self) -> &ProducerGate {
        &self.gate
    }

    pub fn config(&self) -> &ExecutorConfig {
        &self.cfg
    }

    /// How old a queue may be and still be followed: twice the longest of the producer's recent
    /// publication intervals (as the executor saw them, so at least about a period), within
    /// `[min_queue_age, max_queue_age]`. A producer that replans every few milliseconds is declared gone
    /// after `min_queue_age` (0.1 s by default), a slow one (the connector, a 0.1 s replan period) is
    /// given up to `max_queue_age`.
    pub fn queue_age_limit_ns(&self) -> u64 {
        let longest = self.gaps.iter().copied().max().unwrap_or(0);
        longest.saturating_mul(2).clamp(self.min_queue_age_ns, self.max_queue_age_ns)
    }

    fn observe(&mut self, q: &ControlQueue) {
        match self.last_pub_ns {
            Some(t) if q.t_pub_ns > t => {
                self.gaps[self.gap_next] = q.t_pub_ns - t;
                self.gap_next = (self.gap_next + 1) % GAPS;
                self.last_pub_ns = Some(q.t_pub_ns);
            }
            Some(_) => {}
            None => self.last_pub_ns = Some(q.t_pub_ns),
        }
    }

    /// Decides the actuation of the period whose deadline is `deadline_ns`, woken at `now_ns`, from the
    /// newest control queue (if any). `t_ns` is set to `now_ns`; the caller stamps it again once written.
    ///
    /// - a queue published longer ago than [`Self::queue_age_limit_ns`] before the deadline is not followed
    ///   and the watchdog brakes at once: its producer died or hangs, and holding its last control would
    ///   drive blind (plans cover 1 s; the watchdog must act within a fraction of that);
    /// - a finite control in the slot that contains the deadline → DRIVE with it;
    /// - none in a fresh queue (it ran out, or starts later), but the last valid slot ended no more than
    ///   `max_staleness` ago → HOLD the last control;
    /// - otherwise → BRAKE with the servo centred (the watchdog), until fresh controls arrive.
    pub fn step(&mut self, queue: Option<&ControlQueue>, deadline_ns: u64, now_ns: u64) -> Actuation {
        if let Some(q) = queue {
            self.observe(q);
        }
        let limit = self.queue_age_limit_ns();
        let fresh_queue = queue.filter(|q| deadline_ns.saturating_sub(q.t_pub_ns) <= limit);
        let slot = fresh_queue.and_then(|q| {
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
                Some(lv) if fresh_queue.is_some() && deadline_ns <= lv.valid_until_ns + self.max_staleness_ns => {
                    (HOLD, Some(lv))
                }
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
        act.source = self.source.min(u8::MAX as u32) as u8;
        act.handovers = self.gate.handovers() as u8;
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
        // 4 slots from t = 0 (valid until 200 ms), republished every 50 ms unchanged (a producer that
        // is alive but plans nothing new): driven, then held for max_staleness (0.2 s), then braking.
        let mut q = queue(7, 0, 4, Control { v: 1.0, omega: 0.0 });
        let mut at = |c: &mut ExecutorCore, t_ms: u64| {
            q.t_pub_ns = t_ms * MS;
            c.step(Some(&q), t_ms * MS, t_ms * MS).mode
        };
        assert_eq!(at(&mut c, 150), DRIVE);
        assert_eq!(at(&mut c, 200), HOLD);
        assert_eq!(at(&mut c, 400), HOLD);
        assert_eq!(at(&mut c, 450), BRAKE);
        let b = c.step(Some(&q), 450 * MS, 450 * MS);
        assert_eq!(b.erpm, 0.0);
        // A fresh queue drives again, ramping from rest.
        let q2 = queue(8, 450 * MS, 10, Control { v: 1.0, omega: 0.0 });
        let d = c.step(Some(&q2), 500 * MS, 500 * MS);
        assert_eq!(d.mode, DRIVE);
        assert!((d.control.v - 0.3).abs() < 1e-12);
    }

    #[test]
    fn a_queue_nobody_republishes_brakes_after_the_producers_rhythm() {
        let mut c = core();
        // A 1 s plan republished every 10 ms (seen at 50 ms periods); then its producer dies at 200 ms.
        // The limit is twice the longest interval seen (the 50 ms period) = 0.1 s, the floor
        // min_queue_age: followed at 300 ms, braking at 350 ms without holding, long before 1 s.
        let mut q = queue(5, 0, 20, Control { v: 2.0, omega: 0.0 });
        for k in 0..=4 {
            q.t_pub_ns = k * 50 * MS;
            assert_eq!(c.step(Some(&q), k * 50 * MS, k * 50 * MS).mode, DRIVE);
        }
        assert_eq!(c.queue_age_limit_ns(), 100 * MS);
        assert_eq!(c.step(Some(&q), 300 * MS, 300 * MS).mode, DRIVE);
        assert_eq!(c.step(Some(&q), 350 * MS, 350 * MS).mode, BRAKE);
        // Republished (a restarted producer): driven again.
        let mut q2 = q;
        q2.t_pub_ns = 650 * MS;
        assert_eq!(c.step(Some(&q2), 650 * MS, 650 * MS).mode, DRIVE);
        // That 450 ms interval now stretches the limit, up to max_queue_age (0.3 s).
        assert_eq!(c.queue_age_limit_ns(), 300 * MS);
    }

    #[test]
    fn a_slow_producer_is_given_twice_its_interval() {
        let mut c = core();
        // A producer that replans every 120 ms (a slow connector): its queues are followed up to 240 ms old.
        let mut q = queue(1, 0, 40, Control { v: 1.0, omega: 0.0 });
        for k in 0..5 {
            q.t_pub_ns = k * 120 * MS;
            c.step(Some(&q), k * 120 * MS, k * 120 * MS);
        }
        assert_eq!(c.queue_age_limit_ns(), 240 * MS);
        assert_eq!(c.step(Some(&q), 480 * MS + 240 * MS, 720 * MS).mode, DRIVE);
        assert_eq!(c.step(Some(&q), 480 * MS + 241 * MS, 721 * MS).mode, BRAKE);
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
    fn a_second_producer_is_ignored_until_the_first_falls_silent_and_an_operator_preempts() {
        let mut c = core();
        let (updater, rogue, teleop) = (11, 22, 33);
        let mut ours = queue(1, 0, 20, Control { v: 1.0, omega: 0.0 });
        ours.source = queue_source::AUTONOMY;
        let wild = queue(9, 300 * MS, 20, Control { v: 20.0, omega: 20.0 });
        assert!(c.admit(&ours, updater, 0).accepted());
        assert_eq!(c.admit(&wild, rogue, MS), Admission::Ignore { followed: updater });
        let a = c.step(Some(&ours), 50 * MS, 50 * MS);
        assert_eq!((a.mode, a.src_seq, a.source, a.handovers), (DRIVE, 1, queue_source::AUTONOMY as u8, 0));
        // The updater dies: 0.3 s later the other producer may drive (its queue is what the caller keeps).
        assert!(!c.admit(&wild, rogue, 300 * MS).accepted());
        assert!(c.admit(&wild, rogue, 301 * MS).accepted());
        let a = c.step(Some(&wild), 350 * MS, 350 * MS);
        assert_eq!((a.src_seq, a.source, a.handovers), (9, queue_source::UNSPECIFIED as u8, 1));
        // An operator takes over at once, and the unspecified producer cannot take it back while it lives.
        let mut op = queue(5, 400 * MS, 20, Control::default());
        op.source = queue_source::OPERATOR;
        assert_eq!(c.admit(&op, teleop, 400 * MS), Admission::TakeOver { previous: Some(rogue), preempted: true });
        assert!(!c.admit(&wild, rogue, 450 * MS).accepted());
        assert_eq!(c.step(Some(&op), 450 * MS, 450 * MS).source, queue_source::OPERATOR as u8);
    }

    #[test]
    fn config_validation_names_the_key() {
        let mut cfg: ExecutorConfig = ConfigFile::builtin().section("executor").unwrap();
        cfg.rate_hz = 0.0;
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("executor.rate_hz"), "{e}");
    }
}
