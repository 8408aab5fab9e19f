//! The simulated car: a dynamic single-track model with non-linear tires, the VESC's speed loop and a
//! steering servo, stepped at a fixed rate in simulated time.
//!
//! Model (state at the centre of mass, body frame):
//! - tires: Pacejka "magic formula" lateral force `D sin(C atan(B a - E (B a - atan(B a))))` with
//!   `D = mu Fz` and `B C D` = the cornering stiffness; longitudinal force from wheel slip with the same
//!   formula; per axle the combined force is kept inside the friction circle `|F| <= mu Fz`;
//! - longitudinal load transfer: `Fz_front = m (g lr - h ax) / L`, `Fz_rear = m (g lf + h ax) / L`;
//! - ESC: a PI speed loop on the motor speed (the mean of the axles' rolling speeds, as through an open centre
//!   differential) tracks the commanded ERPM through the motor map, its set-point ramped with acceleration and
//!   deceleration limits; the drive force is split between the axles by load; brake current decelerates;
//!   a released motor lets the car coast under drivetrain drag;
//! - servo: the commanded position maps to a steering angle, reached through a slew-rate limit and a
//!   first-order lag;
//! - below `blend_low_mps` the kinematic bicycle drives (vy, omega), above `blend_high_mps` the dynamic
//!   model, smoothly blended in between (the dynamic model is singular at rest);
//! - RK4 at `physics_hz` (>= 1 kHz).
//!
//! The reported pose and twist are those of the rear-axle centre (base_link), where the kinematic radius
//! is exactly `L / tan(delta)`.

use fkd_common::vesc::Values;
use fkd_common::State;

use crate::params::SimParams;

pub const G: f64 = 9.81;

/// What the ESC is doing with the motor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EscMode {
    /// No command (or the command timeout passed): the motor is free, the car coasts.
    Released,
    /// Speed loop on this ERPM.
    Driving { target_erpm: f64 },
    /// Braking with this current [A].
    Braking { current_a: f64 },
}

impl EscMode {
    /// 0 released, 1 driving, 2 braking (as in `GroundTruth::esc_mode`).
    pub fn code(&self) -> u32 {
        match self {
            EscMode::Released => 0,
            EscMode::Driving { .. } => 1,
            EscMode::Braking { .. } => 2,
        }
    }
}

/// Body state at the centre of mass: X, Y, psi, vx, vy, r.
type Body = [f64; 6];

/// The car.
#[derive(Debug, Clone)]
pub struct Car {
    p: SimParams,
    dt: f64,
    steps: u64,
    body: Body,
    steer: f64,
    steer_rate_limited: f64,
    servo_cmd: f64,
    /// The speed loop's ramped set-point [m/s] and its integral [m].
    setpoint: f64,
    integral: f64,
    esc: EscMode,
    /// Longitudinal acceleration of the last step, for the load transfer.
    ax_prev: f64,
    /// Acceleration of the centre of mass in the body frame, last step.
    accel: (f64, f64),
    /// Total longitudinal tire force, last step (for the current telemetry).
    fx_total: f64,
    tachometer: f64,
    tachometer_abs: f64,
}

/// Forces and the derivative of the body state for given actuator states.
struct Eval {
    deriv: Body,
    fx_total: f64,
    accel: (f64, f64),
}

