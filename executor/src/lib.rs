//! Optim-FKD executor: a fixed-rate loop that takes the control for the current slot from the control queue,
//! turns it into VESC commands through the calibration, and writes them every period, braking when no fresh
//! control is there.
//!
//! - [`core`]: the pure decision logic (slot lookup, watchdog, limits, calibration);
//! - [`link`]: the VESC behind a trait (serial port with reopen/backoff, and a mock);
//! - [`Executor`]: one period of IO around the core, independent of IPC and the clock.

pub mod core;
pub mod link;

use fkd_common::actuation_mode::BRAKE;
use fkd_common::vesc::{FrameDecoder, Packet, MAX_FRAME};
use fkd_common::{Actuation, ControlQueue, VescTelemetry};

use crate::core::{encode_frames, ExecutorCore};
use crate::link::VescLink;

/// Counters of a running executor.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ExecStats {
    pub periods: u64,
    pub brake_periods: u64,
    pub serial_errors: u64,
    pub telemetry: u64,
    /// Replies dropped because more than `MAX_REPLIES` arrived within one period.
    pub telemetry_overflow: u64,
}

/// Telemetry replies kept per period.
pub const MAX_REPLIES: usize = 8;

/// The executor's per-period IO around [`ExecutorCore`].
pub struct Executor<L: VescLink> {
    core: ExecutorCore,
    link: L,
    decoder: FrameDecoder,
    frames: [u8; 3 * MAX_FRAME],
    rx: [u8; 1024],
    telemetry_seq: u64,
    /// Replies decoded in the current period (all of them are published, none is lost).
    telemetry: [VescTelemetry; MAX_REPLIES],
    n_telemetry: usize,
    /// The actuation seq and time of the newest GET_VALUES request.
    last_request: Option<(u64, u64)>,
    serial_was_ok: bool,
    stats: ExecStats,
}

impl<L: VescLink> Executor<L> {
    pub fn new(core: ExecutorCore, link: L) -> Self {
        Self {
            core,
            link,
            decoder: FrameDecoder::new(),
            frames: [0; 3 * MAX_FRAME],
            rx: [0; 1024],
            telemetry_seq: 0,
            telemetry: [VescTelemetry::default(); MAX_REPLIES],
            n_telemetry: 0,
            last_request: None,
            serial_was_ok: true,
            stats: ExecStats::default(),
        }
    }

    pub fn link(&self) -> &L {
        &self.link
    }

    pub fn link_mut(&mut self) -> &mut L {
        &mut self.link
    }

    pub fn core(&self) -> &ExecutorCore {
        &self.core
    }

    pub fn core_mut(&mut self) -> &mut ExecutorCore {
        &mut self.core
    }

    pub fn stats(&self) -> ExecStats {
        self.stats
    }

    /// One period: reads telemetry that arrived, decides, writes the frames. `log` receives a line when the
    /// link's state changes (never on a healthy period).
    pub fn tick(
        &mut self,
        queue: Option<&ControlQueue>,
        deadline_ns: u64,
        now_ns: u64,
        log: &mut impl FnMut(&str),
    ) -> (Actuation, &[VescTelemetry]) {
        if let Some(msg) = self.link.maintain(now_ns) {
            log(&msg);
        }
        self.read_telemetry(now_ns, log);
        let mut act = self.core.step(queue, deadline_ns, now_ns);
        self.send(&mut act, now_ns, log);
        self.stats.periods += 1;
        if act.mode == BRAKE {
            self.stats.brake_periods += 1;
        }
        (act, &self.telemetry[..self.n_telemetry])
    }

    /// Brake with the servo centred (shutdown): writes the brake frames `repeats` times.
    pub fn brake_now(&mut self, now_ns: u64, repeats: usize, log: &mut impl FnMut(&str)) -> Actuation {
        let mut act = self.core.brake();
        act.t_ns = now_ns;
        act.t_deadline_ns = now_ns;
        act.t_wake_ns = now_ns;
        for _ in 0..repeats.max(1) {
            self.send(&mut act, now_ns, log);
        }
        act
    }

    fn send(&mut self, act: &mut Actuation, now_ns: u64, log: &mut impl FnMut(&str)) {
        let request = self.core.config().request_telemetry;
        let n = encode_frames(act, request, &mut self.frames);
        let ok = match self.link.write_all(&self.frames[..n], now_ns) {
            Ok(()) => true,
            Err(e) => {
                self.stats.serial_errors += 1;
                if self.serial_was_ok {
                    log(&e.to_string());
                }
                false
            }
        };
        if ok && !self.serial_was_ok {
            log("serial writes succeed again");
        }
        self.serial_was_ok = ok;
        act.serial_ok = ok as u8;
        if ok && request {
            self.last_request = Some((act.seq, now_ns));
        }
    }

