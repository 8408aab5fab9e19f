//! The tensor layout of the models (the ONNX contract), in one place.
//!
//! FKD: input `[B, 80]` = the past 10 states (oldest first, newest last; each `x, y, theta, vx, vy, omega`)
//! in the frame of the newest past state, then the next 10 controls (each `v, omega`); output `[B, 60]` = the
//! next 10 states in that same frame. IKD: input `[B, 120]` = the past 10 states then the desired next 10
//! states, both in the frame of the newest past state; output `[B, 20]` = the next 10 controls.
//! Values are f32; normalization lives inside the exported graph, so these are raw SI values.

use fkd_common::{Control, State};

use crate::frame::{to_local, to_world};
use crate::model::{CHUNK, CONTROL_DIM, HISTORY, STATE_DIM};

pub const FKD_IN: usize = HISTORY * STATE_DIM + CHUNK * CONTROL_DIM;
pub const FKD_OUT: usize = CHUNK * STATE_DIM;
pub const IKD_IN: usize = HISTORY * STATE_DIM + CHUNK * STATE_DIM;
pub const IKD_OUT: usize = CHUNK * CONTROL_DIM;

fn put_state(out: &mut [f32], s: &State) {
    for (o, v) in out.iter_mut().zip(s.to_array()) {
        *o = v as f32;
    }
}

/// Writes the past states in the frame of the newest one; returns that origin.
fn put_history(history: &[State; HISTORY], out: &mut [f32]) -> State {
    let origin = history[HISTORY - 1];
    for (i, s) in history.iter().enumerate() {
        put_state(&mut out[i * STATE_DIM..(i + 1) * STATE_DIM], &to_local(&origin, s));
    }
    origin
}

/// FKD input row; returns the origin (newest past state) to turn the output back into the world.
pub fn fkd_input(history: &[State; HISTORY], controls: &[Control], out: &mut [f32]) -> State {
    assert!(
        controls.len() == CHUNK && out.len() == FKD_IN,
        "fkd_input: {} controls, {} floats",
        controls.len(),
        out.len()
    );
    let origin = put_history(history, out);
    let base = HISTORY * STATE_DIM;
    for (i, c) in controls.iter().enumerate() {
        out[base + i * CONTROL_DIM] = c.v as f32;
        out[base + i * CONTROL_DIM + 1] = c.omega as f32;
    }
    origin
}

/// FKD output row → world-frame states.
pub fn fkd_output(origin: &State, row: &[f32], out: &mut [State]) {
    assert!(row.len() == FKD_OUT && out.len() == CHUNK);
    for (i, o) in out.iter_mut().enumerate() {
        let r = &row[i * STATE_DIM..(i + 1) * STATE_DIM];
        let l = State::from_array([r[0] as f64, r[1] as f64, r[2] as f64, r[3] as f64, r[4] as f64, r[5] as f64]);
        *o = to_world(origin, &l);
    }
}

/// FKD target row: the true next states in the frame of the newest past state.
pub fn fkd_target(origin: &State, next: &[State], out: &mut [f32]) {
    assert!(next.len() == CHUNK && out.len() == FKD_OUT);
    for (i, s) in next.iter().enumerate() {
        put_state(&mut out[i * STATE_DIM..(i + 1) * STATE_DIM], &to_local(origin, s));
    }
}

/// IKD input row: past states and desired next states; returns the origin.
pub fn ikd_input(history: &[State; HISTORY], desired: &[State], out: &mut [f32]) -> State {
    assert!(desired.len() == CHUNK && out.len() == IKD_IN);
    let origin = put_history(history, out);
    let base = HISTORY * STATE_DIM;
    for (i, s) in desired.iter().enumerate() {
        put_state(&mut out[base + i * STATE_DIM..base + (i + 1) * STATE_DIM], &to_local(&origin, s));
    }
    origin
}

/// IKD output row → controls.
pub fn ikd_output(row: &[f32], out: &mut [Control]) {
    assert!(row.len() == IKD_OUT && out.len() == CHUNK);
    for (i, c) in out.iter_mut().enumerate() {
        *c = Control { v: row[i * CONTROL_DIM] as f64, omega: row[i * CONTROL_DIM + 1] as f64 };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fkd_layout_and_round_trip() {
        let mut h = [State::default(); HISTORY];
        for (i, s) in h.iter_mut().enumerate() {
            *s = State { x: 10.0 + i as f64 * 0.1, y: 5.0, theta: 0.0, vx: 2.0, vy: 0.0, omega: 0.0 };
        }
        let c = [Control { v: 2.0, omega: 0.1 }; CHUNK];
        let mut row = [0f32; FKD_IN];
        let o = fkd_input(&h, &c, &mut row);
        assert_eq!(o, h[9]);
        assert_eq!(&row[54..60], &[0.0, 0.0, 0.0, 2.0, 0.0, 0.0], "newest past state is the origin");
        assert!((row[0] + 0.9).abs() < 1e-6, "oldest is 0.9 m behind");
        assert_eq!(&row[60..62], &[2.0, 0.1]);
        let next: Vec<State> =
            (1..=CHUNK).map(|k| State { x: 10.9 + 0.1 * k as f64, y: 5.0, vx: 2.0, ..Default::default() }).collect();
        let mut tgt = [0f32; FKD_OUT];
        fkd_target(&o, &next, &mut tgt);
        let mut back = [State::default(); CHUNK];
        fkd_output(&o, &tgt, &mut back);
        for (a, b) in back.iter().zip(&next) {
            assert!((a.x - b.x).abs() < 1e-5 && (a.y - b.y).abs() < 1e-5);
        }
    }
}
