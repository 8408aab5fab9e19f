//! Physics tests of the plant. `fkd-sim --physics-report` prints the same figures.

use fkd_sim::plant::{Car, EscMode, G};
use fkd_sim::report::steady_circle;
use fkd_sim::SimParams;
use proptest::prelude::*;

fn car() -> SimParams {
    SimParams::default_car()
}

#[test]
fn low_speed_radius_is_the_kinematic_one() {
    let p = car();
    for steer in [0.1, 0.2, 0.3, 0.45] {
        let c = steady_circle(&p, 0.5, steer, 8.0, 4.0);
        let err = c.radius / c.kinematic_radius - 1.0;
        assert!(err.abs() < 0.02, "steer {steer}: R {:.4} vs L/tan(delta) {:.4}", c.radius, c.kinematic_radius);
    }
}

#[test]
fn high_speed_understeers_and_never_exceeds_the_friction_limit() {
    let p = car();
    let mu_g = p.vehicle.mu * G;
    let mut last = 0.0;
    for v in [1.0, 2.0, 3.0, 4.0, 5.0] {
        let c = steady_circle(&p, v, 0.3, 8.0, 4.0);
        assert!(c.radius > last, "radius must grow with speed: {v} m/s gives {:.3} after {last:.3}", c.radius);
        last = c.radius;
        assert!(
            c.peak_lateral_accel <= mu_g * (1.0 + 1e-9),
            "{v} m/s: a_y {:.3} > mu g {mu_g:.3}",
            c.peak_lateral_accel
        );
        assert!(c.peak_accel <= mu_g * (1.0 + 1e-9), "{v} m/s: |a| {:.3} > mu g {mu_g:.3}", c.peak_accel);
    }
    let fast = steady_circle(&p, 4.0, 0.3, 8.0, 4.0);
    // On a ~1 m kinematic radius at 4 m/s the front axle saturates: the car slides wide, near mu g.
    assert!(fast.radius > 1.5 * fast.kinematic_radius, "R {:.3}", fast.radius);
    assert!(fast.peak_lateral_accel > 0.9 * mu_g, "a_y {:.3}", fast.peak_lateral_accel);
    assert!(fast.slip_angle.abs() > 0.05, "body slip {:.4}", fast.slip_angle);
    // Below the limit the radius still grows (linear-range understeer), on a 2 m radius at 3 m/s.
    let mid = steady_circle(&p, 3.0, 0.15, 8.0, 4.0);
    assert!(mid.radius > 1.03 * mid.kinematic_radius && mid.peak_lateral_accel < mu_g);
}

#[test]
fn released_motor_coasts_down_and_brake_stops_faster() {
    let p = car();
    let run = |brake: bool| {
        let mut c = Car::new(&p);
        c.set_rpm(p.esc.erpm_per_mps * 2.0 + p.esc.erpm_offset);
        for _ in 0..3000 {
            c.step();
        }
        assert!((c.state().vx - 2.0).abs() < 0.05, "speed loop reaches 2 m/s: {}", c.state().vx);
        if brake {
            c.set_brake(20.0);
        } else {
            c.release_motor();
        }
        let mut t = 0.0;
        while c.state().vx > 0.02 && t < 20.0 {
            c.step();
            t += c.dt();
        }
        t
    };
    let coast = run(false);
    let brake = run(true);
    assert!(coast < 10.0 && coast > 1.0, "coast-down takes {coast:.2} s");
    assert!(brake < 0.6 && brake < coast, "braking takes {brake:.2} s");
}

#[test]
fn the_plant_is_deterministic() {
    let p = car();
    let run = || {
        let mut c = Car::new(&p);
        c.set_rpm(12000.0);
        c.set_servo(0.3);
        for _ in 0..4000 {
            c.step();
        }
        c.state()
    };
    assert_eq!(run(), run());
}

#[derive(Debug, Clone)]
enum Cmd {
    Rpm(f64),
    Servo(f64),
    Brake(f64),
    Release,
}

fn cmd() -> impl Strategy<Value = Cmd> {
    prop_oneof![
        (-40000.0..40000.0f64).prop_map(Cmd::Rpm),
        (-0.5..1.5f64).prop_map(Cmd::Servo),
        (0.0..80.0f64).prop_map(Cmd::Brake),
        Just(Cmd::Release),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn random_commands_never_produce_nan_or_infinity(cmds in proptest::collection::vec((cmd(), 1usize..400), 1..40)) {
        let p = car();
        let mut c = Car::new(&p);
        for (k, steps) in cmds {
            match k {
                Cmd::Rpm(e) => c.set_rpm(e),
                Cmd::Servo(s) => c.set_servo(s),
                Cmd::Brake(a) => c.set_brake(a),
                Cmd::Release => c.release_motor(),
            }
            for _ in 0..steps {
                c.step();
                prop_assert!(c.is_finite(), "non-finite state after {:?}: {:?}", k, c.state());
                prop_assert!(c.state().is_finite());
                let (ax, ay) = c.accel_cg();
                // Friction bounds every force; in the low-speed blend the kinematic pull is friction-limited per
                // axis, so the total stays within twice mu g.
                prop_assert!(ax.hypot(ay) <= 2.0 * p.vehicle.mu * G, "acceleration {ax}, {ay}");
            }
        }
        let _ = EscMode::Released;
    }
}

#[test]
fn set_state_puts_the_car_where_state_reports_it() {
    let p = fkd_sim::SimParams::default_car();
    let mut car = fkd_sim::Car::new(&p);
    let s = fkd_common::State { x: 1.0, y: -2.0, theta: 7.0, vx: 2.0, vy: 0.1, omega: 0.5 };
    car.set_state(&s, 0.2);
    let r = car.state();
    assert!((r.x - s.x).abs() < 1e-12 && (r.y - s.y).abs() < 1e-12, "{r:?}");
    assert!((r.vx - s.vx).abs() < 1e-12 && (r.vy - s.vy).abs() < 1e-12 && (r.omega - s.omega).abs() < 1e-12);
    assert!((car.heading_unwrapped() - 7.0).abs() < 1e-12);
    assert!((r.theta - fkd_sim::plant::wrap_angle(7.0)).abs() < 1e-12);
    assert_eq!(car.steer(), 0.2);
    car.set_state(&s, 9.0);
    assert_eq!(car.steer(), p.vehicle.max_steer_rad);
    // It rolls on from there: one step at 1 kHz moves it about vx * dt along its heading.
    car.set_state(&s, 0.0);
    car.step();
    let r2 = car.state();
    assert!(((r2.x - r.x).hypot(r2.y - r.y) - 2.0e-3).abs() < 2e-4, "{r2:?}");
}
