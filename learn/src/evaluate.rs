//! Open-loop evaluation of any [`ForwardModel`] on the validation windows of a data set: each window's 60
//! executed controls are rolled out from its history (3 s, recurrent for a learned model) and the predicted
//! states compared with the true ones at 0.5, 1, 2 and 3 s, by speed band (speed over ground at t_a)
//! and by lateral-acceleration band (the largest |v ω| over the first second: how near the tires' limit).
//!
//! This is what `scripts/train` ends with (`fkd-evaluate`): the shipped FKD against the kinematic bicycle and
//! constant velocity, through the same trait the optimizer uses, so what is measured is what runs.

use fkd_common::{Control, State};
use serde::Serialize;

use crate::bands::{bands_of, horizon_errors, HorizonError, BANDS, EVAL_HORIZONS_S};
use crate::dataset::{Dataset, HORIZON};
use crate::model::{ForwardModel, ModelError, HISTORY};
use fkd_common::geometry::wrap_angle;

/// The errors of one model in one band.
#[derive(Debug, Clone, Serialize)]
pub struct ModelBand {
    pub model: String,
    pub horizons: Vec<HorizonError>,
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
    // errors[model][band] = (position per horizon, heading per horizon)
    type Acc = Vec<(Vec<Vec<f64>>, Vec<Vec<f64>>)>;
    let mut errors: Vec<Acc> =
        models.iter().map(|_| (0..BANDS.len()).map(|_| (vec![vec![]; 4], vec![vec![]; 4])).collect()).collect();
    let mut counts = [0usize; BANDS.len()];
    let mut histories: Vec<[State; HISTORY]> = Vec::with_capacity(batch);
    let mut pasts: Vec<[Control; HISTORY]> = Vec::with_capacity(batch);
    let mut controls: Vec<Control> = Vec::with_capacity(batch * HORIZON);
    let mut truth: Vec<State> = Vec::with_capacity(batch * HORIZON);
    let mut bands: Vec<[usize; 3]> = Vec::with_capacity(batch);
    let mut out = vec![State::default(); batch * HORIZON];
    let mut start = 0;
    while start < nw {
        let end = (start + batch).min(nw);
        histories.clear();
        pasts.clear();
        controls.clear();
        truth.clear();
        bands.clear();
        for i in start..end {
            let w = ds.val_window(i);
            histories.push(w.history);
            pasts.push(w.past);
            controls.extend_from_slice(&w.controls);
            truth.extend_from_slice(&w.future);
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
                    for g in b {
                        errors[m][g].0[h].push((p.x - q.x).hypot(p.y - q.y));
                        errors[m][g].1[h].push(wrap_angle(p.theta - q.theta).abs());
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
                        horizons: horizon_errors(&errors[m][g].0, &errors[m][g].1),
                    })
                    .collect(),
            })
            .collect(),
    })
}

impl Evaluation {
    /// A Markdown table: one row per band and model, median position error (and median heading error) per
    /// horizon.
    pub fn markdown(&self) -> String {
        let mut s = String::from("| band | windows | model |");
        for h in &self.horizons_s {
            s += &format!(" {h} s: pos m (heading rad) |");
        }
        s += "\n|---|---:|---|";
        for _ in &self.horizons_s {
            s += "---:|";
        }
        s += "\n";
        for b in &self.bands {
            for m in &b.models {
                s += &format!("| {} | {} | {} |", b.band, b.windows, m.model);
                for h in &m.horizons {
                    s += &format!(" {:.3} ({:.3}) |", h.pos_median_m, h.heading_median_rad);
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

    /// Driving that is exactly the kinematic bicycle: the bicycle's error is zero, constant velocity's is not.
    #[test]
    fn a_model_that_is_the_truth_scores_zero_and_the_others_do_not() {
        let tau = 0.05;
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
        let ds = Dataset::from_trajectories(
            trajectories,
            vec![],
            DatasetConfig { segment_s: 10.0, val_fraction: 0.5, stride: 5, ..Default::default() },
        )
        .unwrap();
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
