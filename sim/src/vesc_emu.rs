//! The VESC firmware's side of the UART protocol: decodes commands from the byte stream, drives the plant,
//! answers `FW_VERSION` and `GET_VALUES`, and implements the firmware's command timeout (no motor command or
//! `ALIVE` for `command_timeout_s` → the motor is released and the car coasts, or, with a timeout brake
//! current set (the firmware's "Timeout Brake Current"), it brakes with that current). Servo commands do not
//! reset the timeout, as on the real firmware.

use fkd_common::vesc::{FrameDecoder, FwVersion, Packet, MAX_FRAME};

use crate::plant::Car;

/// Counters of the emulator.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EmuStats {
    pub commands: u64,
    pub replies: u64,
    pub timeouts: u64,
    /// Frames that decoded but carried an unsupported or malformed command.
    pub rejected: u64,
}

pub struct VescEmulator {
    decoder: FrameDecoder,
    timeout_ns: u64,
    /// Brake current after a timeout [A]; 0: release the motor.
    timeout_brake_a: f64,
    /// Time of the last motor command or ALIVE; `None` while the motor is released by timeout.
    last_motor_cmd_ns: Option<u64>,
    fw: FwVersion,
    stats: EmuStats,
}

impl VescEmulator {
    pub fn new(command_timeout_s: f64) -> Self {
        Self {
            decoder: FrameDecoder::new(),
            timeout_ns: fkd_common::clock::s_to_ns(command_timeout_s),
            timeout_brake_a: 0.0,
            last_motor_cmd_ns: None,
            fw: FwVersion::new(6, 2, "FKD_SIM", *b"fkd-sim-0001"),
            stats: EmuStats::default(),
        }
    }

    /// After a command timeout, brake with `current_a` amperes instead of releasing the motor (0: release).
    pub fn with_timeout_brake(mut self, current_a: f64) -> Self {
        self.timeout_brake_a = if current_a.is_finite() { current_a.max(0.0) } else { 0.0 };
        self
    }

    pub fn stats(&self) -> EmuStats {
        self.stats
    }

    pub fn decoder_stats(&self) -> fkd_common::vesc::DecoderStats {
        self.decoder.stats()
    }

    /// Feeds bytes received at `now_ns`; commands act on `car`; reply frames go to `reply`.
    pub fn on_bytes(&mut self, data: &[u8], now_ns: u64, car: &mut Car, reply: &mut impl FnMut(&[u8])) {
        let Self { decoder, last_motor_cmd_ns, fw, stats, .. } = self;
        decoder.feed(data, |payload| {
            let packet = match Packet::decode(payload) {
                Ok(p) => p,
                Err(_) => {
                    stats.rejected += 1;
                    return;
                }
            };
            stats.commands += 1;
            let mut out = [0u8; MAX_FRAME];
            let answer = match packet {
                Packet::SetRpm(erpm) => {
                    car.set_rpm(erpm as f64);
                    *last_motor_cmd_ns = Some(now_ns);
                    None
                }
                Packet::SetCurrentBrakeMa(ma) => {
                    car.set_brake(ma as f64 / 1000.0);
                    *last_motor_cmd_ns = Some(now_ns);
                    None
                }
                Packet::SetServoPos(pos) => {
                    car.set_servo(pos);
                    None
                }
                Packet::Alive => {
                    if last_motor_cmd_ns.is_some() {
                        *last_motor_cmd_ns = Some(now_ns);
                    }
                    None
                }
                Packet::GetValuesRequest => Some(Packet::Values(car.values())),
                Packet::FwVersionRequest => Some(Packet::FwVersion(*fw)),
                // Replies are not commands.
                Packet::Values(_) | Packet::FwVersion(_) => {
                    stats.rejected += 1;
                    None
                }
            };
            if let Some(a) = answer {
                if let Ok(n) = a.encode_frame(&mut out) {
                    reply(&out[..n]);
                    stats.replies += 1;
                }
            }
        });
    }

