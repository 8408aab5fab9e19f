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
