//! Open-loop evaluation of any [`ForwardModel`] on the validation windows of a data set: each window's 60
//! executed controls are rolled out from its history (3 s, recurrent for a learned model) and the predicted
//! states compared with the true ones at 0.5, 1, 2 and 3 s, by speed band (speed over ground at t_a)
//! and by lateral-acceleration band (the largest |v ω| over the first second: how near the tires' limit).
//!
//! Beside the error's size, its sign: at each horizon the prediction's offset from the true state in the true car's
//! frame, along its heading (+ ahead: the model expects more speed than the car had) and across, towards the outside
//! of the turn (+ wide: the model expects the car to turn less than it did, e.g. less grip). A model that is
//! cautious at the friction limit shows as a negative along or a positive outward median there.
//!
//! This is what `scripts/train` ends with (`fkd-evaluate`): the shipped FKD against the kinematic bicycle and
//! constant velocity, through the same trait the optimizer uses, so what is measured is what runs.

use fkd_common::{Control, State};
use serde::Serialize;

use crate::bands::{bands_of, horizon_errors, percentile, HorizonError, BANDS, EVAL_HORIZONS_S};
use crate::dataset::{Dataset, HORIZON};
use crate::model::{ForwardModel, ModelError, HISTORY};
use fkd_common::geometry::wrap_angle;

/// The errors of one model in one band.
#[derive(Debug, Clone, Serialize)]
pub struct ModelBand {
    pub model: String,
    pub horizons: Vec<HorizonError>,
    /// The signed errors at the same horizons.
    pub bias: Vec<HorizonBias>,
}

/// Signed errors of one model at one horizon, in the true car's frame at that time (medians over the windows).
#[derive(Debug, Clone, Serialize)]
pub struct HorizonBias {
    pub horizon_s: f64,
    /// Along the true heading [m]: + = the prediction is ahead of the car (the model is optimistic about speed).
    pub along_median_m: f64,
    /// Across, towards the outside of the turn the car made since t_a [m]: + = the prediction runs wide of the
    /// car (the model expects a wider turn than the car drove); over the [`HorizonBias::turning_windows`] only.
    pub outward_median_m: f64,
    /// Windows whose heading changed by more than [`TURNING_RAD`] from t_a to this horizon.
    pub turning_windows: usize,
}

/// A window turned (for [`HorizonBias::outward_median_m`]) when its true heading changed by more than this from
/// t_a to the horizon [rad].
pub const TURNING_RAD: f64 = 0.1;

/// The prediction `p`'s offset from the truth `q` in `q`'s frame: (along its heading, towards the outside of the
/// turn from heading `theta_a` to `q.theta`, or None when the car turned by at most [`TURNING_RAD`]).
pub fn signed_offset(p: &State, q: &State, theta_a: f64) -> (f64, Option<f64>) {
    let (dx, dy) = (p.x - q.x, p.y - q.y);
    let (c, s) = (q.theta.cos(), q.theta.sin());
    let (along, left) = (dx * c + dy * s, -dx * s + dy * c);
    // theta is continuous in the data set. Turning left (turn > 0), the outside is to the right.
    let turn = q.theta - theta_a;
    (along, (turn.abs() > TURNING_RAD).then(|| -left * turn.signum()))
}

/// The per-band accumulators of one model: position and heading errors, along and outward offsets, per horizon.
#[derive(Clone)]
struct Errors {
    pos: Vec<Vec<f64>>,
    head: Vec<Vec<f64>>,
    along: Vec<Vec<f64>>,
    outward: Vec<Vec<f64>>,
}

impl Errors {
    fn new() -> Self {
        let v = vec![vec![]; EVAL_HORIZONS_S.len()];
        Errors { pos: v.clone(), head: v.clone(), along: v.clone(), outward: v }
    }

    fn bias(&self) -> Vec<HorizonBias> {
        EVAL_HORIZONS_S
            .iter()
            .enumerate()
            .map(|(h, &horizon_s)| HorizonBias {
                horizon_s,
                along_median_m: percentile(&mut self.along[h].clone(), 0.5),
                outward_median_m: percentile(&mut self.outward[h].clone(), 0.5),
                turning_windows: self.outward[h].len(),
            })
            .collect()
    }
}