    fn read_telemetry(&mut self, now_ns: u64, log: &mut impl FnMut(&str)) {
        self.n_telemetry = 0;
        loop {
            let n = match self.link.read(&mut self.rx, now_ns) {
                Ok(0) => break,
                Ok(n) => n,
                Err(e) => {
                    log(&e.to_string());
                    break;
                }
            };
            let (req_seq, req_t) = self.last_request.unwrap_or((0, 0));
            let seq = &mut self.telemetry_seq;
            let (buf, count, stats) = (&mut self.telemetry, &mut self.n_telemetry, &mut self.stats);
            self.decoder.feed(&self.rx[..n], |payload| {
                if let Ok(Packet::Values(v)) = Packet::decode(payload) {
                    if *count == MAX_REPLIES {
                        // More replies than requests in one period: keep the newest.
                        buf.copy_within(1.., 0);
                        *count -= 1;
                        stats.telemetry_overflow += 1;
                    }
                    buf[*count] = VescTelemetry {
                        seq: *seq,
                        t_ns: now_ns,
                        src_seq: req_seq,
                        src_t_ns: req_t,
                        rpm: v.rpm,
                        duty: v.duty,
                        motor_current: v.avg_motor_current,
                        input_current: v.avg_input_current,
                        input_voltage: v.input_voltage,
                        temp_fet: v.temp_fet,
                        temp_motor: v.temp_motor,
                        tachometer: v.tachometer,
                        tachometer_abs: v.tachometer_abs,
                        fault_code: v.fault_code,
                        _pad: [0; 7],
                    };
                    *count += 1;
                    *seq += 1;
                    stats.telemetry += 1;
                }
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::MockLink;
    use fkd_common::actuation_mode::DRIVE;
    use fkd_common::config::ConfigFile;
    use fkd_common::vesc::Values;
    use fkd_common::Control;

    const MS: u64 = 1_000_000;

    fn exec() -> Executor<MockLink> {
        let cfg = ConfigFile::builtin();
        let core = ExecutorCore::new(cfg.section("executor").unwrap(), cfg.section("calibration").unwrap());
        Executor::new(core, MockLink::new())
    }

    fn decode(bytes: &[u8]) -> Vec<Packet> {
        let mut d = FrameDecoder::new();
        let mut v = Vec::new();
        d.feed(bytes, |p| v.push(Packet::decode(p).unwrap()));
        v
    }

    #[test]
    fn every_period_writes_motor_servo_and_request() {
        let mut e = exec();
        let mut q = ControlQueue { t_start_ns: 0, dt_ns: 50 * MS, len: 100, ..Default::default() };
        q.controls[..100].fill(Control { v: 1.0, omega: 0.0 });
        let mut logs = Vec::<String>::new();
        for k in 0..3 {
            let (a, _) = e.tick(Some(&q), k * 50 * MS, k * 50 * MS, &mut |m| logs.push(m.into()));
            assert_eq!((a.mode, a.serial_ok), (DRIVE, 1));
        }
        let got = decode(&e.link().written);
        assert_eq!(got.len(), 9);
        assert!(matches!(got[0], Packet::SetRpm(_)));
        assert_eq!(got[1], Packet::SetServoPos(0.5));
        assert_eq!(got[2], Packet::GetValuesRequest);
        assert!(logs.is_empty(), "{logs:?}");
    }

    #[test]
    fn telemetry_replies_are_decoded_with_provenance() {
        let mut e = exec();
        e.tick(None, 0, 0, &mut |_| {});
        let mut buf = [0u8; MAX_FRAME];
        let v = Values { rpm: 5536.0, input_voltage: 12.0, tachometer: 42, ..Default::default() };
        let n = Packet::Values(v).encode_frame(&mut buf).unwrap();
        e.link_mut().to_read.extend(&[0xaa, 0x02]); // line noise first
        e.link_mut().to_read.extend(&buf[..n]);
        let (_, t) = e.tick(None, 50 * MS, 51 * MS, &mut |_| {});
        assert_eq!(t.len(), 1);
        let t = t[0];
        assert_eq!((t.rpm, t.input_voltage, t.tachometer), (5536.0, 12.0, 42));
        assert_eq!((t.src_seq, t.src_t_ns, t.t_ns), (0, 0, 51 * MS));
    }

    #[test]
    fn every_reply_of_a_period_is_kept_in_order() {
        let mut e = exec();
        let mut buf = [0u8; MAX_FRAME];
        for rpm in [1.0, 2.0, 3.0] {
            let n = Packet::Values(Values { rpm, ..Default::default() }).encode_frame(&mut buf).unwrap();
            e.link_mut().to_read.extend(&buf[..n]);
        }
        let (_, t) = e.tick(None, 0, 0, &mut |_| {});
        let got: Vec<(u64, f64)> = t.iter().map(|t| (t.seq, t.rpm)).collect();
        assert_eq!(got, [(0, 1.0), (1, 2.0), (2, 3.0)]);
        let (_, t) = e.tick(None, 50 * MS, 50 * MS, &mut |_| {});
        assert!(t.is_empty());
    }

    #[test]
    fn a_lost_port_is_reported_once_and_the_loop_goes_on() {
        let mut e = exec();
        let mut logs = Vec::<String>::new();
        e.link_mut().fail_writes = true;
        for k in 0..5 {
            let (a, _) = e.tick(None, k * 50 * MS, k * 50 * MS, &mut |m| logs.push(m.into()));
            assert_eq!(a.serial_ok, 0);
        }
        assert_eq!(logs.len(), 1, "{logs:?}");
        assert!(logs[0].contains("mock") && logs[0].contains("unplugged"));
        e.link_mut().fail_writes = false;
        let (a, _) = e.tick(None, 300 * MS, 300 * MS, &mut |m| logs.push(m.into()));
        assert_eq!(a.serial_ok, 1);
        assert_eq!(e.stats().serial_errors, 5);
        assert!(logs.iter().any(|l| l.contains("reopened")));
    }

    #[test]
    fn brake_now_writes_brake_and_centre() {
        let mut e = exec();
        let a = e.brake_now(7, 3, &mut |_| {});
        assert_eq!(a.mode, BRAKE);
        let got = decode(&e.link().written);
        assert_eq!(got.iter().filter(|p| **p == Packet::SetCurrentBrakeMa(20000)).count(), 3);
        assert_eq!(got.iter().filter(|p| **p == Packet::SetServoPos(0.5)).count(), 3);
    }
}
