//! Sensor emulation: pose and body twist measured at a fixed rate, stamped with the measurement time, with
//! Gaussian noise, delivered `latency` later, the way a tracking camera driver publishes.

use std::collections::VecDeque;

use fkd_common::clock::s_to_ns;
use fkd_common::{SensorSample, State};
use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

use crate::params::NoiseParams;
use crate::plant::wrap_angle;

pub struct SensorEmulator {
    period_ns: u64,
    latency_ns: u64,
    next_meas_ns: Option<u64>,
    pending: VecDeque<SensorSample>,
    rng: StdRng,
    noise: NoiseParams,
    seq: u64,
    dropped: u64,
}

fn gauss(rng: &mut StdRng, sigma: f64) -> f64 {
    if sigma > 0.0 {
        Normal::new(0.0, sigma).map(|n| n.sample(rng)).unwrap_or(0.0)
    } else {
        0.0
    }
}

impl SensorEmulator {
    pub fn new(rate_hz: f64, latency_s: f64, noise: NoiseParams, seed: u64) -> Self {
        let period_ns = s_to_ns(1.0 / rate_hz).max(1);
        let latency_ns = s_to_ns(latency_s);
        // Room for every sample in flight plus a poll interval of up to 64 periods, so the queue never
        // allocates while running.
        let cap = (latency_ns / period_ns) as usize + 64;
        Self {
            period_ns,
            latency_ns,
            next_meas_ns: None,
            pending: VecDeque::with_capacity(cap),
            rng: StdRng::seed_from_u64(seed),
            noise,
            seq: 0,
            dropped: 0,
        }
    }

    /// Call at every physics step with the true state at `now_ns`: takes a measurement when one is due.
    pub fn observe(&mut self, now_ns: u64, truth: &State) {
        let due = *self.next_meas_ns.get_or_insert(now_ns);
        if now_ns < due {
            return;
        }
        let n = self.noise;
        let r = &mut self.rng;
        let state = State {
            x: truth.x + gauss(r, n.pos_m),
            y: truth.y + gauss(r, n.pos_m),
            theta: wrap_angle(truth.theta + gauss(r, n.theta_rad)),
            vx: truth.vx + gauss(r, n.vel_mps),
            vy: truth.vy + gauss(r, n.vel_mps),
            omega: truth.omega + gauss(r, n.omega_radps),
        };
        if self.pending.len() == self.pending.capacity() {
            self.pending.pop_front();
            self.dropped += 1;
        }
        self.pending.push_back(SensorSample { seq: self.seq, t_meas_ns: now_ns, t_pub_ns: 0, state });
        self.seq += 1;
        // Next measurement on the fixed grid (no drift when a step lands late).
        let mut next = due + self.period_ns;
        while next <= now_ns {
            next += self.period_ns;
        }
        self.next_meas_ns = Some(next);
    }

    /// The next sample whose latency has passed at `now_ns`, stamped as published now.
    pub fn pop_ready(&mut self, now_ns: u64) -> Option<SensorSample> {
        match self.pending.front() {
            Some(s) if s.t_meas_ns + self.latency_ns <= now_ns => {
                let mut s = self.pending.pop_front()?;
                s.t_pub_ns = now_ns;
                Some(s)
            }
            _ => None,
        }
    }

    /// Samples lost because more were in flight than the queue holds.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NO_NOISE: NoiseParams = NoiseParams { pos_m: 0.0, theta_rad: 0.0, vel_mps: 0.0, omega_radps: 0.0 };

    #[test]
    fn samples_arrive_after_the_latency_at_the_rate() {
        let mut s = SensorEmulator::new(200.0, 0.03, NO_NOISE, 1);
        let truth = State { x: 1.0, ..Default::default() };
        let mut got = Vec::new();
        for ms in 0..1000u64 {
            let now = ms * 1_000_000;
            s.observe(now, &truth);
            while let Some(x) = s.pop_ready(now) {
                got.push(x);
            }
        }
        // measured at 0, 5, ..., 995 ms; delivered 30 ms later: those up to 965 ms are out
        assert_eq!(got.len(), 194);
        for (i, x) in got.iter().enumerate() {
            assert_eq!(x.seq, i as u64);
            assert_eq!(x.t_meas_ns, i as u64 * 5_000_000);
            assert_eq!(x.t_pub_ns - x.t_meas_ns, 30_000_000);
            assert_eq!(x.state, truth);
        }
        assert_eq!(s.dropped(), 0);
    }

    #[test]
    fn noise_has_the_configured_spread_and_is_seeded() {
        let noise = NoiseParams { pos_m: 0.01, theta_rad: 0.0, vel_mps: 0.0, omega_radps: 0.0 };
        let run = |seed| {
            let mut s = SensorEmulator::new(1000.0, 0.0, noise, seed);
            let mut xs = Vec::new();
            for i in 0..4000u64 {
                s.observe(i * 1_000_000, &State::default());
                while let Some(x) = s.pop_ready(i * 1_000_000) {
                    xs.push(x.state.x);
                }
            }
            xs
        };
        let a = run(7);
        assert_eq!(a, run(7));
        assert_ne!(a, run(8));
        let sd = (a.iter().map(|x| x * x).sum::<f64>() / a.len() as f64).sqrt();
        assert!((sd - 0.01).abs() < 0.001, "sd {sd}");
    }
}