/// One band (of speed or of lateral acceleration): how many windows, and every model's errors.
#[derive(Debug, Clone, Serialize)]
pub struct Band {
    pub band: String,
    pub windows: usize,
    pub models: Vec<ModelBand>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Evaluation {
    pub horizons_s: Vec<f64>,
    pub validation_trajectories: usize,
    pub validation_windows: usize,
    pub bands: Vec<Band>,
}

/// Rolls every model out on every validation window of `ds`, `batch` windows per call.
pub fn evaluate(ds: &Dataset, models: &mut [&mut dyn ForwardModel], batch: usize) -> Result<Evaluation, ModelError> {
    let tau = ds.config.tau_s;
    let steps: Vec<usize> =
        EVAL_HORIZONS_S.iter().map(|t| ((t / tau).round() as usize).clamp(1, HORIZON) - 1).collect();
    let nw = ds.val_windows.len();
    let batch = batch.max(1);
    // errors[model][band]
    let mut errors: Vec<Vec<Errors>> = models.iter().map(|_| vec![Errors::new(); BANDS.len()]).collect();
    let mut counts = [0usize; BANDS.len()];
    let mut histories: Vec<[State; HISTORY]> = Vec::with_capacity(batch);
    let mut pasts: Vec<[Control; HISTORY]> = Vec::with_capacity(batch);
    let mut controls: Vec<Control> = Vec::with_capacity(batch * HORIZON);
    let mut truth: Vec<State> = Vec::with_capacity(batch * HORIZON);
    let mut theta_a: Vec<f64> = Vec::with_capacity(batch);
    let mut bands: Vec<[usize; 3]> = Vec::with_capacity(batch);
    let mut out = vec![State::default(); batch * HORIZON];
    let mut start = 0;
    while start < nw {
        let end = (start + batch).min(nw);
        histories.clear();
        pasts.clear();
        controls.clear();
        truth.clear();
        theta_a.clear();
        bands.clear();
        for i in start..end {
            let w = ds.val_window(i);
            histories.push(w.history);
            pasts.push(w.past);
            controls.extend_from_slice(&w.controls);
            truth.extend_from_slice(&w.future);
            theta_a.push(w.history[HISTORY - 1].theta);
            let b = bands_of(&w, tau);
            bands.push(b);
            for g in b {
                counts[g] += 1;
            }
        }
        let out = &mut out[..controls.len()];
        for (m, model) in models.iter_mut().enumerate() {
            model.rollout(&histories, &pasts, &controls, HORIZON, out)?;
            for (k, &b) in bands.iter().enumerate() {
                for (h, &i) in steps.iter().enumerate() {
                    let (p, q) = (&out[k * HORIZON + i], &truth[k * HORIZON + i]);
                    let (along, outward) = signed_offset(p, q, theta_a[k]);
                    for g in b {
                        let e = &mut errors[m][g];
                        e.pos[h].push((p.x - q.x).hypot(p.y - q.y));
                        e.head[h].push(wrap_angle(p.theta - q.theta).abs());
                        e.along[h].push(along);
                        if let Some(o) = outward {
                            e.outward[h].push(o);
                        }
                    }
                }
            }
        }
        start = end;
    }
    Ok(Evaluation {
        horizons_s: EVAL_HORIZONS_S.to_vec(),
        validation_trajectories: ds.val.len(),
        validation_windows: nw,
        bands: (0..BANDS.len())
            .map(|g| Band {
                band: BANDS[g].into(),
                windows: counts[g],
                models: models
                    .iter()
                    .enumerate()
                    .map(|(m, model)| ModelBand {
                        model: model.name().to_string(),
                        horizons: horizon_errors(&errors[m][g].pos, &errors[m][g].head),
                        bias: errors[m][g].bias(),
                    })
                    .collect(),
            })
            .collect(),
    })
}

/// The head of a Markdown table: the leading columns, then one `H s: cell` column per horizon, right-aligned.
fn table_head(columns: &str, aligns: &str, horizons_s: &[f64], cell: &str) -> String {
    let mut s = format!("| {columns} |");
    for h in horizons_s {
        s += &format!(" {h} s: {cell} |");
    }
    s += &format!("\n|{aligns}|");
    for _ in horizons_s {
        s += "---:|";
    }
    s + "\n"
}

impl Evaluation {
    /// A Markdown table: one row per band and model, median position error (and median heading error) per
    /// horizon.
    pub fn markdown(&self) -> String {
        let mut s = table_head("band | windows | model", "---|---:|---", &self.horizons_s, "pos m (heading rad)");
        for b in &self.bands {
            for m in &b.models {
                s += &format!("| {} | {} | {} |", b.band, b.windows, m.model);
                for h in &m.horizons {
                    s += &format!(" {:.3} ({:.3}) |", h.pos_median_m, h.heading_median_rad);
                }
                s += "\n";
            }
        }
        s += &format!(
            "\nSigned errors (median m), in the true car's frame: along its heading (+ ahead: the model expects more \
             speed) / towards the outside of the turn (+ wide: a wider turn than the car drove; windows that turned \
             more than {TURNING_RAD} rad, their count in brackets).\n\n"
        );
        s += &table_head("band | model", "---|---", &self.horizons_s, "along / outward");
        for b in self.bands.iter().filter(|b| b.windows > 0) {
            for m in &b.models {
                s += &format!("| {} | {} |", b.band, m.model);
                for h in &m.bias {
                    s += &format!(" {:+.3} / {:+.3} ({}) |", h.along_median_m, h.outward_median_m, h.turning_windows);
                }
                s += "\n";
            }
        }
        s
    }

