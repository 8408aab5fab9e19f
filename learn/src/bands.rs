//! The bands and horizons of the open-loop evaluation (shared by training's validation and `fkd-evaluate`):
//! speed bands, lateral-acceleration bands, and the error statistics at each horizon. No training code here,
//! so the evaluation builds without candle.

use serde::Serialize;

use crate::dataset::Window;

/// Errors at one horizon.
#[derive(Debug, Clone, Serialize)]
pub struct HorizonError {
    pub horizon_s: f64,
    pub pos_median_m: f64,
    pub pos_mean_m: f64,
    pub pos_p90_m: f64,
    pub heading_median_rad: f64,
    pub heading_mean_rad: f64,
}

/// Open-loop validation errors of the FKD and of the kinematic bicycle, for one speed band.
#[derive(Debug, Clone, Serialize)]
pub struct BandErrors {
    /// One of [`BANDS`].
    pub band: String,
    pub windows: usize,
    pub fkd: Vec<HorizonError>,
    pub bicycle: Vec<HorizonError>,
}

/// Horizons of the validation errors [s].
pub const EVAL_HORIZONS_S: [f64; 4] = [0.5, 1.0, 2.0, 3.0];

pub(crate) fn percentile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    v[i]
}

pub(crate) fn horizon_errors(pos: &[Vec<f64>], head: &[Vec<f64>]) -> Vec<HorizonError> {
    EVAL_HORIZONS_S
        .iter()
        .enumerate()
        .map(|(h, &horizon_s)| {
            let (mut p, mut a) = (pos[h].clone(), head[h].clone());
            let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
            HorizonError {
                horizon_s,
                pos_mean_m: mean(&p),
                heading_mean_rad: mean(&a),
                pos_median_m: percentile(&mut p, 0.5),
                pos_p90_m: percentile(&mut p, 0.9),
                heading_median_rad: percentile(&mut a, 0.5),
            }
        })
        .collect()
}

/// The speed bands of the evaluation (speed over ground at t_a; reversing windows are in [`REVERSING`]).
pub fn speed_band(v: f64) -> usize {
    if v < 1.5 {
        1
    } else if v <= 2.5 {
        2
    } else {
        3
    }
}

/// The lateral-acceleration bands of the evaluation ([`Window::lateral_accel`], the largest over the first
/// second): 4, 5, 6 (after the speed bands in [`BANDS`]; [`crate::dataset::lateral_class`]).
pub fn lateral_band(a: f64) -> usize {
    4 + crate::dataset::lateral_class(a)
}

/// Names of the bands: 0 = all windows, then [`speed_band`]'s 1, 2, 3, then [`lateral_band`]'s 4, 5, 6, then
/// [`REVERSING`] (7). A window is in "all", one speed band or "reversing", and one lateral-acceleration band.
pub const BANDS: [&str; 8] =
    ["all", "< 1.5 m/s", "1.5-2.5 m/s", "> 2.5 m/s", "< 4 m/s²", "4-7 m/s²", "> 7 m/s²", "reversing"];

/// The band of windows whose car drives backwards (forward speed below [`REVERSING_MPS`]) at t_a or within the
/// first second after it, instead of their speed band: the connector plans reverse manoeuvres, so a model
/// that never saw reversing shows here.
pub const REVERSING: usize = 7;

/// Forward speed below which a window counts as [`REVERSING`] [m/s].
pub const REVERSING_MPS: f64 = -0.2;

/// The bands window `w` counts in: all, its speed band (or [`REVERSING`]), its lateral-acceleration band.
pub fn bands_of(w: &Window, tau_s: f64) -> [usize; 3] {
    let now = &w.history[w.history.len() - 1];
    let reversing = now.vx < REVERSING_MPS || w.first_second(tau_s).iter().any(|s| s.vx < REVERSING_MPS);
    let speed = if reversing { REVERSING } else { speed_band(w.speed()) };
    [0, speed, lateral_band(w.lateral_accel(tau_s))]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::HORIZON;
    use crate::model::HISTORY;
    use fkd_common::{Control, State};

    fn window(v_now: f64, v_future: impl Fn(usize) -> f64) -> Window {
        let s = |vx| State { vx, ..Default::default() };
        Window {
            history: [s(v_now); HISTORY],
            past: [Control::default(); HISTORY],
            controls: [Control::default(); HORIZON],
            future: std::array::from_fn(|i| s(v_future(i))),
        }
    }

    #[test]
    fn reversing_windows_leave_their_speed_band() {
        let tau = 0.05;
        // Forward at 2 m/s throughout: its speed band.
        assert_eq!(bands_of(&window(2.0, |_| 2.0), tau)[1], 2);
        // Reversing at t_a, or braking into reverse within the first second: reversing.
        assert_eq!(bands_of(&window(-0.5, |_| -0.5), tau)[1], REVERSING);
        assert_eq!(bands_of(&window(1.0, |i| 1.0 - 0.1 * i as f64), tau)[1], REVERSING);
        // Into reverse only after the first second (i >= 20): still its speed band; slow creeping back is not
        // reversing either.
        assert_eq!(bands_of(&window(1.0, |i| if i < 25 { 1.0 } else { -1.0 }), tau)[1], 1);
        assert_eq!(bands_of(&window(-0.1, |_| -0.1), tau)[1], 1);
        assert_eq!(BANDS[REVERSING], "reversing");
    }
}
