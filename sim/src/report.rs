//! Physics figures of the plant: steady circles at a constant steering angle, driven through the same
//! actuator interface the VESC emulator uses. `fkd-sim --physics-report` prints them; the physics tests
//! assert on them.

use crate::params::SimParams;
use crate::plant::Car;

/// The result of driving a constant speed command and steering angle until steady.
#[derive(Debug, Clone, Copy)]
pub struct Circle {
    pub speed_cmd: f64,
    pub steer_cmd: f64,
    /// `L / tan(delta)`.
    pub kinematic_radius: f64,
    /// Radius of the circle fitted to the rear axle's path once steady.
    pub radius: f64,
    /// Mean forward speed once steady.
    pub speed: f64,
    /// Mean body side-slip angle `atan(vy / vx)` at the rear axle once steady [rad].
    pub slip_angle: f64,
    /// Peak magnitude of the lateral acceleration (centre of mass, body frame) over the whole run.
    pub peak_lateral_accel: f64,
    /// Peak magnitude of the total horizontal acceleration over the whole run.
    pub peak_accel: f64,
}

/// Least-squares (Kasa) circle fit; returns the radius.
pub fn fit_circle_radius(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    let (mx, my) = points.iter().fold((0.0, 0.0), |(a, b), &(x, y)| (a + x / n, b + y / n));
    // Solve for centre (a, b) in centred coordinates: minimize sum (u^2 + v^2 - 2 a u - 2 b v - c)^2.
    let (mut suu, mut suv, mut svv, mut suz, mut svz, mut sz) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for &(x, y) in points {
        let (u, v) = (x - mx, y - my);
        let z = u * u + v * v;
        suu += u * u;
        suv += u * v;
        svv += v * v;
        suz += u * z;
        svz += v * z;
        sz += z;
    }
    let det = 4.0 * (suu * svv - suv * suv);
    if det.abs() < 1e-12 {
        return f64::INFINITY;
    }
    let a = (2.0 * suz * svv - 2.0 * svz * suv) / det;
    let b = (2.0 * svz * suu - 2.0 * suz * suv) / det;
    (a * a + b * b + sz / n).sqrt()
}

/// Drives `speed` [m/s] with steering angle `steer` [rad] through the true actuator maps for `settle_s`,
/// then measures for `measure_s`.
pub fn steady_circle(p: &SimParams, speed: f64, steer: f64, settle_s: f64, measure_s: f64) -> Circle {
    let mut car = Car::new(p);
    let erpm = p.esc.erpm_per_mps * speed + p.esc.erpm_offset;
    let servo = p.servo.servo_per_rad * steer + p.servo.servo_offset;
    car.set_servo(servo);
    car.set_rpm(erpm);
    let settle = (settle_s / car.dt()).round() as u64;
    let measure = (measure_s / car.dt()).round() as u64;
    let mut points = Vec::with_capacity(measure as usize / 10 + 1);
    let (mut peak_lat, mut peak, mut speed_sum, mut slip_sum, mut n) = (0.0f64, 0.0f64, 0.0, 0.0, 0.0);
    for i in 0..settle + measure {
        car.step();
        let (ax, ay) = car.accel_cg();
        peak_lat = peak_lat.max(ay.abs());
        peak = peak.max(ax.hypot(ay));
        if i >= settle && i % 10 == 0 {
            let s = car.state();
            points.push((s.x, s.y));
            speed_sum += s.vx;
            slip_sum += s.vy.atan2(s.vx);
            n += 1.0;
        }
    }
    Circle {
        speed_cmd: speed,
        steer_cmd: steer,
        kinematic_radius: p.vehicle.wheelbase_m / steer.tan(),
        radius: fit_circle_radius(&points),
        speed: speed_sum / n,
        slip_angle: slip_sum / n,
        peak_lateral_accel: peak_lat,
        peak_accel: peak,
    }
}

/// The report `fkd-sim --physics-report` prints.
pub fn physics_report(p: &SimParams) -> String {
    use std::fmt::Write;
    let mu_g = p.vehicle.mu * crate::plant::G;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "Steady circles at constant steering (settle 8 s, measure 4 s), rear-axle path; mu*g = {mu_g:.2} m/s^2"
    );
    let _ = writeln!(
        out,
        "{:>7} {:>8} {:>9} {:>9} {:>8} {:>8} {:>9} {:>10} {:>9}",
        "v_cmd", "steer", "R_kin", "R", "R/R_kin", "v", "slip", "peak_a_y", "peak_|a|"
    );
    for &(v, d) in &[
        (0.5, 0.3),
        (0.5, 0.15),
        (1.0, 0.3),
        (2.0, 0.3),
        (3.0, 0.3),
        (4.0, 0.3),
        (5.0, 0.3),
        (3.0, 0.15),
        (4.0, 0.15),
        (5.0, 0.15),
    ] {
        let c = steady_circle(p, v, d, 8.0, 4.0);
        let _ = writeln!(
            out,
            "{:>7.2} {:>8.3} {:>9.3} {:>9.3} {:>8.3} {:>8.3} {:>9.4} {:>10.3} {:>9.3}",
            c.speed_cmd,
            c.steer_cmd,
            c.kinematic_radius,
            c.radius,
            c.radius / c.kinematic_radius,
            c.speed,
            c.slip_angle,
            c.peak_lateral_accel,
            c.peak_accel
        );
    }
    out
}
