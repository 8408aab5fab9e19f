//! The `[sim]` configuration section.

use fkd_common::config::{ConfigError, ConfigFile};
use serde::Deserialize;

/// `[sim.vehicle]`: the single-track model's parameters.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleParams {
    pub mass_kg: f64,
    pub yaw_inertia_kgm2: f64,
    pub wheelbase_m: f64,
    pub cg_to_front_m: f64,
    pub cg_height_m: f64,
    pub mu: f64,
    pub front_cornering_stiffness: f64,
    pub rear_cornering_stiffness: f64,
    pub pacejka_c: f64,
    pub pacejka_e: f64,
    pub max_steer_rad: f64,
    pub blend_low_mps: f64,
    pub blend_high_mps: f64,
    pub kinematic_relax_s: f64,
    pub drag_const_mps2: f64,
    pub drag_linear_per_s: f64,
}

impl VehicleParams {
    pub fn lf(&self) -> f64 {
        self.cg_to_front_m
    }
    pub fn lr(&self) -> f64 {
        self.wheelbase_m - self.cg_to_front_m
    }
}

/// `[sim.esc]`: the VESC's speed loop and the true motor map.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EscParams {
    pub erpm_per_mps: f64,
    pub erpm_offset: f64,
    pub erpm_deadband: f64,
    pub max_erpm: f64,
    pub max_accel_mps2: f64,
    pub max_decel_mps2: f64,
    pub speed_kp_per_s: f64,
    pub speed_ki_per_s2: f64,
    pub brake_decel_per_amp: f64,
    pub newton_per_amp: f64,
    pub input_voltage: f64,
}

/// `[sim.servo]`: the true servo map and its dynamics.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServoParams {
    pub servo_per_rad: f64,
    pub servo_offset: f64,
    pub rate_radps: f64,
    pub lag_s: f64,
}

/// `[sim.noise]`: standard deviations of the measurement noise.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseParams {
    pub pos_m: f64,
    pub theta_rad: f64,
    pub vel_mps: f64,
    pub omega_radps: f64,
}

/// `[sim]`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimParams {
    pub physics_hz: f64,
    pub sensor_hz: f64,
    pub sensor_latency_s: f64,
    pub truth_hz: f64,
    pub command_timeout_s: f64,
    /// The firmware's brake current after a command timeout (0: the motor is released, the car coasts).
    pub timeout_brake_current_a: f64,
    pub seed: u64,
    pub initial_x: f64,
    pub initial_y: f64,
    pub initial_theta: f64,
    pub noise: NoiseParams,
    pub vehicle: VehicleParams,
    pub esc: EscParams,
    pub servo: ServoParams,
}

/// A parameter outside its physical range, named.
#[derive(Debug, thiserror::Error)]
#[error("sim parameter `{key}` = {value}: {expected}")]
pub struct ParamError {
    pub key: &'static str,
    pub value: f64,
    pub expected: &'static str,
}

impl SimParams {
    /// Reads `[sim]` and checks every value is physically meaningful.
    pub fn from_config(cfg: &ConfigFile) -> Result<Self, SimConfigError> {
        let p: SimParams = cfg.section("sim")?;
        p.validate()?;
        Ok(p)
    }

