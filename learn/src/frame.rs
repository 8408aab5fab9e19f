//! The model's frame: every input is expressed in the frame of the newest past state `s0`, so the model
//! does not depend on where the car is or which way it points; outputs come back in the same frame and the
//! caller transforms them to the world. Positions are rotated and translated, headings are relative;
//! `vx, vy, omega` are body-frame already and stay as they are. Controls `(v, omega)` are frame-free.
//!
//! One implementation, used by training, export checks and inference alike.

use fkd_common::State;

/// A state in the frame of `origin` (heading relative, continuous: no wrapping).
pub fn to_local(origin: &State, s: &State) -> State {
    let (sn, cs) = origin.theta.sin_cos();
    let (dx, dy) = (s.x - origin.x, s.y - origin.y);
    State {
        x: cs * dx + sn * dy,
        y: -sn * dx + cs * dy,
        theta: s.theta - origin.theta,
        vx: s.vx,
        vy: s.vy,
        omega: s.omega,
    }
}

/// The inverse of [`to_local`].
pub fn to_world(origin: &State, l: &State) -> State {
    let (sn, cs) = origin.theta.sin_cos();
    State {
        x: origin.x + cs * l.x - sn * l.y,
        y: origin.y + sn * l.x + cs * l.y,
        theta: origin.theta + l.theta,
        vx: l.vx,
        vy: l.vy,
        omega: l.omega,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn st() -> impl Strategy<Value = State> {
        (-50.0..50.0f64, -50.0..50.0f64, -10.0..10.0f64, -5.0..5.0f64, -2.0..2.0f64, -3.0..3.0f64)
            .prop_map(|(x, y, theta, vx, vy, omega)| State { x, y, theta, vx, vy, omega })
    }

    proptest! {
        #[test]
        fn round_trip(o in st(), s in st()) {
            let back = to_world(&o, &to_local(&o, &s));
            for (a, b) in back.to_array().iter().zip(s.to_array()) {
                prop_assert!((a - b).abs() < 1e-9);
            }
        }

        #[test]
        fn the_origin_is_zero_and_distances_are_kept(o in st(), s in st()) {
            let z = to_local(&o, &o);
            prop_assert!(z.x.abs() < 1e-12 && z.y.abs() < 1e-12 && z.theta.abs() < 1e-12);
            let l = to_local(&o, &s);
            let d_world = (s.x - o.x).hypot(s.y - o.y);
            prop_assert!((l.x.hypot(l.y) - d_world).abs() < 1e-9);
        }
    }

    #[test]
    fn forward_of_a_car_heading_north_is_local_x() {
        let o = State { x: 1.0, y: 2.0, theta: std::f64::consts::FRAC_PI_2, ..Default::default() };
        let s = State { x: 1.0, y: 5.0, theta: std::f64::consts::FRAC_PI_2 + 0.1, ..Default::default() };
        let l = to_local(&o, &s);
        assert!((l.x - 3.0).abs() < 1e-12 && l.y.abs() < 1e-12 && (l.theta - 0.1).abs() < 1e-12);
    }
}
