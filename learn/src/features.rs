//! The tensor layout of the models (the ONNX contract), in one place.
//!
//! FKD, layout v1: input `[B, 80]` = the past 10 states (oldest first, newest last; each `x, y, theta, vx,
//! vy, omega`) in the frame of the newest past state, then the next 10 controls (each `v, omega`); output
//! `[B, 60]` = the next 10 states in that same frame. Layout v2 ([`FkdLayout::V2`]): the same 80 floats, then
//! the 10 past controls `u(t0 - 10 tau) .. u(t0 - tau)` (oldest first: the controls in force over the
//! history's steps, the last one drove the car into the newest past state), `[B, 100]`, so the model sees
//! what the actuators were told (a lagging servo's target, an ESC's ramp) and not only what the car did. IKD: input `[B, 120]` = the past 10 states then the desired next 10
//! states, both in the frame of the newest past state; output `[B, 20]` = the next 10 controls.
//! Values are f32; normalization lives inside the exported graph, so these are raw SI values.

use fkd_common::{Control, State};

use crate::frame::{to_local, to_world};
use crate::model::{CHUNK, CONTROL_DIM, HISTORY, STATE_DIM};

/// Floats of an FKD input row of layout v1 (and the first floats of a v2 row).
pub const FKD_IN: usize = HISTORY * STATE_DIM + CHUNK * CONTROL_DIM;
/// Where an FKD input row holds the call's commanded controls.
pub const CONTROLS: std::ops::Range<usize> = HISTORY * STATE_DIM..FKD_IN;
/// Floats of an FKD input row of layout v2: v1's, then the past controls.
pub const FKD_IN_V2: usize = FKD_IN + HISTORY * CONTROL_DIM;
pub const FKD_OUT: usize = CHUNK * STATE_DIM;
pub const IKD_IN: usize = HISTORY * STATE_DIM + CHUNK * STATE_DIM;
pub const IKD_OUT: usize = CHUNK * CONTROL_DIM;

/// The FKD input layouts (docs/onnx.md): which floats a row holds, and the `layout` metadata that says so.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FkdLayout {
    /// Past states and next controls (the paper's).
    V1,
    /// Past states, next controls, then past controls.
    V2,
}

impl FkdLayout {
    /// Floats of an input row.
    pub const fn inputs(self) -> usize {
        match self {
            FkdLayout::V1 => FKD_IN,
            FkdLayout::V2 => FKD_IN_V2,
        }
    }
    /// The layout with `inputs` floats per row, if any.
    pub fn from_inputs(inputs: usize) -> Option<Self> {
        [FkdLayout::V1, FkdLayout::V2].into_iter().find(|l| l.inputs() == inputs)
    }
    /// The `layout` metadata value of a model file.
    pub const fn metadata(self) -> &'static str {
        match self {
            FkdLayout::V1 => "optim-fkd/fkd-v1",
            FkdLayout::V2 => "optim-fkd/fkd-v2",
        }
    }
    /// What a row holds, in words.
    pub const fn describe(self) -> &'static str {
        match self {
            FkdLayout::V1 => "10 past states then 10 controls",
            FkdLayout::V2 => "10 past states, 10 controls, then the 10 past controls",
        }
    }
    pub const fn past_controls(self) -> bool {
        matches!(self, FkdLayout::V2)
    }
}

impl std::str::FromStr for FkdLayout {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "v1" => Ok(FkdLayout::V1),
            "v2" => Ok(FkdLayout::V2),
            _ => Err(format!("FKD layout `{s}`: expected v1 (past states, next controls) or v2 (also past controls)")),
        }
    }
}

/// What an FKD adds to its network's output inside the exported graph (not part of the contract: the file
/// still maps raw inputs to raw outputs, docs/onnx.md "Priors"). With a prior the network learns only the
/// residual, the difference between the true next states and the prior's, so its output normalization is
/// that of the residual.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Prior {
    /// The network's output is the prediction (the paper's).
    #[default]
    None,
    /// [`unicycle_prior`]: the states a unicycle reaches driving the call's 10 commanded controls exactly.
    Unicycle,
    /// The unicycle prior times [`fade_weight`] of the commanded speed: whole at low speed, where the car turns
    /// on its kinematic radius and the unicycle is nearly exact, nothing from [`FADE_TO_MPS`] up, where the tires
    /// slip and the network predicts everything itself (the unicycle prior made the fast tracking worse,
    /// docs/training.md "The faded unicycle prior").
    #[serde(rename = "faded-unicycle")]
    FadedUnicycle,
}

