//! The trained network as plain numbers: what training produces, what the ONNX exporter writes, and a
//! reference forward pass (f32, the same arithmetic ONNX Runtime's Gemm does up to summation order).

use serde::{Deserialize, Serialize};

use crate::features::{FkdLayout, Prior, CONTROLS, FKD_OUT};

/// One fully connected layer: `y = W x + b` with `W` row-major `[out][in]` (candle's `Linear::weight()`
/// layout, ONNX `Gemm` with `transB = 1`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dense {
    pub inputs: usize,
    pub outputs: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

/// An MLP with ReLU between layers (none after the last), and the normalization of its inputs and outputs:
/// `net((x - in_mean) / in_std) * out_std + out_mean`, plus the FKD's `prior` of `x` where it has one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlpWeights {
    pub layers: Vec<Dense>,
    pub in_mean: Vec<f32>,
    pub in_std: Vec<f32>,
    pub out_mean: Vec<f32>,
    pub out_std: Vec<f32>,
    /// What is added to the output (FKD only; absent in older files: none).
    #[serde(default)]
    pub prior: Prior,
}

impl MlpWeights {
    pub fn inputs(&self) -> usize {
        self.layers.first().map(|l| l.inputs).unwrap_or(0)
    }
    pub fn outputs(&self) -> usize {
        self.layers.last().map(|l| l.outputs).unwrap_or(0)
    }

    /// Checks that every size agrees; names the first that does not.
    pub fn validate(&self) -> Result<(), String> {
        if self.layers.is_empty() {
            return Err("no layers".into());
        }
        for (i, l) in self.layers.iter().enumerate() {
            if l.weight.len() != l.inputs * l.outputs || l.bias.len() != l.outputs {
                return Err(format!(
                    "layer {i}: weight {} (expected {}), bias {} (expected {})",
                    l.weight.len(),
                    l.inputs * l.outputs,
                    l.bias.len(),
                    l.outputs
                ));
            }
            if i > 0 && self.layers[i - 1].outputs != l.inputs {
                return Err(format!(
                    "layer {i} takes {} inputs, layer {} gives {}",
                    l.inputs,
                    i - 1,
                    self.layers[i - 1].outputs
                ));
            }
        }
        let (ni, no) = (self.inputs(), self.outputs());
        for (name, v, n) in [
            ("in_mean", &self.in_mean, ni),
            ("in_std", &self.in_std, ni),
            ("out_mean", &self.out_mean, no),
            ("out_std", &self.out_std, no),
        ] {
            if v.len() != n {
                return Err(format!("{name} has {} values, expected {n}", v.len()));
            }
        }
        if self.prior != Prior::None && (FkdLayout::from_inputs(ni).is_none() || no != FKD_OUT) {
            return Err(format!(
                "a {:?} prior needs an FKD ({} or {} inputs, {FKD_OUT} outputs), not {ni} -> {no}",
                self.prior,
                FkdLayout::V1.inputs(),
                FkdLayout::V2.inputs()
            ));
        }
        if self.in_std.iter().chain(&self.out_std).any(|s| !(*s > 0.0 && s.is_finite())) {
            return Err("a standard deviation is not a finite positive number".into());
        }
        Ok(())
    }