    /// The ratio of `other`'s median position error to `model`'s at `horizon_s` in `band` (how many times
    /// better `model` is), if both are there.
    pub fn ratio(&self, band: &str, horizon_s: f64, model: &str, other: &str) -> Option<f64> {
        let b = self.bands.iter().find(|b| b.band == band)?;
        let h = self.horizons_s.iter().position(|&x| (x - horizon_s).abs() < 1e-9)?;
        let get = |name: &str| b.models.iter().find(|m| m.model == name).map(|m| m.horizons[h].pos_median_m);
        Some(get(other)? / get(model)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{DatasetConfig, Trajectory};
    use crate::model::{ConstantVelocity, KinematicBicycle};

    /// Six trajectories driven by the kinematic bicycle on smooth controls (speeds 1..3.5 m/s, weaving turns).
    fn bicycle_data(tau: f64) -> Dataset {
        let mut bicycle = KinematicBicycle::new(tau, 0.324, 0.499);
        let mut trajectories = Vec::new();
        for t in 0..6 {
            let n = 400;
            let controls: Vec<Control> = (0..n)
                .map(|k| Control { v: 1.0 + t as f64 * 0.5, omega: (k as f64 * 0.05 + t as f64).sin() * 0.8 })
                .collect();
            let mut states = vec![State { vx: controls[0].v, ..Default::default() }];
            let mut out = vec![State::default(); n - 1];
            let h = [states[0]; HISTORY];
            bicycle.rollout(&[h], &[[Control::default(); HISTORY]], &controls[..n - 1], n - 1, &mut out).unwrap();
            states.extend(out);
            trajectories.push(Trajectory { source: format!("t{t}"), t0_ns: 0, states, controls });
        }
        Dataset::from_trajectories(
            trajectories,
            vec![],
            DatasetConfig { segment_s: 10.0, val_fraction: 0.5, stride: 5, ..Default::default() },
        )
        .unwrap()
    }

    /// The kinematic bicycle driven with its commands scaled: a model that is wrong in a known direction.
    struct Scaled {
        inner: KinematicBicycle,
        v: f64,
        omega: f64,
        name: &'static str,
        buf: Vec<Control>,
    }

    impl ForwardModel for Scaled {
        fn name(&self) -> &str {
            self.name
        }
        fn tau_s(&self) -> f64 {
            self.inner.tau_s()
        }
        fn rollout(
            &mut self,
            histories: &[[State; HISTORY]],
            past: &[[Control; HISTORY]],
            controls: &[Control],
            n: usize,
            out: &mut [State],
        ) -> Result<(), ModelError> {
            self.buf.clear();
            self.buf.extend(controls.iter().map(|c| Control { v: c.v * self.v, omega: c.omega * self.omega }));
            self.inner.rollout(histories, past, &self.buf, n, out)
        }
    }

    /// A model that drives faster than the car is ahead of it (along > 0) and on its line; one that turns less
    /// runs wide of the turns (outward > 0) at the car's speed; the truth has neither.
    #[test]
    fn signed_errors_show_which_way_a_model_is_wrong() {
        let tau = 0.05;
        let ds = bicycle_data(tau);
        let model =
            |v, omega, name| Scaled { inner: KinematicBicycle::new(tau, 0.324, 0.499), v, omega, name, buf: vec![] };
        let (mut fast, mut wide, mut truth) =
            (model(1.1, 1.1, "fast"), model(1.0, 0.8, "wide"), model(1.0, 1.0, "truth"));
        let e = evaluate(&ds, &mut [&mut fast, &mut wide, &mut truth], 64).unwrap();
        let at_1s = |m: usize| &e.bands[0].models[m].bias[1];
        assert!(at_1s(0).along_median_m > 0.05, "{:?}", at_1s(0));
        assert!(at_1s(0).outward_median_m.abs() < 0.2 * at_1s(0).along_median_m, "{:?}", at_1s(0));
        assert!(at_1s(1).outward_median_m > 0.02, "{:?}", at_1s(1));
        assert!(at_1s(1).along_median_m < 0.5 * at_1s(1).outward_median_m, "{:?}", at_1s(1));
        assert!(at_1s(1).turning_windows > 0 && at_1s(1).turning_windows < e.bands[0].windows);
        assert!(at_1s(2).along_median_m.abs() < 1e-9 && at_1s(2).outward_median_m.abs() < 1e-9, "{:?}", at_1s(2));
        assert!(e.markdown().contains("| all | wide |"));
    }

    /// Turning left, the outside is to the right; turning right, to the left; straight, no outward offset.
    #[test]
    fn outward_is_the_outside_of_the_turn() {
        let q = State { x: 1.0, y: 1.0, theta: std::f64::consts::FRAC_PI_2, ..Default::default() };
        // Heading north: +x is to the car's right.
        let right = State { x: 1.1, ..q };
        assert!((signed_offset(&right, &q, 0.0).1.unwrap() - 0.1).abs() < 1e-12, "left turn: right is outside");
        assert!((signed_offset(&right, &q, 3.0).1.unwrap() + 0.1).abs() < 1e-12, "right turn: right is inside");
        assert!(signed_offset(&right, &q, q.theta - 0.05).1.is_none(), "no turn");
        let ahead = State { y: 1.2, ..q };
        assert!((signed_offset(&ahead, &q, 0.0).0 - 0.2).abs() < 1e-12);
    }

    /// Driving that is exactly the kinematic bicycle: the bicycle's error is zero, constant velocity's is not.
    #[test]
    fn a_model_that_is_the_truth_scores_zero_and_the_others_do_not() {
        let tau = 0.05;
        let ds = bicycle_data(tau);
        let mut bicycle = KinematicBicycle::new(tau, 0.324, 0.499);
        let mut cv = ConstantVelocity { tau_s: tau };
        let e = evaluate(&ds, &mut [&mut bicycle, &mut cv], 7).unwrap();
        assert_eq!(e.bands[0].windows, ds.val_windows.len());
        let speed_or_reversing = e.bands[1..4].iter().chain(&e.bands[7..]).map(|b| b.windows).sum::<usize>();
        assert_eq!(speed_or_reversing, ds.val_windows.len(), "speed bands and reversing");
        assert_eq!(e.bands[4..7].iter().map(|b| b.windows).sum::<usize>(), ds.val_windows.len(), "lateral bands");
        let all = &e.bands[0];
        for h in &all.models[0].horizons {
            assert!(h.pos_median_m < 1e-9 && h.heading_median_rad < 1e-9, "{h:?}");
        }
        let cv3 = &all.models[1].horizons[3];
        assert!(cv3.pos_median_m > 0.1, "{cv3:?}");
        assert!(e.ratio("all", 3.0, "kinematic bicycle", "constant velocity").unwrap() > 1e6);
        assert!(e.markdown().contains("| all |"));
    }
}