/// [`Prior::FadedUnicycle`]'s weight is 1 up to this mean commanded speed [m/s] ...
pub const FADE_FROM_MPS: f32 = 1.5;
/// ... and falls linearly to 0 at this one.
pub const FADE_TO_MPS: f32 = 3.0;

/// [`Prior::FadedUnicycle`]'s weight of one call: `clamp((FADE_TO - vbar) / (FADE_TO - FADE_FROM), 0, 1)`, `vbar` the
/// mean `|v|` of the call's 10 commanded controls (`controls`: 20 floats, `v, omega` pairs). The exported graph
/// computes the same (`onnx_export`).
pub fn fade_weight(controls: &[f32]) -> f32 {
    let vbar = controls.iter().step_by(CONTROL_DIM).map(|v| v.abs()).sum::<f32>() / CHUNK as f32;
    ((FADE_TO_MPS - vbar) / (FADE_TO_MPS - FADE_FROM_MPS)).clamp(0.0, 1.0)
}

impl Prior {
    /// Adds the prior's 10 states for one call's commanded `controls` (20 floats: what an FKD row holds at
    /// `CONTROLS`) to the output row `y` (60 floats).
    pub fn add(self, controls: &[f32], y: &mut [f32]) {
        let weight = match self {
            Prior::None => return,
            Prior::Unicycle => 1.0,
            Prior::FadedUnicycle => fade_weight(controls),
        };
        let mut p = [0f32; FKD_OUT];
        unicycle_prior(controls, &mut p);
        y.iter_mut().zip(p).for_each(|(v, q)| *v += weight * q);
    }

    /// The `prior` metadata value written with a model (descriptive).
    pub const fn metadata(self) -> &'static str {
        match self {
            Prior::None => "none",
            Prior::Unicycle => "unicycle: the output adds the states a unicycle reaches on the 10 commanded controls",
            Prior::FadedUnicycle => {
                "faded-unicycle: the output adds the unicycle's states on the 10 commanded controls, weighted 1 up to a \
                 mean commanded speed of 1.5 m/s, falling linearly to 0 at 3 m/s"
            }
        }
    }
}

/// The unicycle prior of one FKD call: from the origin of the call's frame, control `i` (`v, omega` of
/// `controls[2i..2i+2]`) driven exactly for τ = 0.05 s (midpoint heading), state `k` of `out` (60 floats) is
/// `x, y, theta` reached after `k + 1` controls, `vx = v`, `vy = 0`, `omega = omega` of the last of them.
/// The exported graph computes the same (`onnx_export`, CumSum over the steps).
pub fn unicycle_prior(controls: &[f32], out: &mut [f32]) {
    assert!(controls.len() == CHUNK * CONTROL_DIM && out.len() == FKD_OUT, "unicycle_prior: bad sizes");
    const TAU: f32 = crate::onnx_model::TAU_S as f32;
    let (mut x, mut y, mut th) = (0f32, 0f32, 0f32);
    for i in 0..CHUNK {
        let (v, w) = (controls[2 * i], controls[2 * i + 1]);
        let dth = w * TAU;
        th += dth;
        let mid = th - 0.5 * dth;
        x += v * TAU * mid.cos();
        y += v * TAU * mid.sin();
        out[i * STATE_DIM..(i + 1) * STATE_DIM].copy_from_slice(&[x, y, th, v, 0.0, w]);
    }
}

/// Writes controls as `v, omega` pairs.
pub fn put_controls(controls: &[Control], out: &mut [f32]) {
    assert_eq!(
        out.len(),
        controls.len() * CONTROL_DIM,
        "put_controls: {} controls, {} floats",
        controls.len(),
        out.len()
    );
    for (o, c) in out.chunks_exact_mut(CONTROL_DIM).zip(controls) {
        o[0] = c.v as f32;
        o[1] = c.omega as f32;
    }
}

/// The past controls as far as the states tell them, for where the executed ones are not known: each step's
/// control taken as the twist it ended in (`v = vx, omega = omega` of the state after it).
pub fn implied_past_controls(history: &[State; HISTORY]) -> [Control; HISTORY] {
    std::array::from_fn(|j| Control { v: history[j].vx, omega: history[j].omega })
}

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