    /// The weight-space interpolation `(1 - alpha) * self + alpha * other` of two networks that share their
    /// sizes, normalization and prior, e.g. a model and its fine-tuned version (`fkd-export --blend`: a
    /// fine-tuned network keeps its initial model's normalization, so its weights mean the same there).
    /// `alpha` 0 gives `self`, 1 `other`. The error names what differs.
    pub fn blend(&self, other: &MlpWeights, alpha: f32) -> Result<MlpWeights, String> {
        if !(0.0..=1.0).contains(&alpha) {
            return Err(format!("alpha {alpha}: expected a number from 0 to 1"));
        }
        let sizes = |w: &MlpWeights| w.layers.iter().map(|l| (l.inputs, l.outputs)).collect::<Vec<_>>();
        if sizes(self) != sizes(other) {
            return Err(format!(
                "the networks differ in size: layers (inputs, outputs) {:?} and {:?}",
                sizes(self),
                sizes(other)
            ));
        }
        if self.prior != other.prior {
            return Err(format!("the priors differ: {:?} and {:?}", self.prior, other.prior));
        }
        for (name, a, b) in [
            ("in_mean", &self.in_mean, &other.in_mean),
            ("in_std", &self.in_std, &other.in_std),
            ("out_mean", &self.out_mean, &other.out_mean),
            ("out_std", &self.out_std, &other.out_std),
        ] {
            if a != b {
                return Err(format!(
                    "the normalizations differ ({name}): the weights of one mean something else in the other (a model \
                     fine-tuned from the other keeps its normalization; two models trained apart do not)"
                ));
            }
        }
        let mix = |a: &[f32], b: &[f32]| -> Vec<f32> {
            a.iter().zip(b).map(|(x, y)| ((1.0 - alpha as f64) * *x as f64 + alpha as f64 * *y as f64) as f32).collect()
        };
        let layers = self
            .layers
            .iter()
            .zip(&other.layers)
            .map(|(a, b)| Dense {
                inputs: a.inputs,
                outputs: a.outputs,
                weight: mix(&a.weight, &b.weight),
                bias: mix(&a.bias, &b.bias),
            })
            .collect();
        Ok(MlpWeights { layers, ..self.clone() })
    }

    /// Reference forward pass of one row.
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut h: Vec<f32> =
            x.iter().zip(self.in_mean.iter().zip(&self.in_std)).map(|(v, (m, s))| (v - m) / s).collect();
        for (i, l) in self.layers.iter().enumerate() {
            let mut y = l.bias.clone();
            for (o, yo) in y.iter_mut().enumerate() {
                let row = &l.weight[o * l.inputs..(o + 1) * l.inputs];
                *yo += row.iter().zip(&h).map(|(w, v)| w * v).sum::<f32>();
            }
            if i + 1 < self.layers.len() {
                y.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            h = y;
        }
        let mut y: Vec<f32> =
            h.iter().zip(self.out_mean.iter().zip(&self.out_std)).map(|(v, (m, s))| v * s + m).collect();
        self.prior.add(&x[CONTROLS], &mut y);
        y
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::onnx_export::random_mlp;

    #[test]
    fn a_blend_lies_between_the_two_and_refuses_networks_that_do_not_match() {
        let a = random_mlp(&[80, 16, 16, 60], 1);
        let mut b = random_mlp(&[80, 16, 16, 60], 2);
        (b.in_mean, b.in_std, b.out_mean, b.out_std) =
            (a.in_mean.clone(), a.in_std.clone(), a.out_mean.clone(), a.out_std.clone());
        assert_eq!(a.blend(&b, 0.0).unwrap(), a);
        assert_eq!(a.blend(&b, 1.0).unwrap(), b);
        let h = a.blend(&b, 0.25).unwrap();
        for (l, (la, lb)) in h.layers.iter().zip(a.layers.iter().zip(&b.layers)) {
            for (x, (p, q)) in l.weight.iter().zip(la.weight.iter().zip(&lb.weight)) {
                assert!((x - (0.75 * p + 0.25 * q)).abs() < 1e-6);
            }
            assert_eq!(l.bias[0], (0.75 * la.bias[0] as f64 + 0.25 * lb.bias[0] as f64) as f32);
        }
        assert_eq!(h.in_std, a.in_std);
        // Two models trained apart: their normalizations differ, the blend is refused.
        let c = random_mlp(&[80, 16, 16, 60], 3);
        assert!(a.blend(&c, 0.5).unwrap_err().contains("normalizations differ (in_mean)"));
        let d = random_mlp(&[80, 8, 60], 1);
        assert!(a.blend(&d, 0.5).unwrap_err().contains("differ in size"));
        let mut e = b.clone();
        e.prior = Prior::Unicycle;
        assert!(a.blend(&e, 0.5).unwrap_err().contains("priors differ"));
        assert!(a.blend(&b, 1.5).unwrap_err().contains("alpha 1.5"));
    }
}