    /// The defaults of `config/default.toml`.
    pub fn default_car() -> Self {
        Self::from_config(&ConfigFile::builtin()).expect("the built-in [sim] section is valid (tested)")
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        let v = &self.vehicle;
        let positive: [(&'static str, f64); 17] = [
            ("sim.physics_hz", self.physics_hz),
            ("sim.sensor_hz", self.sensor_hz),
            ("sim.truth_hz", self.truth_hz),
            ("sim.command_timeout_s", self.command_timeout_s),
            ("sim.vehicle.mass_kg", v.mass_kg),
            ("sim.vehicle.yaw_inertia_kgm2", v.yaw_inertia_kgm2),
            ("sim.vehicle.wheelbase_m", v.wheelbase_m),
            ("sim.vehicle.mu", v.mu),
            ("sim.vehicle.front_cornering_stiffness", v.front_cornering_stiffness),
            ("sim.vehicle.rear_cornering_stiffness", v.rear_cornering_stiffness),
            ("sim.vehicle.pacejka_c", v.pacejka_c),
            ("sim.esc.speed_kp_per_s", self.esc.speed_kp_per_s),
            ("sim.esc.speed_ki_per_s2", self.esc.speed_ki_per_s2),
            ("sim.vehicle.max_steer_rad", v.max_steer_rad),
            ("sim.vehicle.kinematic_relax_s", v.kinematic_relax_s),
            ("sim.esc.erpm_per_mps", self.esc.erpm_per_mps),
            ("sim.servo.rate_radps", self.servo.rate_radps),
        ];
        for (key, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ParamError { key, value, expected: "expected a finite number > 0" });
            }
        }
        let non_negative: [(&'static str, f64); 14] = [
            ("sim.sensor_latency_s", self.sensor_latency_s),
            ("sim.timeout_brake_current_a", self.timeout_brake_current_a),
            ("sim.vehicle.cg_height_m", v.cg_height_m),
            ("sim.vehicle.drag_const_mps2", v.drag_const_mps2),
            ("sim.vehicle.drag_linear_per_s", v.drag_linear_per_s),
            ("sim.esc.erpm_deadband", self.esc.erpm_deadband),
            ("sim.esc.max_accel_mps2", self.esc.max_accel_mps2),
            ("sim.esc.max_decel_mps2", self.esc.max_decel_mps2),
            ("sim.esc.brake_decel_per_amp", self.esc.brake_decel_per_amp),
            ("sim.servo.lag_s", self.servo.lag_s),
            ("sim.noise.pos_m", self.noise.pos_m),
            ("sim.noise.theta_rad", self.noise.theta_rad),
            ("sim.noise.vel_mps", self.noise.vel_mps),
            ("sim.noise.omega_radps", self.noise.omega_radps),
        ];
        for (key, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ParamError { key, value, expected: "expected a finite number >= 0" });
            }
        }
        if !(v.cg_to_front_m > 0.0 && v.cg_to_front_m < v.wheelbase_m) {
            return Err(ParamError {
                key: "sim.vehicle.cg_to_front_m",
                value: v.cg_to_front_m,
                expected: "expected 0 < cg_to_front_m < wheelbase_m",
            });
        }
        if !(v.blend_high_mps > v.blend_low_mps && v.blend_low_mps >= 0.0) {
            return Err(ParamError {
                key: "sim.vehicle.blend_high_mps",
                value: v.blend_high_mps,
                expected: "expected blend_high_mps > blend_low_mps >= 0",
            });
        }
        if self.physics_hz < 1000.0 {
            return Err(ParamError {
                key: "sim.physics_hz",
                value: self.physics_hz,
                expected: "expected >= 1000 (the plant integrates at 1 kHz or finer)",
            });
        }
        if !(self.servo.servo_per_rad.is_finite() && self.servo.servo_per_rad != 0.0) {
            return Err(ParamError {
                key: "sim.servo.servo_per_rad",
                value: self.servo.servo_per_rad,
                expected: "expected a finite non-zero number",
            });
        }
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SimConfigError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Param(#[from] ParamError),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        let p = SimParams::default_car();
        assert_eq!(p.vehicle.wheelbase_m, 0.324);
        assert!((p.vehicle.lf() + p.vehicle.lr() - 0.324).abs() < 1e-12);
    }

    #[test]
    fn a_bad_value_is_named() {
        let mut cfg = ConfigFile::builtin();
        cfg.apply_str("[sim.vehicle]\nmu = -1.0\n", "car.toml").unwrap();
        let e = SimParams::from_config(&cfg).unwrap_err().to_string();
        assert!(e.contains("sim.vehicle.mu") && e.contains("> 0"), "{e}");
        let mut cfg = ConfigFile::builtin();
        cfg.apply_str("[sim]\nphysics_hz = 200.0\n", "car.toml").unwrap();
        let e = SimParams::from_config(&cfg).unwrap_err().to_string();
        assert!(e.contains("physics_hz") && e.contains("1000"), "{e}");
    }
}