/// FKD input row of layout v1 (`out` of [`FKD_IN`] floats) or v2 (`out` of [`FKD_IN_V2`]: `past` then goes
/// after them); returns the origin (newest past state) to turn the output back into the world.
pub fn fkd_input(
    history: &[State; HISTORY],
    past: &[Control; HISTORY],
    controls: &[Control],
    out: &mut [f32],
) -> State {
    assert!(
        controls.len() == CHUNK && (out.len() == FKD_IN || out.len() == FKD_IN_V2),
        "fkd_input: {} controls, {} floats",
        controls.len(),
        out.len()
    );
    let origin = put_history(history, out);
    let base = HISTORY * STATE_DIM;
    put_controls(controls, &mut out[base..FKD_IN]);
    if out.len() == FKD_IN_V2 {
        put_controls(past, &mut out[FKD_IN..]);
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
    fn the_unicycle_prior_drives_the_commanded_arc() {
        // 10 steps of v = 2, omega = 1 for 0.5 s: an arc of radius 2 through 0.5 rad.
        let c: Vec<f32> = (0..CHUNK).flat_map(|_| [2.0f32, 1.0]).collect();
        let mut out = [0f32; FKD_OUT];
        unicycle_prior(&c, &mut out);
        let last = &out[FKD_OUT - STATE_DIM..];
        assert!((last[2] - 0.5).abs() < 1e-6);
        assert!((last[0] - 2.0 * 0.5f32.sin()).abs() < 1e-4, "{last:?}");
        assert!((last[1] - 2.0 * (1.0 - 0.5f32.cos())).abs() < 1e-4, "{last:?}");
        assert_eq!(&last[3..], &[2.0, 0.0, 1.0]);
        // A step's own control: the first state after 0.05 s of v = 2, straight.
        let mut c2 = c.clone();
        c2[1] = 0.0;
        unicycle_prior(&c2, &mut out);
        assert_eq!(&out[..STATE_DIM], &[0.1, 0.0, 0.0, 2.0, 0.0, 0.0]);
    }

    #[test]
    fn the_faded_prior_is_whole_at_low_speed_and_gone_at_high_speed() {
        let at = |v: f32| -> Vec<f32> { (0..CHUNK).flat_map(|_| [v, 1.0f32]).collect() };
        assert_eq!(fade_weight(&at(1.0)), 1.0);
        assert_eq!(fade_weight(&at(-1.5)), 1.0, "reversing slowly is kinematic too");
        assert!((fade_weight(&at(2.25)) - 0.5).abs() < 1e-6);
        assert_eq!((fade_weight(&at(3.0)), fade_weight(&at(6.0))), (0.0, 0.0));
        // The mean commanded speed decides: half the steps at 1.5, half at 3 -> 2.25 m/s.
        let mixed: Vec<f32> = (0..CHUNK).flat_map(|i| [if i < CHUNK / 2 { 1.5f32 } else { 3.0 }, 0.0]).collect();
        assert!((fade_weight(&mixed) - 0.5).abs() < 1e-6);
        // add(): the unicycle's states times the weight, nothing added at speed.
        let (mut whole, mut faded, mut fast) = ([0f32; FKD_OUT], [0f32; FKD_OUT], [0f32; FKD_OUT]);
        Prior::Unicycle.add(&at(2.25), &mut whole);
        Prior::FadedUnicycle.add(&at(2.25), &mut faded);
        assert!(whole[FKD_OUT - STATE_DIM] > 1.0, "{whole:?}");
        for (w, f) in whole.iter().zip(faded) {
            assert!((0.5 * w - f).abs() < 1e-6, "{w} {f}");
        }
        Prior::FadedUnicycle.add(&at(4.0), &mut fast);
        assert!(fast.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn fkd_layout_and_round_trip() {
        let mut h = [State::default(); HISTORY];
        for (i, s) in h.iter_mut().enumerate() {
            *s = State { x: 10.0 + i as f64 * 0.1, y: 5.0, theta: 0.0, vx: 2.0, vy: 0.0, omega: 0.0 };
        }
        let c = [Control { v: 2.0, omega: 0.1 }; CHUNK];
        let past: [Control; HISTORY] = std::array::from_fn(|j| Control { v: j as f64, omega: -0.5 });
        let mut row = [0f32; FKD_IN];
        let o = fkd_input(&h, &past, &c, &mut row);
        let mut row2 = [0f32; FKD_IN_V2];
        assert_eq!(fkd_input(&h, &past, &c, &mut row2), o);
        assert_eq!(&row2[..FKD_IN], &row[..], "a v2 row starts with the v1 row");
        assert_eq!(&row2[FKD_IN..FKD_IN + 2], &[0.0, -0.5], "oldest past control first");
        assert_eq!(&row2[FKD_IN_V2 - 2..], &[9.0, -0.5]);
        assert_eq!(FkdLayout::from_inputs(100), Some(FkdLayout::V2));
        assert_eq!(FkdLayout::from_inputs(81), None);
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