    /// Applies the command timeout at `now_ns`.
    pub fn tick(&mut self, now_ns: u64, car: &mut Car) {
        if let Some(t) = self.last_motor_cmd_ns {
            if now_ns.saturating_sub(t) > self.timeout_ns {
                if self.timeout_brake_a > 0.0 {
                    car.set_brake(self.timeout_brake_a);
                } else {
                    car.release_motor();
                }
                self.last_motor_cmd_ns = None;
                self.stats.timeouts += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::EscMode;
    use crate::SimParams;

    fn frame(p: Packet) -> Vec<u8> {
        p.to_frame()
    }

    #[test]
    fn commands_drive_the_car_and_requests_are_answered() {
        let mut car = Car::new(&SimParams::default_car());
        let mut emu = VescEmulator::new(1.0);
        let mut replies = Vec::new();
        let mut bytes = frame(Packet::SetRpm(5536));
        bytes.extend(frame(Packet::SetServoPos(0.4)));
        bytes.extend(frame(Packet::GetValuesRequest));
        bytes.extend(frame(Packet::FwVersionRequest));
        emu.on_bytes(&bytes, 0, &mut car, &mut |r| replies.push(r.to_vec()));
        assert_eq!(car.esc_mode(), EscMode::Driving { target_erpm: 5536.0 });
        assert_eq!(replies.len(), 2);
        let mut d = FrameDecoder::new();
        let mut got = Vec::new();
        for r in &replies {
            d.feed(r, |p| got.push(Packet::decode(p).unwrap()));
        }
        assert!(matches!(got[0], Packet::Values(_)));
        match got[1] {
            Packet::FwVersion(f) => assert_eq!(f.name(), "FKD_SIM"),
            other => panic!("{other:?}"),
        }
        assert_eq!(emu.stats().commands, 4);
    }

    #[test]
    fn timeout_releases_the_motor_and_servo_does_not_reset_it() {
        let mut car = Car::new(&SimParams::default_car());
        let mut emu = VescEmulator::new(1.0);
        let mut sink = |_: &[u8]| {};
        emu.on_bytes(&frame(Packet::SetRpm(10000)), 0, &mut car, &mut sink);
        emu.on_bytes(&frame(Packet::SetServoPos(0.5)), 900_000_000, &mut car, &mut sink);
        emu.tick(999_000_000, &mut car);
        assert!(matches!(car.esc_mode(), EscMode::Driving { .. }));
        emu.tick(1_000_000_001, &mut car);
        assert_eq!(car.esc_mode(), EscMode::Released);
        assert_eq!(emu.stats().timeouts, 1);
        // ALIVE keeps a driving motor alive.
        emu.on_bytes(&frame(Packet::SetRpm(10000)), 2_000_000_000, &mut car, &mut sink);
        emu.on_bytes(&frame(Packet::Alive), 2_800_000_000, &mut car, &mut sink);
        emu.tick(3_500_000_000, &mut car);
        assert!(matches!(car.esc_mode(), EscMode::Driving { .. }));
        emu.tick(3_900_000_000, &mut car);
        assert_eq!(car.esc_mode(), EscMode::Released);
    }

    #[test]
    fn with_a_timeout_brake_current_the_timeout_brakes() {
        let mut car = Car::new(&SimParams::default_car());
        let mut emu = VescEmulator::new(0.25).with_timeout_brake(20.0);
        let mut sink = |_: &[u8]| {};
        emu.on_bytes(&frame(Packet::SetRpm(10000)), 0, &mut car, &mut sink);
        emu.tick(240_000_000, &mut car);
        assert!(matches!(car.esc_mode(), EscMode::Driving { .. }));
        emu.tick(250_000_001, &mut car);
        assert_eq!(car.esc_mode(), EscMode::Braking { current_a: 20.0 });
        assert_eq!(emu.stats().timeouts, 1);
    }
}
