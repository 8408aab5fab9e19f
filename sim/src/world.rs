//! The whole simulated car as one pure core: plant + VESC emulator + sensor, advanced to a given time.
//! The `fkd-sim` binary drives it from the monotonic clock; a lockstep run drives it from a manual clock.

use fkd_common::clock::s_to_ns;
use fkd_common::{GroundTruth, SensorSample};

use crate::params::SimParams;
use crate::plant::Car;
use crate::sensor::SensorEmulator;
use crate::vesc_emu::VescEmulator;

pub struct SimWorld {
    pub car: Car,
    pub emu: VescEmulator,
    pub sensor: SensorEmulator,
    step_ns: u64,
    truth_every: u64,
    /// Simulated time of the plant's state.
    sim_ns: u64,
    truth_seq: u64,
}

impl SimWorld {
    /// A car at rest at the configured pose, its clock starting at `start_ns`.
    pub fn new(p: &SimParams, start_ns: u64) -> Self {
        let step_ns = s_to_ns(1.0 / p.physics_hz).max(1);
        Self {
            car: Car::new(p),
            emu: VescEmulator::new(p.command_timeout_s).with_timeout_brake(p.timeout_brake_current_a),
            sensor: SensorEmulator::new(p.sensor_hz, p.sensor_latency_s, p.noise, p.seed),
            step_ns,
            truth_every: ((p.physics_hz / p.truth_hz).round() as u64).max(1),
            sim_ns: start_ns,
            truth_seq: 0,
        }
    }

    /// Simulated time of the plant [ns].
    pub fn now_ns(&self) -> u64 {
        self.sim_ns
    }

    pub fn step_ns(&self) -> u64 {
        self.step_ns
    }

    /// Bytes that arrived on the serial line at `now_ns`; replies go to `reply`.
    pub fn on_serial(&mut self, data: &[u8], now_ns: u64, reply: &mut impl FnMut(&[u8])) {
        self.emu.on_bytes(data, now_ns, &mut self.car, reply);
    }

    /// Steps the plant until its time reaches `now_ns` (whole steps); `on_truth` gets each ground-truth
    /// sample that falls due. Returns the number of steps taken.
    pub fn advance_to(&mut self, now_ns: u64, on_truth: &mut impl FnMut(&GroundTruth)) -> u64 {
        let mut n = 0;
        while self.sim_ns + self.step_ns <= now_ns {
            self.emu.tick(self.sim_ns, &mut self.car);
            self.car.step();
            self.sim_ns += self.step_ns;
            n += 1;
            let truth = self.car.state();
            self.sensor.observe(self.sim_ns, &truth);
            if self.car.steps().is_multiple_of(self.truth_every) {
                on_truth(&self.truth());
                self.truth_seq += 1;
            }
        }
        n
    }

    /// Jumps the plant's clock forward without simulating (after the process was stalled); returns the
    /// nanoseconds skipped.
    pub fn skip_to(&mut self, now_ns: u64) -> u64 {
        let skipped = now_ns.saturating_sub(self.sim_ns);
        self.sim_ns = self.sim_ns.max(now_ns);
        skipped
    }

    /// The ground truth now.
    pub fn truth(&self) -> GroundTruth {
        let (ax, ay) = self.car.accel_cg();
        GroundTruth {
            seq: self.truth_seq,
            t_ns: self.sim_ns,
            state: self.car.state(),
            steer: self.car.steer(),
            erpm: self.car.erpm(),
            ax,
            ay,
            esc_mode: self.car.esc_mode().code(),
            _pad: 0,
        }
    }

    /// The next sensor sample delivered by `now_ns`.
    pub fn pop_sensor(&mut self, now_ns: u64) -> Option<SensorSample> {
        self.sensor.pop_ready(now_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fkd_common::vesc::{Packet, MAX_FRAME};

    #[test]
    fn serial_commands_move_the_car_and_truth_comes_at_its_rate() {
        let p = SimParams::default_car();
        let mut w = SimWorld::new(&p, 1_000_000_000);
        let mut buf = [0u8; MAX_FRAME];
        let n = Packet::SetRpm((p.esc.erpm_per_mps * 1.0 + p.esc.erpm_offset) as i32).encode_frame(&mut buf).unwrap();
        w.on_serial(&buf[..n], 1_000_000_000, &mut |_| {});
        let mut truths = Vec::new();
        let mut sensed = 0;
        // keep the motor command fresh, as the executor does
        for k in 1..=60u64 {
            let t = 1_000_000_000 + k * 50_000_000;
            w.on_serial(&buf[..n], t, &mut |_| {});
            w.advance_to(t, &mut |g| truths.push(*g));
            while w.pop_sensor(t).is_some() {
                sensed += 1;
            }
        }
        assert_eq!(truths.len(), 300); // 3 s at 100 Hz
        let last = truths.last().unwrap();
        assert!((last.state.vx - 1.0).abs() < 0.03, "vx {}", last.state.vx);
        assert!(last.state.x > 2.0);
        assert_eq!(w.sensor.dropped(), 0);
        assert!((590..=600).contains(&sensed), "{sensed} sensor samples in 3 s at 200 Hz, minus latency");
    }
}
