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
    /// `"all"`, `"< 1.5 m/s"`, `"1.5-2.5 m/s"`, `"> 2.5 m/s"` (speed over ground at t_a).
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

/// The speed bands of the evaluation (speed over ground at t_a).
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

/// Names of the bands: 0 = all windows, then [`speed_band`]'s 1, 2, 3, then [`lateral_band`]'s 4, 5, 6. A
/// window is in "all", one speed band and one lateral-acceleration band.
pub const BANDS: [&str; 7] = ["all", "< 1.5 m/s", "1.5-2.5 m/s", "> 2.5 m/s", "< 4 m/s²", "4-7 m/s²", "> 7 m/s²"];

/// The bands window `w` counts in: all, its speed band, its lateral-acceleration band.
pub fn bands_of(w: &Window, tau_s: f64) -> [usize; 3] {
    [0, speed_band(w.speed()), lateral_band(w.lateral_accel(tau_s))]
}