fn smoothstep(x: f64) -> f64 {
    let t = x.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

fn magic(b: f64, c: f64, d: f64, e: f64, x: f64) -> f64 {
    let bx = b * x;
    d * (c * (bx - e * (bx - bx.atan())).atan()).sin()
}

impl Car {
    pub fn new(p: &SimParams) -> Self {
        let lr = p.vehicle.lr();
        let (s, c) = p.initial_theta.sin_cos();
        // The initial pose is given for the rear axle; the state is kept at the centre of mass.
        let body = [p.initial_x + lr * c, p.initial_y + lr * s, p.initial_theta, 0.0, 0.0, 0.0];
        Self {
            p: *p,
            dt: 1.0 / p.physics_hz,
            steps: 0,
            body,
            steer: 0.0,
            steer_rate_limited: 0.0,
            servo_cmd: p.servo.servo_offset,
            setpoint: 0.0,
            integral: 0.0,
            esc: EscMode::Released,
            ax_prev: 0.0,
            accel: (0.0, 0.0),
            fx_total: 0.0,
            tachometer: 0.0,
            tachometer_abs: 0.0,
        }
    }

    pub fn params(&self) -> &SimParams {
        &self.p
    }

    /// The integration step [s].
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// Simulated time since creation [s].
    pub fn time_s(&self) -> f64 {
        self.steps as f64 * self.dt
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    // ---- actuator commands (what the VESC receives) ----

    /// Servo position in [0, 1] (SET_SERVO_POS).
    pub fn set_servo(&mut self, pos: f64) {
        if pos.is_finite() {
            self.servo_cmd = pos.clamp(0.0, 1.0);
        }
    }

    /// Speed loop target (SET_RPM).
    pub fn set_rpm(&mut self, erpm: f64) {
        if erpm.is_finite() {
            let e = erpm.clamp(-self.p.esc.max_erpm, self.p.esc.max_erpm);
            if !matches!(self.esc, EscMode::Driving { .. }) {
                // Taking over a coasting or braking motor: the speed loop starts from the present speed.
                self.setpoint = self.motor_speed();
                self.integral = 0.0;
            }
            self.esc = EscMode::Driving { target_erpm: e };
        }
    }

    /// Brake with `current_a` amperes (SET_CURRENT_BRAKE).
    pub fn set_brake(&mut self, current_a: f64) {
        if current_a.is_finite() {
            self.esc = EscMode::Braking { current_a: current_a.abs() };
        }
    }

    /// Release the motor (the firmware's command timeout).
    pub fn release_motor(&mut self) {
        self.esc = EscMode::Released;
    }

    /// Puts the car in state `s` (rear-axle pose, heading continuous, body twist, as [`Car::state`] reports it)
    /// with the wheels steered at `steer` (servo at rest there: its command, rate-limited and lagged angles all
    /// equal `steer`). The speed loop's set-point is the new motor speed and its integral is zero; the ESC mode
    /// is kept. For rolling the true dynamics out from an estimated state (the optimizer's oracle).
    pub fn set_state(&mut self, s: &State, steer: f64) {
        let lr = self.p.vehicle.lr();
        let (sn, cs) = s.theta.sin_cos();
        self.body = [s.x + lr * cs, s.y + lr * sn, s.theta, s.vx, s.vy + lr * s.omega, s.omega];
        let max = self.p.vehicle.max_steer_rad;
        let steer = if steer.is_finite() { steer.clamp(-max, max) } else { 0.0 };
        self.steer = steer;
        self.steer_rate_limited = steer;
        self.servo_cmd = (self.p.servo.servo_per_rad * steer + self.p.servo.servo_offset).clamp(0.0, 1.0);
        self.setpoint = self.motor_speed();
        self.integral = 0.0;
        self.ax_prev = 0.0;
        self.accel = (0.0, 0.0);
    }

    pub fn esc_mode(&self) -> EscMode {
        self.esc
    }

    // ---- outputs ----

    /// Pose and body twist of the rear-axle centre; heading wrapped to (-pi, pi].
    pub fn state(&self) -> State {
        let [x, y, psi, vx, vy, r] = self.body;
        let lr = self.p.vehicle.lr();
        let (s, c) = psi.sin_cos();
        State { x: x - lr * c, y: y - lr * s, theta: wrap_angle(psi), vx, vy: vy - lr * r, omega: r }
    }

    /// Heading without wrapping (continuous) [rad].
    pub fn heading_unwrapped(&self) -> f64 {
        self.body[2]
    }

    /// Actual steering angle [rad].
    pub fn steer(&self) -> f64 {
        self.steer
    }

    /// Rolling speed of the driven wheels, as the motor sees it [m/s].
    pub fn wheel_speed(&self) -> f64 {
        self.motor_speed()
    }

    /// Motor electrical RPM, through the true motor map.
    pub fn erpm(&self) -> f64 {
        let v = self.motor_speed();
        if v.abs() < 1e-6 {
            0.0
        } else {
            self.p.esc.erpm_per_mps * v + self.p.esc.erpm_offset
        }
    }

    /// Acceleration of the centre of mass in the body frame `(ax, ay)` [m/s^2], last step.
    pub fn accel_cg(&self) -> (f64, f64) {
        self.accel
    }

    /// Everything finite?
    pub fn is_finite(&self) -> bool {
        self.body.iter().all(|v| v.is_finite())
            && self.steer.is_finite()
            && self.setpoint.is_finite()
            && self.integral.is_finite()
            && self.accel.0.is_finite()
            && self.accel.1.is_finite()
    }

    /// What the VESC would report in a GET_VALUES reply.
    pub fn values(&self) -> Values {
        let e = self.erpm();
        let motor_current = self.fx_total / self.p.esc.newton_per_amp.max(1e-9);
        let duty = (e / self.p.esc.max_erpm).clamp(-1.0, 1.0);
        Values {
            temp_fet: 30.0,
            temp_motor: 35.0,
            avg_motor_current: motor_current,
            avg_input_current: motor_current * duty,
            duty,
            rpm: e,
            input_voltage: self.p.esc.input_voltage,
            tachometer: self.tachometer as i64 as i32,
            tachometer_abs: self.tachometer_abs as i64 as i32,
            ..Default::default()
        }
    }

    fn motor_speed(&self) -> f64 {
        motor_speed(&self.body, self.steer, self.p.vehicle.lf())
    }

    // ---- dynamics ----

    /// Advances one integration step.
    pub fn step(&mut self) {
        let dt = self.dt;
        self.step_servo(dt);
        self.step_esc(dt);

        let b0 = self.body;
        let k1 = self.eval(&b0);
        let k2 = self.eval(&add(&b0, &k1.deriv, dt / 2.0));
        let k3 = self.eval(&add(&b0, &k2.deriv, dt / 2.0));
        let k4 = self.eval(&add(&b0, &k3.deriv, dt));
        for (i, x) in self.body.iter_mut().enumerate() {
            *x = b0[i] + dt / 6.0 * (k1.deriv[i] + 2.0 * k2.deriv[i] + 2.0 * k3.deriv[i] + k4.deriv[i]);
        }
        self.accel = k1.accel;
        self.fx_total = k1.fx_total;
        self.ax_prev = k1.accel.0;
        // Keep the heading bounded without a jump in the physics (sin/cos only see it mod 2 pi).
        if self.body[2].abs() > 1e6 {
            self.body[2] = wrap_angle(self.body[2]);
        }

        // Tachometer: 6 counts per electrical revolution, as the VESC counts commutations.
        let counts = self.erpm() / 60.0 * 6.0 * dt;
        self.tachometer += counts;
        self.tachometer_abs += counts.abs();
        self.steps += 1;
    }

    fn step_servo(&mut self, dt: f64) {
        let sv = &self.p.servo;
        let max = self.p.vehicle.max_steer_rad;
        let target = ((self.servo_cmd - sv.servo_offset) / sv.servo_per_rad).clamp(-max, max);
        let rate = sv.rate_radps * dt;
        self.steer_rate_limited += (target - self.steer_rate_limited).clamp(-rate, rate);
        if sv.lag_s > 0.0 {
            let a = (dt / sv.lag_s).min(1.0);
            self.steer += a * (self.steer_rate_limited - self.steer);
        } else {
            self.steer = self.steer_rate_limited;
        }
    }

    fn step_esc(&mut self, dt: f64) {
        let e = &self.p.esc;
        let vm = self.motor_speed();
        match self.esc {
            EscMode::Released | EscMode::Braking { .. } => {
                self.setpoint = vm;
                self.integral = 0.0;
            }
            EscMode::Driving { target_erpm } => {
                let target = if target_erpm.abs() < e.erpm_deadband {
                    0.0
                } else {
                    (target_erpm - e.erpm_offset) / e.erpm_per_mps
                };
                let dv = target - self.setpoint;
                let speeding_up = target.abs() > self.setpoint.abs() && target * self.setpoint >= 0.0;
                let rate = if speeding_up { e.max_accel_mps2 } else { e.max_decel_mps2 } * dt;
                self.setpoint += dv.clamp(-rate, rate);
                // Anti-windup: the integral alone never asks for more than the force limit.
                let lim = self.force_limit_mps2() / e.speed_ki_per_s2.max(1e-9);
                self.integral = (self.integral + (self.setpoint - vm) * dt).clamp(-lim, lim);
            }
        }
    }

    /// The largest acceleration the speed loop commands (beyond its ramp limits, so it can track them).
    fn force_limit_mps2(&self) -> f64 {
        1.5 * self.p.esc.max_accel_mps2.max(self.p.esc.max_decel_mps2)
    }

    fn eval(&self, b: &Body) -> Eval {
        let v = &self.p.vehicle;
        let (m, lf, lr, l) = (v.mass_kg, v.lf(), v.lr(), v.wheelbase_m);
        let [_, _, psi, vx, vy, r] = *b;
        let delta = self.steer;
        let (sd, cd) = delta.sin_cos();

        // Loads with longitudinal transfer (from the last step's acceleration).
        let fzf = (m * (G * lr - v.cg_height_m * self.ax_prev) / l).max(0.0);
        let fzr = (m * (G * lf + v.cg_height_m * self.ax_prev) / l).max(0.0);
        let fz_sum = (fzf + fzr).max(1e-9);

        // Contact-patch velocities in each wheel's frame.
        let (vfx, vfy) = (vx, vy + lf * r);
        let uf = vfx * cd + vfy * sd;
        let wf = -vfx * sd + vfy * cd;
        let (ur, wr) = (vx, vy - lr * r);
        let alpha_f = (-wf).atan2(uf.abs());
        let alpha_r = (-wr).atan2(ur.abs());

        // Longitudinal force of the drivetrain, split between the axles by load.
        let vm = 0.5 * (uf + ur);
        let e = &self.p.esc;
        let a_long = match self.esc {
            EscMode::Released => -(v.drag_const_mps2 * (vm / 0.05).tanh() + v.drag_linear_per_s * vm),
            EscMode::Braking { current_a } => -current_a * e.brake_decel_per_amp * (vm / 0.05).tanh(),
            EscMode::Driving { .. } => {
                let lim = self.force_limit_mps2();
                (e.speed_kp_per_s * (self.setpoint - vm) + e.speed_ki_per_s2 * self.integral).clamp(-lim, lim)
            }
        };
        let (fxf, fxr) = (m * a_long * fzf / fz_sum, m * a_long * fzr / fz_sum);
        // Lateral forces.
        let bf = v.front_cornering_stiffness / (v.pacejka_c * v.mu);
        let br = v.rear_cornering_stiffness / (v.pacejka_c * v.mu);
        let fyf = magic(bf, v.pacejka_c, v.mu * fzf, v.pacejka_e, alpha_f);
        let fyr = magic(br, v.pacejka_c, v.mu * fzr, v.pacejka_e, alpha_r);
        // Friction circle per axle.
        let (fxf, fyf) = friction_circle(fxf, fyf, v.mu * fzf);
        let (fxr, fyr) = friction_circle(fxr, fyr, v.mu * fzr);

        // Body-frame forces of the axles.
        let fx_body = fxf * cd - fyf * sd + fxr;
        let fy_body = fxf * sd + fyf * cd + fyr;
        let mz = lf * (fxf * sd + fyf * cd) - lr * fyr;

        let dyn_vx = fx_body / m + vy * r;
        let dyn_vy = fy_body / m - vx * r;
        let dyn_r = mz / v.yaw_inertia_kgm2;

        // Kinematic bicycle (rear axle without lateral slip), relaxed towards.
        let r_kin = vx * delta.tan() / l;
        let vy_kin = lr * r_kin;
        // The pull towards the kinematic values is a tire force too: it stays within friction.
        let kin_vx = (fxf + fxr) / m;
        let a_max = v.mu * G;
        let kin_vy = ((vy_kin - vy) / v.kinematic_relax_s).clamp(-a_max, a_max);
        let yaw_max = a_max * m * lf.max(lr) / v.yaw_inertia_kgm2;
        let kin_r = ((r_kin - r) / v.kinematic_relax_s).clamp(-yaw_max, yaw_max);

        // Blend on the speed over ground, so a car sliding sideways stays in the dynamic model.
        let w = smoothstep((vx.hypot(vy) - v.blend_low_mps) / (v.blend_high_mps - v.blend_low_mps));
        let dvx = w * dyn_vx + (1.0 - w) * kin_vx;
        let dvy = w * dyn_vy + (1.0 - w) * kin_vy;
        let dr = w * dyn_r + (1.0 - w) * kin_r;

        let (sp, cp) = psi.sin_cos();
        Eval {
            deriv: [vx * cp - vy * sp, vx * sp + vy * cp, r, dvx, dvy, dr],
            fx_total: fxf + fxr,
            // Inertial acceleration of the centre of mass in the body frame: dv/dt + omega x v.
            accel: (dvx - vy * r, dvy + vx * r),
        }
    }
}

/// The motor's view of the car's speed: the mean rolling speed of the front and rear axles.
fn motor_speed(b: &Body, steer: f64, lf: f64) -> f64 {
    let [_, _, _, vx, vy, r] = *b;
    let (sd, cd) = steer.sin_cos();
    0.5 * (vx * cd + (vy + lf * r) * sd + vx)
}

fn friction_circle(fx: f64, fy: f64, max: f64) -> (f64, f64) {
    let f = fx.hypot(fy);
    if f > max && f > 0.0 {
        let k = max / f;
        (fx * k, fy * k)
    } else {
        (fx, fy)
    }
}

fn add(b: &Body, d: &Body, h: f64) -> Body {
    let mut o = *b;
    for i in 0..6 {
        o[i] += d[i] * h;
    }
    o
}

pub use fkd_common::geometry::wrap_angle;
