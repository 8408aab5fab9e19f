//! FKD and IKD training with candle on the CPU.
//!
//! **FKD, recurrent over t_pred = 3 s.** A window ([`crate::dataset::Window`]) is unrolled in 6 model calls.
//! Call 1 takes the true history, in the frame of its newest state (exactly [`features::fkd_input`]), and
//! the first 10 controls. Every later call takes as its history the previous call's 10 *predicted* states,
//! re-expressed in the frame of the newest of them ([`reframe`], the tensor version of what
//! [`features::fkd_input`] does to a history, so gradients flow through it) and the next 10 controls. With
//! layout v2 ([`TrainConfig::fkd_layout`]) call 1 also takes the window's past controls, and every later
//! call the 10 controls of the call before it (what the executor sent over its predicted states).
//!
//! **The loss frame.** Each call predicts in its own frame; its prediction is carried back to the window's
//! frame (the frame of the true newest history state, the frame of call 1) by composing the poses of the
//! calls before it ([`to_outer`]). The loss is the mean over every predicted state of all 6 calls and every
//! state component of `((predicted - true) / s_d)^2`, both in the window's frame, where `s_d` is the scale of
//! state component `d` (x, y, theta, vx, vy, omega): the root mean square of the output normalization's
//! standard deviations of that component over the 10 steps of one call. So the loss of call 1 is the usual
//! normalized-output MSE, and later calls' errors weigh in the same units (no per-horizon rescaling that
//! would discount the long-horizon position error the model is meant to get right).
//!
//! **Normalization** (mean and standard deviation of every input and output column; 1 where a column is
//! constant, e.g. the newest history state's pose, which is zero in its own frame) is computed from the
//! training windows' first calls and stored in [`MlpWeights`]; the network sees normalized inputs and
//! produces normalized outputs.
//!
//! **IKD** baseline: the same architecture, data, batches and number of iterations; input
//! [`features::ikd_input`]`(history, desired = the true next 10 states)`, output the 10 executed controls;
//! one call per window, loss the normalized-output MSE.
//!
//! Adam (candle's AdamW with weight decay 0), seeded initialization and batch order: the same seed and data
//! give the same weights.

use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Linear, Optimizer, ParamsAdamW};
use fkd_common::geometry::wrap_angle;
use fkd_common::{Control, State};
use rand::{Rng, SeedableRng};
use serde::Serialize;

pub use crate::bands::*;
use crate::dataset::{Dataset, DatasetConfig, DatasetCounts, Window, CHUNKS, HORIZON};
use crate::features::{self, FkdLayout, Prior, FKD_IN, FKD_IN_V2, FKD_OUT, IKD_IN, IKD_OUT};
use crate::mlp::{Dense, MlpWeights};
use crate::model::{ForwardModel, KinematicBicycle, CHUNK, CONTROL_DIM, HISTORY, STATE_DIM};
use crate::native;

pub type Result<T> = std::result::Result<T, TrainError>;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("invalid training configuration: {0}")]
    Config(String),
    #[error(
        "training diverged: the {model} loss became {loss} in epoch {epoch}, also after {restarts} restarts of the \
         epoch at half the learning rate each (try a lower --lr)"
    )]
    Diverged { model: &'static str, loss: f32, epoch: usize, restarts: usize },
    /// [`TrainConfig::stop`] was raised (another training beside this one failed).
    #[error("stopped: a training beside this one failed")]
    Stopped,
}

/// The implementation of the training step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// [`crate::native`]: forward, backward and Adam written out over preallocated buffers, the batch split
    /// over threads (2.5x candle's throughput on 2 cores).
    Native,
    /// candle's autograd on one thread: the reference the native step is tested against.
    Candle,
}

/// Hyper-parameters.
#[derive(Debug, Clone, Serialize)]
pub struct TrainConfig {
    /// Width of every hidden layer.
    pub hidden: usize,
    /// Number of hidden layers.
    pub layers: usize,
    pub epochs: usize,
    /// Adam's learning rate at the start ...
    pub lr: f64,
    /// ... decayed along a cosine to this at the last iteration (`lr_final = lr`: constant).
    pub lr_final: f64,
    pub batch: usize,
    pub seed: u64,
    /// The FKD's input layout: v1 (the paper's: past states, next controls) or v2 (also the past controls).
    pub fkd_layout: FkdLayout,
    /// What the FKD adds to its network's output ([`Prior`]): the network then learns the residual.
    pub prior: Prior,
    /// Gradients with a larger global L2 norm are scaled down to it before each Adam step (0: never). The
    /// FKD's training is a recurrence over 6 calls, an RNN: one batch whose rollout runs away can otherwise
    /// blow its gradient up and Adam's moments with it, and the training never recovers (seen at epoch 10 of
    /// a 40-epoch run: loss 0.5 -> 5e9).
    pub max_grad_norm: f64,
    /// Which implementation takes the training steps (the same loss, gradients and Adam).
    pub backend: Backend,
    /// Threads of a native step (None: `FKD_TRAIN_THREADS`, else the available cores); the weights do not
    /// depend on it beyond float summation order.
    pub threads: Option<usize>,
    /// Also train the IKD baseline on the same batches (false: the FKD only, e.g. for the models of on-policy
    /// rounds, which only drive; the FKD's weights do not depend on it).
    pub ikd: bool,
    /// IKDs trained from as many initializations (seeds `seed + 1`, `seed + 2`, ...) on the same batches; the
    /// one with the lowest validation loss is kept (1: one IKD, the paper's). The paper's IKD is a fragile
    /// baseline in closed loop from one initialization to the next (docs/training.md "The IKD baseline").
    pub ikd_candidates: usize,
    /// The model the FKD started from ([`train_from`]; None: a fresh initialization), for the summary.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init: Option<String>,
    /// An FKD started from a trained one is fine-tuned for this many epochs, from this learning rate
    /// (decayed to `lr_final`); the IKD is still trained afresh with `epochs` and `lr`.
    pub init_epochs: usize,
    pub init_lr: f64,
    /// Print a progress line on stderr.
    #[serde(skip)]
    pub progress: bool,
    /// Trainings side by side share this flag: one that fails raises it (the caller does), and the others end
    /// at their next batch with [`TrainError::Stopped`] instead of running on to no use.
    #[serde(skip)]
    pub stop: Option<Arc<AtomicBool>>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            hidden: 256,
            layers: 6,
            epochs: 10,
            lr: 1e-3,
            lr_final: 1e-5,
            batch: 256,
            seed: 0,
            fkd_layout: FkdLayout::V1,
            prior: Prior::None,
            max_grad_norm: 10.0,
            backend: Backend::Native,
            threads: None,
            ikd: true,
            ikd_candidates: 1,
            init: None,
            init_epochs: 20,
            init_lr: 3e-4,
            progress: false,
            stop: None,
        }
    }
}

impl TrainConfig {
    pub fn validate(&self) -> Result<()> {
        if self.hidden == 0 || self.layers == 0 || self.epochs == 0 || self.batch == 0 {
            return Err(TrainError::Config(format!(
                "hidden {}, layers {}, epochs {} and batch {} must all be at least 1",
                self.hidden, self.layers, self.epochs, self.batch
            )));
        }
        if self.init_epochs == 0 || !(self.init_lr.is_finite() && self.init_lr > 0.0) {
            return Err(TrainError::Config(format!(
                "fine-tuning {} epochs from learning rate {}: expected at least 1 epoch and a positive rate",
                self.init_epochs, self.init_lr
            )));
        }
        if self.ikd_candidates == 0 {
            return Err(TrainError::Config("ikd_candidates 0: expected at least 1".into()));
        }
        if !(self.max_grad_norm.is_finite() && self.max_grad_norm >= 0.0) {
            return Err(TrainError::Config(format!(
                "max_grad_norm {}: expected a number >= 0 (0: no clipping)",
                self.max_grad_norm
            )));
        }
        if !(self.lr.is_finite() && self.lr > 0.0 && self.lr_final.is_finite() && self.lr_final > 0.0) {
            return Err(TrainError::Config(format!(
                "learning rate {} (final {}): expected positive numbers",
                self.lr, self.lr_final
            )));
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------------------
// The frame in tensors.

/// Column `d` of a `[B, n, 6]` state tensor, as `[B, n, 1]`.
fn col(t: &Tensor, d: usize) -> Result<Tensor> {
    Ok(t.narrow(2, d, 1)?)
}

/// `states [B, n, 6]` in the frame of each row's newest state `states[:, n-1]`: the tensor version of the
/// history part of [`features::fkd_input`] (positions rotated and translated, heading relative, body
/// twist unchanged).
pub fn reframe(states: &Tensor) -> Result<Tensor> {
    let n = states.dim(1)?;
    let origin = states.narrow(1, n - 1, 1)?;
    let (ox, oy, oth) = (col(&origin, 0)?, col(&origin, 1)?, col(&origin, 2)?);
    let (c, s) = (oth.cos()?, oth.sin()?);
    let dx = col(states, 0)?.broadcast_sub(&ox)?;
    let dy = col(states, 1)?.broadcast_sub(&oy)?;
    let lx = (dx.broadcast_mul(&c)? + dy.broadcast_mul(&s)?)?;
    let ly = (dy.broadcast_mul(&c)? - dx.broadcast_mul(&s)?)?;
    let th = col(states, 2)?.broadcast_sub(&oth)?;
    Ok(Tensor::cat(&[&lx, &ly, &th, &states.narrow(2, 3, 3)?], 2)?)
}

/// `local [B, n, 6]`, expressed in the frame of `pose [B, 1, 6]` (its x, y, theta), back in the frame `pose`
/// is expressed in: the tensor version of [`crate::frame::to_world`].
pub fn to_outer(pose: &Tensor, local: &Tensor) -> Result<Tensor> {
    let (px, py, pth) = (col(pose, 0)?, col(pose, 1)?, col(pose, 2)?);
    let (c, s) = (pth.cos()?, pth.sin()?);
    let (lx, ly) = (col(local, 0)?, col(local, 1)?);
    let x = (lx.broadcast_mul(&c)? - ly.broadcast_mul(&s)?)?.broadcast_add(&px)?;
    let y = (lx.broadcast_mul(&s)? + ly.broadcast_mul(&c)?)?.broadcast_add(&py)?;
    let th = col(local, 2)?.broadcast_add(&pth)?;
    Ok(Tensor::cat(&[&x, &y, &th, &local.narrow(2, 3, 3)?], 2)?)
}

// ---------------------------------------------------------------------------------------------------------
// The network.

/// Per-column normalization, and the FKD's prior: the fixed part of a model around its trainable network.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalization {
    pub in_mean: Vec<f32>,
    pub in_std: Vec<f32>,
    pub out_mean: Vec<f32>,
    pub out_std: Vec<f32>,
    pub prior: Prior,
}

impl Normalization {
    /// The normalization stored in exported weights.
    pub fn of(w: &MlpWeights) -> Self {
        Self {
            in_mean: w.in_mean.clone(),
            in_std: w.in_std.clone(),
            out_mean: w.out_mean.clone(),
            out_std: w.out_std.clone(),
            prior: w.prior,
        }
    }
}

/// Mean and standard deviation of every column of row-major `rows` (`cols` wide); 1 for a constant column.
pub fn column_stats(rows: &[f32], cols: usize) -> (Vec<f32>, Vec<f32>) {
    let n = (rows.len() / cols).max(1) as f64;
    let mut sum = vec![0f64; cols];
    for r in rows.chunks_exact(cols) {
        for (s, v) in sum.iter_mut().zip(r) {
            *s += *v as f64;
        }
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
    let mut var = vec![0f64; cols];
    for r in rows.chunks_exact(cols) {
        for ((q, v), m) in var.iter_mut().zip(r).zip(&mean) {
            *q += (*v as f64 - m).powi(2);
        }
    }
    let std = var.iter().map(|q| (q / n).sqrt()).map(|s| if s > 1e-6 { s as f32 } else { 1.0 }).collect();
    (mean.iter().map(|m| *m as f32).collect(), std)
}

/// An MLP in candle: `net((x - in_mean) / in_std) * out_std + out_mean`, ReLU between layers.
pub struct Mlp {
    linears: Vec<Linear>,
    in_mean: Tensor,
    in_std: Tensor,
    out_mean: Tensor,
    out_std: Tensor,
    prior: Prior,
}

fn row(v: &[f32], dev: &Device) -> Result<Tensor> {
    Ok(Tensor::from_slice(v, (1, v.len()), dev)?)
}

impl Mlp {
    fn new(linears: Vec<Linear>, norm: &Normalization, dev: &Device) -> Result<Self> {
        Ok(Self {
            linears,
            in_mean: row(&norm.in_mean, dev)?,
            in_std: row(&norm.in_std, dev)?,
            out_mean: row(&norm.out_mean, dev)?,
            out_std: row(&norm.out_std, dev)?,
            prior: norm.prior,
        })
    }

    /// The network on exported weights (no gradients).
    pub fn from_weights(w: &MlpWeights, dev: &Device) -> Result<Self> {
        w.validate().map_err(TrainError::Config)?;
        let linears = w
            .layers
            .iter()
            .map(|l| {
                Ok(Linear::new(
                    Tensor::from_slice(&l.weight, (l.outputs, l.inputs), dev)?,
                    Some(Tensor::from_slice(&l.bias, l.outputs, dev)?),
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let norm = Normalization::of(w);
        Self::new(linears, &norm, dev)
    }

    /// Normalized input → normalized output. The bias is added as `ones [B, 1] x bias [1, out]`: the same
    /// numbers as a broadcast add, but its gradient is a matrix product instead of candle's much slower
    /// reduction over the batch.
    pub fn forward_normalized(&self, xn: &Tensor) -> Result<Tensor> {
        let mut h = xn.clone();
        let ones = Tensor::ones((xn.dim(0)?, 1), DType::F32, xn.device())?;
        for (i, l) in self.linears.iter().enumerate() {
            let b = l.bias().expect("every layer has a bias").unsqueeze(0)?;
            h = (h.matmul(&l.weight().t()?)? + ones.matmul(&b)?)?;
            if i + 1 < self.linears.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    pub fn normalize_input(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.broadcast_sub(&self.in_mean)?.broadcast_div(&self.in_std)?)
    }

    pub fn denormalize_output(&self, yn: &Tensor) -> Result<Tensor> {
        Ok(yn.broadcast_mul(&self.out_std)?.broadcast_add(&self.out_mean)?)
    }

    /// Raw SI input `[B, in]` → raw SI output `[B, out]` (what the exported model computes). The prior is a
    /// function of the input's commanded controls only, so it enters as a constant (no gradient through it:
    /// none is needed, the controls are data).
    pub fn predict(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.denormalize_output(&self.forward_normalized(&self.normalize_input(x)?)?)?;
        if self.prior == Prior::None {
            return Ok(y);
        }
        let (b, w) = x.dims2()?;
        let xs = x.detach().flatten_all()?.to_vec1::<f32>()?;
        let mut p = vec![0f32; b * FKD_OUT];
        for (xr, pr) in xs.chunks_exact(w).zip(p.chunks_exact_mut(FKD_OUT)) {
            self.prior.add(&xr[features::CONTROLS], pr);
        }
        Ok((y + Tensor::from_vec(p, (b, FKD_OUT), x.device())?)?)
    }

    /// Floats of an input row.
    pub fn inputs(&self) -> usize {
        self.in_mean.dims()[1]
    }
}

/// The trainable parameters of an MLP and its normalization.
pub struct Trainable {
    /// `(weight [out, in], bias [out])` per layer.
    params: Vec<(Var, Var)>,
    norm: Normalization,
    dev: Device,
}

impl Trainable {
    /// `inputs → hidden × layers → outputs`, initialized from `seed`: He-uniform weights for the ReLU layers,
    /// zero biases, and a zero last layer, so the untrained network predicts the mean output (a random one
    /// fed back into itself over 6 calls grows without bound).
    pub fn new(
        inputs: usize,
        outputs: usize,
        hidden: usize,
        layers: usize,
        norm: Normalization,
        seed: u64,
    ) -> Result<Self> {
        let dev = Device::Cpu;
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut sizes = vec![inputs];
        sizes.extend(std::iter::repeat_n(hidden, layers));
        sizes.push(outputs);
        let mut params = Vec::new();
        for (i, w) in sizes.windows(2).enumerate() {
            let (n_in, n_out) = (w[0], w[1]);
            let last = i + 2 == sizes.len();
            let bound = (6.0 / n_in as f32).sqrt();
            let weight: Vec<f32> =
                (0..n_in * n_out).map(|_| if last { 0.0 } else { rng.random_range(-bound..bound) }).collect();
            let wt = Var::from_tensor(&Tensor::from_vec(weight, (n_out, n_in), &dev)?)?;
            let bt = Var::from_tensor(&Tensor::zeros(n_out, DType::F32, &dev)?)?;
            params.push((wt, bt));
        }
        Ok(Self { params, norm, dev })
    }

    /// Trainable parameters starting from exported weights.
    pub fn from_weights(w: &MlpWeights) -> Result<Self> {
        w.validate().map_err(TrainError::Config)?;
        let dev = Device::Cpu;
        let params = w
            .layers
            .iter()
            .map(|l| {
                Ok((
                    Var::from_tensor(&Tensor::from_slice(&l.weight, (l.outputs, l.inputs), &dev)?)?,
                    Var::from_tensor(&Tensor::from_slice(&l.bias, l.outputs, &dev)?)?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let norm = Normalization::of(w);
        Ok(Self { params, norm, dev })
    }

    pub fn vars(&self) -> Vec<Var> {
        self.params.iter().flat_map(|(w, b)| [w.clone(), b.clone()]).collect()
    }

    /// The network on the variables (gradients flow to them).
    pub fn mlp(&self) -> Result<Mlp> {
        let l = self.params.iter().map(|(w, b)| Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone())));
        Mlp::new(l.collect(), &self.norm, &self.dev)
    }

    /// The network on a snapshot of the variables (no gradients).
    pub fn mlp_detached(&self) -> Result<Mlp> {
        let l = self.params.iter().map(|(w, b)| Linear::new(w.as_tensor().detach(), Some(b.as_tensor().detach())));
        Mlp::new(l.collect(), &self.norm, &self.dev)
    }

    /// The weights as plain numbers.
    pub fn export(&self) -> Result<MlpWeights> {
        let layers = self
            .params
            .iter()
            .map(|(w, b)| {
                let (outputs, inputs) = w.as_tensor().dims2()?;
                Ok(Dense {
                    inputs,
                    outputs,
                    weight: w.as_tensor().flatten_all()?.to_vec1::<f32>()?,
                    bias: b.as_tensor().to_vec1::<f32>()?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(MlpWeights {
            layers,
            in_mean: self.norm.in_mean.clone(),
            in_std: self.norm.in_std.clone(),
            out_mean: self.norm.out_mean.clone(),
            out_std: self.norm.out_std.clone(),
            prior: self.norm.prior,
        })
    }
}

// ---------------------------------------------------------------------------------------------------------
// Batches.

/// A batch of windows as flat f32 rows.
#[derive(Debug, Clone, Default)]
pub struct Rows {
    pub n: usize,
    /// `[n, 60]`: the true history in the window's frame (the first 60 columns of `fkd_input`).
    pub hist: Vec<f32>,
    /// `[n, 120]`: the 60 controls `(v, omega)`.
    pub controls: Vec<f32>,
    /// `[n, 20]`: the 10 past controls (FKD layout v2).
    pub past: Vec<f32>,
    /// `[n, 360]`: the 60 true future states in the window's frame.
    pub future: Vec<f32>,
    /// `[n, 120]`: `ikd_input(history, the first 10 future states)`.
    pub ikd_in: Vec<f32>,
    /// `[n, 20]`: the first 10 controls (the IKD target).
    pub ikd_out: Vec<f32>,
}

impl Rows {
    pub fn push(&mut self, w: &Window) {
        let mut fkd = [0f32; FKD_IN_V2];
        let origin = features::fkd_input(&w.history, &w.past, &w.controls[..CHUNK], &mut fkd);
        self.hist.extend_from_slice(&fkd[..HISTORY * STATE_DIM]);
        self.past.extend_from_slice(&fkd[FKD_IN..]);
        for c in &w.controls {
            self.controls.extend_from_slice(&[c.v as f32, c.omega as f32]);
        }
        let mut chunk = [0f32; FKD_OUT];
        for c in 0..CHUNKS {
            features::fkd_target(&origin, &w.future[c * CHUNK..(c + 1) * CHUNK], &mut chunk);
            self.future.extend_from_slice(&chunk);
        }
        let mut ikd = [0f32; IKD_IN];
        features::ikd_input(&w.history, &w.future[..CHUNK], &mut ikd);
        self.ikd_in.extend_from_slice(&ikd);
        self.ikd_out.extend_from_slice(&self.controls[self.controls.len() - HORIZON * CONTROL_DIM..][..IKD_OUT]);
        self.n += 1;
    }

    /// Empty, keeping the buffers.
    pub fn clear(&mut self) {
        self.n = 0;
        for v in
            [&mut self.hist, &mut self.controls, &mut self.past, &mut self.future, &mut self.ikd_in, &mut self.ikd_out]
        {
            v.clear();
        }
    }

    pub fn from_windows<'a>(ws: impl IntoIterator<Item = &'a Window>) -> Self {
        let mut r = Self::default();
        ws.into_iter().for_each(|w| r.push(w));
        r
    }

    fn tensor(v: &[f32], n: usize, dev: &Device) -> Result<Tensor> {
        Ok(Tensor::from_slice(v, (n, v.len() / n.max(1)), dev)?)
    }
}

/// The first call's FKD inputs `[n, 80]` (v1) or `[n, 100]` (v2) of a batch: history, the first 10
/// controls, (v2:) the past controls.
fn fkd_first_inputs(r: &Rows, layout: FkdLayout) -> Vec<f32> {
    let mut out = Vec::with_capacity(r.n * layout.inputs());
    for i in 0..r.n {
        out.extend_from_slice(&r.hist[i * 60..(i + 1) * 60]);
        out.extend_from_slice(&r.controls[i * 120..i * 120 + 20]);
        if layout.past_controls() {
            out.extend_from_slice(&r.past[i * 20..(i + 1) * 20]);
        }
    }
    out
}

/// The first call's FKD targets `[n, 60]` (chunk 1 of the future, which is in the first call's frame).
fn fkd_first_targets(r: &Rows) -> Vec<f32> {
    let mut out = Vec::with_capacity(r.n * FKD_OUT);
    for i in 0..r.n {
        out.extend_from_slice(&r.future[i * 360..i * 360 + 60]);
    }
    out
}

/// The recurrent open-loop rollout over 6 calls: `hist [B, 60]` (window frame), `past [B, 20]` (used when
/// the network takes layout v2's 100 inputs), `controls [B, 120]` → the 60 predicted states `[B, 360]` in the
/// window's frame.
pub fn rollout(mlp: &Mlp, hist: &Tensor, past: &Tensor, controls: &Tensor) -> Result<Tensor> {
    let b = hist.dim(0)?;
    let with_past = mlp.inputs() == FKD_IN_V2;
    let mut h = hist.clone();
    let mut p = past.clone();
    let mut pose: Option<Tensor> = None; // the frame of the current call, in the window's frame
    let mut outs = Vec::with_capacity(CHUNKS);
    for c in 0..CHUNKS {
        let u = controls.narrow(1, c * CHUNK * CONTROL_DIM, CHUNK * CONTROL_DIM)?;
        let x = if with_past { Tensor::cat(&[&h, &u, &p], 1)? } else { Tensor::cat(&[&h, &u], 1)? };
        p = u;
        let y = mlp.predict(&x)?.reshape((b, CHUNK, STATE_DIM))?;
        let y_win = match &pose {
            None => y.clone(),
            Some(p) => to_outer(p, &y)?,
        };
        h = reframe(&y)?.reshape((b, HISTORY * STATE_DIM))?;
        pose = Some(y_win.narrow(1, CHUNK - 1, 1)?);
        outs.push(y_win.reshape((b, CHUNK * STATE_DIM))?);
    }
    Ok(Tensor::cat(&outs, 1)?)
}

/// The loss scale of every state component (module docs), tiled to the 360 columns of a rollout.
fn fkd_loss_scale(norm: &Normalization) -> Vec<f32> {
    let s: Vec<f32> = (0..STATE_DIM)
        .map(|d| ((0..CHUNK).map(|i| norm.out_std[i * STATE_DIM + d].powi(2)).sum::<f32>() / CHUNK as f32).sqrt())
        .collect();
    (0..HORIZON * STATE_DIM).map(|j| s[j % STATE_DIM]).collect()
}

fn scaled_mse(pred: &Tensor, target: &Tensor, inv_scale: &Tensor) -> Result<Tensor> {
    Ok((pred - target)?.broadcast_mul(inv_scale)?.sqr()?.mean_all()?)
}

// ---------------------------------------------------------------------------------------------------------
// Training.

#[derive(Debug, Clone, Serialize)]
pub struct EpochLoss {
    pub epoch: usize,
    pub train_loss: f32,
    pub val_loss: f32,
    pub seconds: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct ModelSummary {
    pub inputs: usize,
    pub outputs: usize,
    pub loss: String,
    pub iterations: usize,
    pub epochs: Vec<EpochLoss>,
    pub final_train_loss: f32,
    pub final_val_loss: f32,
    /// Wall time of training (validation passes included) [s].
    pub seconds: f64,
    /// Training windows per second of optimization (forward + backward + Adam; validation excluded).
    pub samples_per_s: f64,
    /// Median and largest global gradient norm before clipping, and the share of steps clipped.
    pub grad_norm_median: f64,
    pub grad_norm_max: f64,
    pub clipped_fraction: f64,
    /// Every epoch whose loss became non-finite: training went back to the epoch's start (weights and optimizer
    /// state) and went on at half the learning rate (`lr_scale`: the factor on the schedule from then on).
    pub lr_backoffs: Vec<LrBackoff>,
}

/// One restart of an epoch after a non-finite loss ([`ModelSummary::lr_backoffs`]).
#[derive(Debug, Clone, Serialize)]
pub struct LrBackoff {
    pub epoch: usize,
    /// The learning rate's factor from then on (0.5 after the first, 0.25 after the second, ...).
    pub lr_scale: f64,
}

/// Restarts of an epoch at half the learning rate before training gives up as diverged.
pub const MAX_LR_BACKOFFS: usize = 3;

#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    pub data: DatasetCounts,
    pub dataset_config: DatasetConfig,
    pub train_config: TrainConfig,
    pub threads: usize,
    pub fkd: ModelSummary,
    /// None when the IKD was not trained (`TrainConfig::ikd` false).
    pub ikd: Option<ModelSummary>,
    /// IKD on the validation windows: RMS error of the predicted controls (v [m/s], omega [rad/s]).
    pub ikd_val_rmse_v: Option<f64>,
    pub ikd_val_rmse_omega: Option<f64>,
    /// The final validation loss of every IKD candidate ([`TrainConfig::ikd_candidates`]), in seed order; the
    /// kept one is the lowest (empty without the IKD).
    pub ikd_candidates_val_loss: Vec<f64>,
    /// FKD (recurrent, open loop over 3 s) and the bicycle `KinematicBicycle::new(tau, 0.324, 0.499)` on the
    /// validation windows, at 0.5 / 1 / 2 / 3 s.
    pub validation: Vec<BandErrors>,
    pub seconds: f64,
}

/// What training produces.
pub struct Trained {
    pub fkd: MlpWeights,
    /// None when the IKD was not trained (`TrainConfig::ikd` false).
    pub ikd: Option<MlpWeights>,
    pub summary: TrainSummary,
}

/// The batch order of an epoch (the same for the FKD and the IKD).
fn epoch_order(seed: u64, epoch: usize, n: usize) -> Vec<usize> {
    use rand::seq::SliceRandom;
    let mut o: Vec<usize> = (0..n).collect();
    o.shuffle(&mut rand::rngs::StdRng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ epoch as u64));
    o
}

struct Progress {
    on: bool,
    name: &'static str,
    last: Instant,
}

impl Progress {
    /// `epoch` and `done` are `(this, of)` pairs.
    fn update(
        &mut self,
        (epoch, epochs): (usize, usize),
        (done, total): (usize, usize),
        loss: f64,
        rate: f64,
        eta_s: f64,
    ) {
        if !self.on || (self.last.elapsed().as_secs_f64() < 0.25 && done < total) {
            return;
        }
        self.last = Instant::now();
        let width = 30;
        let filled = done * width / total.max(1);
        let bar: String = (0..width).map(|i| if i < filled { '#' } else { '.' }).collect();
        eprint!(
            "\r{} epoch {epoch}/{epochs} [{bar}] {:3}% loss {loss:.5} {rate:.0} samples/s eta {}   ",
            self.name,
            done * 100 / total.max(1),
            fmt_s(eta_s)
        );
        let _ = std::io::stderr().flush();
    }
    fn line(&self, s: &str) {
        if self.on {
            eprintln!("\r{s}{:20}", "");
        }
    }
}

fn fmt_s(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}

/// Which model a training loop trains (the native step's enum: one for both backends).
use crate::native::Task as Kind;

#[derive(Clone)]
struct Loss {
    kind: Kind,
    /// FKD: 1 / the loss scale per rollout column; IKD: 1 / out_std.
    inv_scale: Tensor,
}

impl Loss {
    fn batch(&self, mlp: &Mlp, r: &Rows, dev: &Device) -> Result<Tensor> {
        match self.kind {
            Kind::Fkd => {
                let pred = rows_rollout(mlp, r, dev)?;
                scaled_mse(&pred, &Rows::tensor(&r.future, r.n, dev)?, &self.inv_scale)
            }
            Kind::Ikd => {
                let pred = mlp.predict(&Rows::tensor(&r.ikd_in, r.n, dev)?)?;
                scaled_mse(&pred, &Rows::tensor(&r.ikd_out, r.n, dev)?, &self.inv_scale)
            }
        }
    }
}

/// [`rollout`] of a batch's rows.
fn rows_rollout(mlp: &Mlp, r: &Rows, dev: &Device) -> Result<Tensor> {
    rollout(
        mlp,
        &Rows::tensor(&r.hist, r.n, dev)?,
        &Rows::tensor(&r.past, r.n, dev)?,
        &Rows::tensor(&r.controls, r.n, dev)?,
    )
}

/// The validation windows, materialized once.
struct ValSet {
    batches: Vec<Rows>,
}

impl ValSet {
    fn new(ds: &Dataset, batch: usize) -> Self {
        let idx: Vec<usize> = (0..ds.val_windows.len()).collect();
        Self {
            batches: idx
                .chunks(batch.max(1))
                .map(|c| Rows::from_windows(c.iter().map(|&i| ds.val_window(i)).collect::<Vec<_>>().iter()))
                .collect(),
        }
    }

    fn loss(&self, loss: &Loss, mlp: &Mlp, dev: &Device) -> Result<f32> {
        let (mut sum, mut n) = (0f64, 0usize);
        for r in &self.batches {
            sum += loss.batch(mlp, r, dev)?.to_scalar::<f32>()? as f64 * r.n as f64;
            n += r.n;
        }
        Ok((sum / n.max(1) as f64) as f32)
    }
}

/// One optimizer step and the validation loss of a model in training: candle's graph or the hand-written
/// step of [`crate::native`].
trait Learner {
    /// Loss of the batch, then one Adam step at `lr` on its gradient clipped to `max_grad_norm`; returns the
    /// loss and the gradient's norm before clipping.
    fn step(&mut self, rows: &Rows, lr: f64, max_grad_norm: f64) -> Result<(f32, f64)>;
    fn val_loss(&mut self, val: &ValSet) -> Result<f32>;
    /// Keeps a copy of the weights and the optimizer's state for [`Learner::restore`].
    fn save(&mut self) -> Result<()>;
    /// Back to the weights of the last [`Learner::save`] (and its optimizer state where the backend can).
    fn restore(&mut self) -> Result<()>;
}

struct CandleLearner {
    net: Trainable,
    loss: Loss,
    vars: Vec<Var>,
    opt: AdamW,
    saved: Vec<Tensor>,
}

impl CandleLearner {
    fn new(net: Trainable, loss: Loss, lr: f64) -> Result<Self> {
        let vars = net.vars();
        let opt = AdamW::new(vars.clone(), ParamsAdamW { lr, weight_decay: 0.0, ..Default::default() })?;
        Ok(Self { net, loss, vars, opt, saved: Vec::new() })
    }
}

impl Learner for CandleLearner {
    fn step(&mut self, rows: &Rows, lr: f64, max_grad_norm: f64) -> Result<(f32, f64)> {
        let l = self.loss.batch(&self.net.mlp()?, rows, &self.net.dev)?;
        self.opt.set_learning_rate(lr);
        let mut grads = l.backward()?;
        let gn = clip_gradients(&mut grads, &self.vars, max_grad_norm)?;
        self.opt.step(&grads)?;
        Ok((l.to_scalar::<f32>()?, gn))
    }
    fn val_loss(&mut self, val: &ValSet) -> Result<f32> {
        val.loss(&self.loss, &self.net.mlp_detached()?, &self.net.dev)
    }
    fn save(&mut self) -> Result<()> {
        self.saved = self.vars.iter().map(|v| v.as_tensor().copy()).collect::<candle_core::Result<_>>()?;
        Ok(())
    }
    /// The weights come back; candle's AdamW does not expose its moments, so they start afresh.
    fn restore(&mut self) -> Result<()> {
        for (v, t) in self.vars.iter().zip(&self.saved) {
            v.set(t)?;
        }
        let lr = self.opt.learning_rate();
        self.opt = AdamW::new(self.vars.clone(), ParamsAdamW { lr, weight_decay: 0.0, ..Default::default() })?;
        Ok(())
    }
}

/// The hand-written training step ([`crate::native`]): the parameters, Adam's moments and one scratch per
/// thread, allocated once.
struct NativeLearner {
    params: native::Params,
    norm: Normalization,
    inv_scale: Vec<f32>,
    task: Kind,
    adam: native::Adam,
    scratch: Vec<native::Scratch>,
    saved: Option<(native::Params, native::Adam)>,
}

impl NativeLearner {
    fn new(init: &MlpWeights, task: Kind, batch: usize, threads: usize) -> Self {
        let params = native::Params::of(init);
        let norm = Normalization::of(init);
        let threads = threads.clamp(1, batch.max(1));
        let rows = batch.div_ceil(threads);
        Self {
            adam: native::Adam::new(&params),
            scratch: (0..threads).map(|_| native::Scratch::new(&params.sizes, rows)).collect(),
            inv_scale: inv_loss_scale(&norm, task),
            norm,
            task,
            params,
            saved: None,
        }
    }
    fn weights(&self) -> MlpWeights {
        self.params.to_weights(&self.norm)
    }
}

impl Learner for NativeLearner {
    fn step(&mut self, rows: &Rows, lr: f64, max_grad_norm: f64) -> Result<(f32, f64)> {
        let net = native::Net { params: &self.params, norm: &self.norm, inv_scale: &self.inv_scale, task: self.task };
        let loss = native::batch_loss(&net, rows, &mut self.scratch, true);
        let g = &mut self.scratch[0].grads;
        let gn = native::clip(g, max_grad_norm);
        self.adam.step(&mut self.params, g, lr);
        Ok((loss as f32, gn))
    }
    fn val_loss(&mut self, val: &ValSet) -> Result<f32> {
        let (mut sum, mut n) = (0f64, 0usize);
        for r in &val.batches {
            let net =
                native::Net { params: &self.params, norm: &self.norm, inv_scale: &self.inv_scale, task: self.task };
            sum += native::batch_loss(&net, r, &mut self.scratch, false) * r.n as f64;
            n += r.n;
        }
        Ok((sum / n.max(1) as f64) as f32)
    }
    fn save(&mut self) -> Result<()> {
        self.saved = Some((self.params.clone(), self.adam.clone()));
        Ok(())
    }
    fn restore(&mut self) -> Result<()> {
        if let Some((p, a)) = &self.saved {
            self.params.clone_from(p);
            self.adam.clone_from(a);
        }
        Ok(())
    }
}

/// 1 / the loss scale per output column (both backends): the FKD's per rollout column ([`fkd_loss_scale`]),
/// the IKD's the output standard deviations.
fn inv_loss_scale(norm: &Normalization, kind: Kind) -> Vec<f32> {
    let s = match kind {
        Kind::Fkd => fkd_loss_scale(norm),
        Kind::Ikd => norm.out_std.clone(),
    };
    s.iter().map(|v| 1.0 / v).collect()
}

/// One backend's training step on a network, for benchmarks (`benches/train_step.rs`): the FKD when the
/// network has 60 outputs, else the IKD.
pub struct Stepper(Box<dyn Learner>);

impl Stepper {
    pub fn new(backend: Backend, init: &MlpWeights, batch: usize, threads: usize) -> Result<Self> {
        let kind = if init.outputs() == FKD_OUT { Kind::Fkd } else { Kind::Ikd };
        Ok(Self(match backend {
            Backend::Native => Box::new(NativeLearner::new(init, kind, batch, threads)),
            Backend::Candle => {
                let loss =
                    Loss { kind, inv_scale: row(&inv_loss_scale(&Normalization::of(init), kind), &Device::Cpu)? };
                Box::new(CandleLearner::new(Trainable::from_weights(init)?, loss, 1e-3)?)
            }
        }))
    }

    /// Loss, gradient, clipping to 10 and one Adam step on `rows`; returns the loss.
    pub fn step(&mut self, rows: &Rows) -> Result<f32> {
        Ok(self.0.step(rows, 1e-4, 10.0)?.0)
    }
}

fn train_one(
    kind: Kind,
    ds: &Dataset,
    val: &ValSet,
    learner: &mut dyn Learner,
    cfg: &TrainConfig,
) -> Result<ModelSummary> {
    let name = match kind {
        Kind::Fkd => "fkd",
        Kind::Ikd => "ikd",
    };
    let mut grad_norms: Vec<f64> = Vec::new();
    let n = ds.train_windows.len();
    let mut progress = Progress { on: cfg.progress, name, last: Instant::now() };
    let t_start = Instant::now();
    let mut opt_s = 0.0;
    let mut iterations = 0;
    let mut samples = 0usize;
    let mut epochs = Vec::new();
    let total = cfg.epochs * n.div_ceil(cfg.batch);
    let mut rows = Rows::default();
    // A non-finite loss (a step too long for this data: the recurrent rollout blew up) sends training back to
    // the epoch's start at half the learning rate, at most MAX_LR_BACKOFFS times.
    let (mut lr_scale, mut lr_backoffs) = (1.0, Vec::new());
    let mut epoch = 0;
    while epoch < cfg.epochs {
        let t_epoch = Instant::now();
        let order = epoch_order(cfg.seed, epoch, n);
        let (mut sum, mut seen) = (0f64, 0usize);
        learner.save()?;
        let (iterations_0, norms_0) = (iterations, grad_norms.len());
        let mut diverged = None;
        for idx in order.chunks(cfg.batch) {
            if cfg.stop.as_ref().is_some_and(|f| f.load(Ordering::Relaxed)) {
                return Err(TrainError::Stopped);
            }
            let t0 = Instant::now();
            rows.clear();
            idx.iter().for_each(|&i| rows.push(&ds.train_window(i)));
            let (lv, gn) = learner.step(&rows, lr_scale * cosine_lr(cfg, iterations, total), cfg.max_grad_norm)?;
            grad_norms.push(gn);
            if !lv.is_finite() {
                diverged = Some(lv);
                break;
            }
            opt_s += t0.elapsed().as_secs_f64();
            iterations += 1;
            samples += idx.len();
            sum += lv as f64 * idx.len() as f64;
            seen += idx.len();
            let rate = samples as f64 / opt_s.max(1e-9);
            let eta = ((cfg.epochs - epoch) * n - seen) as f64 / rate;
            progress.update((epoch + 1, cfg.epochs), (seen, n), sum / seen as f64, rate, eta);
        }
        if let Some(loss) = diverged {
            if lr_backoffs.len() == MAX_LR_BACKOFFS {
                return Err(TrainError::Diverged { model: name, loss, epoch: epoch + 1, restarts: MAX_LR_BACKOFFS });
            }
            learner.restore()?;
            (iterations, lr_scale) = (iterations_0, lr_scale * 0.5);
            grad_norms.truncate(norms_0);
            lr_backoffs.push(LrBackoff { epoch: epoch + 1, lr_scale });
            progress.line(&format!(
                "{name} epoch {}/{}: the loss became {loss}; back to the epoch's start at {lr_scale} x the learning \
                 rate",
                epoch + 1,
                cfg.epochs
            ));
            continue;
        }
        let train_loss = (sum / seen.max(1) as f64) as f32;
        let val_loss = learner.val_loss(val)?;
        let e = EpochLoss { epoch: epoch + 1, train_loss, val_loss, seconds: t_epoch.elapsed().as_secs_f64() };
        progress.line(&format!(
            "{name} epoch {}/{}: train loss {:.5}, validation loss {:.5} ({:.1} s)",
            e.epoch, cfg.epochs, e.train_loss, e.val_loss, e.seconds
        ));
        epochs.push(e);
        epoch += 1;
    }
    let last = epochs.last().expect("at least one epoch");
    let (inputs, outputs, loss_name) = match kind {
        Kind::Fkd => (
            cfg.fkd_layout.inputs(),
            FKD_OUT,
            "recurrent over 6 calls (3 s): mean over the 60 predicted states of ((pred - true) / s_d)^2 in the \
             frame of the true newest history state; s_d per state component from the output normalization",
        ),
        Kind::Ikd => (IKD_IN, IKD_OUT, "one call: mean of ((pred - true) / out_std)^2 over the 20 control values"),
    };
    Ok(ModelSummary {
        inputs,
        outputs,
        loss: loss_name.into(),
        iterations,
        final_train_loss: last.train_loss,
        final_val_loss: last.val_loss,
        epochs,
        seconds: t_start.elapsed().as_secs_f64(),
        samples_per_s: samples as f64 / opt_s.max(1e-9),
        grad_norm_median: percentile(&mut grad_norms.clone(), 0.5),
        grad_norm_max: grad_norms.iter().copied().fold(0.0, f64::max),
        clipped_fraction: if cfg.max_grad_norm > 0.0 {
            grad_norms.iter().filter(|&&g| g > cfg.max_grad_norm).count() as f64 / grad_norms.len().max(1) as f64
        } else {
            0.0
        },
        lr_backoffs,
    })
}

/// Scales the gradients of `vars` down to a global L2 norm of `max` when it is larger (`max` 0: never);
/// returns the norm before.
fn clip_gradients(grads: &mut candle_core::backprop::GradStore, vars: &[Var], max: f64) -> Result<f64> {
    let mut sq = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
    }
    let norm = sq.sqrt();
    if max > 0.0 && norm > max {
        let k = max / norm;
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * k)?);
            }
        }
    }
    Ok(norm)
}

/// The learning rate of iteration `i` of `total`: a cosine from `lr` to `lr_final`.
fn cosine_lr(cfg: &TrainConfig, i: usize, total: usize) -> f64 {
    let p = i as f64 / (total.max(2) - 1) as f64;
    cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1.0 + (std::f64::consts::PI * p.min(1.0)).cos())
}

/// Normalization of the FKD (first calls, of `layout`, its outputs those of the residual over `prior`) and
/// the IKD from the training windows.
pub fn normalizations(ds: &Dataset, layout: FkdLayout, prior: Prior) -> (Normalization, Normalization) {
    let mut rows = Rows::default();
    for i in 0..ds.train_windows.len() {
        rows.push(&ds.train_window(i));
    }
    let inputs = fkd_first_inputs(&rows, layout);
    let mut targets = fkd_first_targets(&rows);
    let mut p = vec![0f32; FKD_OUT];
    for (x, t) in inputs.chunks_exact(layout.inputs()).zip(targets.chunks_exact_mut(FKD_OUT)) {
        p.fill(0.0);
        prior.add(&x[features::CONTROLS], &mut p);
        t.iter_mut().zip(&p).for_each(|(v, q)| *v -= q);
    }
    let (fi_m, fi_s) = column_stats(&inputs, layout.inputs());
    let (fo_m, fo_s) = column_stats(&targets, FKD_OUT);
    let (ii_m, ii_s) = column_stats(&rows.ikd_in, IKD_IN);
    let (io_m, io_s) = column_stats(&rows.ikd_out, IKD_OUT);
    (
        Normalization { in_mean: fi_m, in_std: fi_s, out_mean: fo_m, out_std: fo_s, prior },
        Normalization { in_mean: ii_m, in_std: ii_s, out_mean: io_m, out_std: io_s, prior: Prior::None },
    )
}

/// Trains the FKD and the IKD on `ds` and evaluates them on its validation windows.
pub fn train(ds: &Dataset, cfg: &TrainConfig) -> Result<Trained> {
    train_from(ds, cfg, None)
}

/// [`train`], the FKD starting from `fkd_init` (a trained model's weights, e.g. another car's: fine-tuning)
/// instead of a fresh initialization when given. Its normalization is kept (its weights are relative to it),
/// and its size, input layout and prior must be `cfg`'s; the error names what differs.
pub fn train_from(ds: &Dataset, cfg: &TrainConfig, fkd_init: Option<&MlpWeights>) -> Result<Trained> {
    cfg.validate()?;
    if let Some(w) = fkd_init {
        w.validate().map_err(|e| TrainError::Config(format!("the initial FKD: {e}")))?;
        let hidden: Vec<usize> = w.layers[..w.layers.len() - 1].iter().map(|l| l.outputs).collect();
        let (ins, outs) = (cfg.fkd_layout.inputs(), FKD_OUT);
        if w.inputs() != ins || w.outputs() != outs || hidden != vec![cfg.hidden; cfg.layers] || w.prior != cfg.prior {
            return Err(TrainError::Config(format!(
                "the initial FKD is {} -> {hidden:?} -> {} with prior {:?}; this training is {ins} (layout {:?}) -> {} x \
                 {} -> {outs} with prior {:?}",
                w.inputs(),
                w.outputs(),
                w.prior,
                cfg.fkd_layout,
                cfg.hidden,
                cfg.layers,
                cfg.prior
            )));
        }
    }
    if ds.train_windows.is_empty() || ds.val_windows.is_empty() {
        return Err(TrainError::Config(format!(
            "{} training and {} validation windows: need at least one of each",
            ds.train_windows.len(),
            ds.val_windows.len()
        )));
    }
    let t_start = Instant::now();
    let (fkd_norm, ikd_norm) = normalizations(ds, cfg.fkd_layout, cfg.prior);
    let fkd_norm = fkd_init.map_or(fkd_norm, Normalization::of);
    let dev = Device::Cpu;
    let val = ValSet::new(ds, 1024);

    let fkd_loss = Loss { kind: Kind::Fkd, inv_scale: row(&inv_loss_scale(&fkd_norm, Kind::Fkd), &dev)? };
    let ikd_loss = Loss { kind: Kind::Ikd, inv_scale: row(&inv_loss_scale(&ikd_norm, Kind::Ikd), &dev)? };

    let threads = match cfg.backend {
        Backend::Native => cfg.threads.unwrap_or_else(native::threads),
        Backend::Candle => candle_core::utils::get_num_threads(),
    };
    let fkd_start = match fkd_init {
        Some(w) => Trainable::from_weights(w)?,
        None => Trainable::new(cfg.fkd_layout.inputs(), FKD_OUT, cfg.hidden, cfg.layers, fkd_norm, cfg.seed)?,
    };
    let ikd_init = |k: usize| {
        Trainable::new(IKD_IN, IKD_OUT, cfg.hidden, cfg.layers, ikd_norm.clone(), cfg.seed.wrapping_add(1 + k as u64))
    };
    let fkd_cfg = match fkd_init {
        Some(_) => TrainConfig { epochs: cfg.init_epochs, lr: cfg.init_lr, ..cfg.clone() },
        None => cfg.clone(),
    };
    let (fkd_net, fkd_summary) = train_net(fkd_start, fkd_loss, ds, &val, &fkd_cfg, threads)?;
    // The IKD candidates one after the other, the best kept.
    let mut ikd_trained: Option<(Trainable, ModelSummary)> = None;
    let mut ikd_candidates_val_loss = Vec::new();
    for k in 0..if cfg.ikd { cfg.ikd_candidates } else { 0 } {
        let (net, summary) = train_net(ikd_init(k)?, ikd_loss.clone(), ds, &val, cfg, threads)?;
        ikd_candidates_val_loss.push(summary.final_val_loss as f64);
        if ikd_trained.as_ref().map_or(true, |(_, best)| summary.final_val_loss < best.final_val_loss) {
            ikd_trained = Some((net, summary));
        }
    }

    let fkd = fkd_net.export()?;
    let validation = evaluate(ds, &fkd_net.mlp_detached()?, &val)?;
    let (ikd, ikd_summary, rmse) = match ikd_trained {
        Some((net, s)) => (Some(net.export()?), Some(s), Some(ikd_rmse(&net.mlp_detached()?, &val, &dev)?)),
        None => (None, None, None),
    };
    let summary = TrainSummary {
        data: ds.counts.clone(),
        dataset_config: ds.config.clone(),
        train_config: cfg.clone(),
        threads,
        fkd: fkd_summary,
        ikd: ikd_summary,
        ikd_val_rmse_v: rmse.map(|r| r.0),
        ikd_val_rmse_omega: rmse.map(|r| r.1),
        ikd_candidates_val_loss,
        validation,
        seconds: t_start.elapsed().as_secs_f64(),
    };
    Ok(Trained { fkd, ikd, summary })
}

/// Trains one network from `init` on `cfg.backend` (the FKD, or one IKD candidate: `loss.kind` says which):
/// the trained network and its summary.
fn train_net(
    init: Trainable,
    loss: Loss,
    ds: &Dataset,
    val: &ValSet,
    cfg: &TrainConfig,
    threads: usize,
) -> Result<(Trainable, ModelSummary)> {
    let kind = loss.kind;
    match cfg.backend {
        Backend::Candle => {
            let mut l = CandleLearner::new(init, loss, cfg.lr)?;
            let s = train_one(kind, ds, val, &mut l, cfg)?;
            Ok((l.net, s))
        }
        Backend::Native => {
            let mut l = NativeLearner::new(&init.export()?, kind, cfg.batch, threads);
            let s = train_one(kind, ds, val, &mut l, cfg)?;
            Ok((Trainable::from_weights(&l.weights())?, s))
        }
    }
}

fn ikd_rmse(mlp: &Mlp, val: &ValSet, dev: &Device) -> Result<(f64, f64)> {
    let (mut sv, mut sw, mut n) = (0f64, 0f64, 0usize);
    for r in &val.batches {
        let p = mlp.predict(&Rows::tensor(&r.ikd_in, r.n, dev)?)?.flatten_all()?.to_vec1::<f32>()?;
        for (j, (a, b)) in p.iter().zip(&r.ikd_out).enumerate() {
            let e = (*a as f64 - *b as f64).powi(2);
            if j % 2 == 0 {
                sv += e
            } else {
                sw += e
            }
        }
        n += r.n * CHUNK;
    }
    Ok(((sv / n.max(1) as f64).sqrt(), (sw / n.max(1) as f64).sqrt()))
}

// ---------------------------------------------------------------------------------------------------------
// Evaluation.

/// Per-window errors at the evaluation horizons: `(position [m], heading [rad])`, one entry per horizon.
pub type WindowErrors = ([f64; 4], [f64; 4]);

/// Errors of predicted states (window frame, 60 of them) against the truth (window frame).
fn errors(pred: &[f32], truth: &[f32], tau_s: f64) -> WindowErrors {
    let mut pos = [0.0; 4];
    let mut head = [0.0; 4];
    for (h, t) in EVAL_HORIZONS_S.iter().enumerate() {
        let i = ((t / tau_s).round() as usize).clamp(1, HORIZON) - 1;
        let (p, q) = (&pred[i * STATE_DIM..], &truth[i * STATE_DIM..]);
        pos[h] = ((p[0] - q[0]) as f64).hypot((p[1] - q[1]) as f64);
        head[h] = wrap_angle((p[2] - q[2]) as f64).abs();
    }
    (pos, head)
}

/// FKD (open-loop recurrent rollouts of `mlp`, e.g. [`Mlp::from_weights`]) and kinematic-bicycle errors on
/// every validation window of `ds`, by speed band and by lateral-acceleration band.
pub fn validation_errors(ds: &Dataset, mlp: &Mlp) -> Result<Vec<BandErrors>> {
    evaluate(ds, mlp, &ValSet::new(ds, 1024))
}

/// [`validation_errors`] on materialized validation windows.
fn evaluate(ds: &Dataset, mlp: &Mlp, val: &ValSet) -> Result<Vec<BandErrors>> {
    let tau = ds.config.tau_s;
    let dev = Device::Cpu;
    let mut bicycle = KinematicBicycle::new(tau, 0.324, 0.499);
    let empty = || (vec![Vec::new(); 4], vec![Vec::new(); 4]);
    let mut fkd_e: Vec<_> = (0..BANDS.len()).map(|_| empty()).collect();
    let mut bic_e: Vec<_> = (0..BANDS.len()).map(|_| empty()).collect();
    let mut w_i = 0;
    for r in &val.batches {
        let pred = rows_rollout(mlp, r, &dev)?.flatten_all()?.to_vec1::<f32>()?;
        for b in 0..r.n {
            let w = ds.val_window(w_i);
            w_i += 1;
            let truth = &r.future[b * 360..(b + 1) * 360];
            let fe = errors(&pred[b * 360..(b + 1) * 360], truth, tau);
            let be = bicycle_errors(&mut bicycle, &w, truth, tau);
            let bands = bands_of(&w, tau);
            for (acc, e) in [(&mut fkd_e, fe), (&mut bic_e, be)] {
                for g in bands {
                    for h in 0..4 {
                        acc[g].0[h].push(e.0[h]);
                        acc[g].1[h].push(e.1[h]);
                    }
                }
            }
        }
    }
    Ok((0..BANDS.len())
        .map(|g| BandErrors {
            band: BANDS[g].into(),
            windows: fkd_e[g].0[0].len(),
            fkd: horizon_errors(&fkd_e[g].0, &fkd_e[g].1),
            bicycle: horizon_errors(&bic_e[g].0, &bic_e[g].1),
        })
        .collect())
}

fn bicycle_errors(m: &mut KinematicBicycle, w: &Window, truth: &[f32], tau: f64) -> WindowErrors {
    let mut out = [State::default(); HORIZON];
    let controls: Vec<Control> = w.controls.to_vec();
    m.rollout(&[w.history], &[w.past], &controls, HORIZON, &mut out).expect("bicycle rollout shapes");
    let origin = w.history[HISTORY - 1];
    let mut pred = [0f32; HORIZON * STATE_DIM];
    for c in 0..CHUNKS {
        features::fkd_target(&origin, &out[c * CHUNK..(c + 1) * CHUNK], &mut pred[c * 60..(c + 1) * 60]);
    }
    errors(&pred, truth, tau)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Trajectory;
    use crate::frame::to_world;

    fn rand_state(rng: &mut impl Rng, scale: f64) -> State {
        State {
            x: rng.random_range(-scale..scale),
            y: rng.random_range(-scale..scale),
            theta: rng.random_range(-7.0..7.0),
            vx: rng.random_range(-1.0..4.0),
            vy: rng.random_range(-0.5..0.5),
            omega: rng.random_range(-2.0..2.0),
        }
    }

    fn tensor_of(states: &[[State; HISTORY]]) -> Tensor {
        let v: Vec<f32> = states.iter().flat_map(|h| h.iter().flat_map(|s| s.to_array().map(|x| x as f32))).collect();
        Tensor::from_vec(v, (states.len(), HISTORY, STATE_DIM), &Device::Cpu).unwrap()
    }

    #[test]
    fn reframing_in_candle_equals_fkd_input() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let hs: Vec<[State; HISTORY]> = (0..64).map(|_| std::array::from_fn(|_| rand_state(&mut rng, 20.0))).collect();
        let got = reframe(&tensor_of(&hs)).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let mut worst = 0f32;
        for (b, h) in hs.iter().enumerate() {
            let mut row = [0f32; FKD_IN];
            features::fkd_input(h, &[Control::default(); HISTORY], &[Control::default(); CHUNK], &mut row);
            for j in 0..HISTORY * STATE_DIM {
                worst = worst.max((row[j] - got[b * 60 + j]).abs());
            }
            assert_eq!(&got[b * 60 + 54..b * 60 + 57], &[0.0, 0.0, 0.0], "the newest state is the origin");
        }
        assert!(worst < 2e-5, "largest difference {worst}");
    }

    #[test]
    fn to_outer_in_candle_equals_to_world() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(2);
        let poses: Vec<State> = (0..32).map(|_| rand_state(&mut rng, 10.0)).collect();
        let locals: Vec<[State; HISTORY]> =
            (0..32).map(|_| std::array::from_fn(|_| rand_state(&mut rng, 3.0))).collect();
        let pv: Vec<f32> = poses.iter().flat_map(|s| s.to_array().map(|x| x as f32)).collect();
        let pt = Tensor::from_vec(pv, (32, 1, STATE_DIM), &Device::Cpu).unwrap();
        let got = to_outer(&pt, &tensor_of(&locals)).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (b, (p, l)) in poses.iter().zip(&locals).enumerate() {
            for (i, s) in l.iter().enumerate() {
                let want = to_world(p, s).to_array();
                for d in 0..STATE_DIM {
                    let g = got[(b * HISTORY + i) * STATE_DIM + d] as f64;
                    assert!((g - want[d]).abs() < 1e-5, "row {b} state {i} component {d}: {g} vs {}", want[d]);
                }
            }
        }
    }

    fn random_norm(rng: &mut impl Rng, n_in: usize, n_out: usize) -> Normalization {
        let mut v = |n: usize, lo: f32, hi: f32| (0..n).map(|_| rng.random_range(lo..hi)).collect::<Vec<f32>>();
        Normalization {
            in_mean: v(n_in, -1.0, 1.0),
            in_std: v(n_in, 0.5, 2.0),
            out_mean: v(n_out, -1.0, 1.0),
            out_std: v(n_out, 0.1, 1.0),
            prior: Prior::None,
        }
    }

    /// Random weights of every layer (a fresh network's last layer is zero), exported and loaded back.
    fn random_net(rng: &mut impl Rng, norm: Normalization, hidden: usize, layers: usize, gain: f32) -> Trainable {
        let (n_in, n_out) = (norm.in_mean.len(), norm.out_mean.len());
        let mut w = Trainable::new(n_in, n_out, hidden, layers, norm, 0).unwrap().export().unwrap();
        for l in &mut w.layers {
            let b = gain * (3.0 / l.inputs as f32).sqrt();
            l.weight.iter_mut().for_each(|v| *v = rng.random_range(-b..b));
            l.bias.iter_mut().for_each(|v| *v = rng.random_range(-0.1..0.1));
        }
        let net = Trainable::from_weights(&w).unwrap();
        assert_eq!(net.export().unwrap(), w);
        net
    }

    #[test]
    fn a_fresh_network_predicts_the_mean() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(8);
        let norm = random_norm(&mut rng, FKD_IN, FKD_OUT);
        let w = Trainable::new(FKD_IN, FKD_OUT, 16, 2, norm.clone(), 1).unwrap().export().unwrap();
        assert_eq!(w.forward(&[0.5; FKD_IN]), norm.out_mean);
    }

    #[test]
    fn candle_forward_equals_the_exported_weights_forward() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let norm = random_norm(&mut rng, FKD_IN, FKD_OUT);
        let net = random_net(&mut rng, norm, 256, 6, 1.2);
        let w = net.export().unwrap();
        w.validate().unwrap();
        let x: Vec<f32> = (0..16 * FKD_IN).map(|_| rng.random_range(-3.0..3.0)).collect();
        let xt = Tensor::from_slice(&x, (16, FKD_IN), &Device::Cpu).unwrap();
        for mlp in [net.mlp().unwrap(), net.mlp_detached().unwrap(), Mlp::from_weights(&w, &Device::Cpu).unwrap()] {
            let y = mlp.predict(&xt).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let mut worst = 0f32;
            for b in 0..16 {
                let r = w.forward(&x[b * FKD_IN..(b + 1) * FKD_IN]);
                for (a, e) in r.iter().zip(&y[b * FKD_OUT..(b + 1) * FKD_OUT]) {
                    worst = worst.max((a - e).abs());
                }
            }
            assert!(worst < 1e-5, "largest difference {worst}");
        }
    }

    /// The candle rollout equals a rollout in plain numbers through the model contract: `MlpWeights::forward`
    /// on `features::fkd_input`, back to the world with `features::fkd_output`, the predicted states the
    /// next call's history.
    #[test]
    fn candle_rollout_equals_the_contract_rollout() {
        for layout in [FkdLayout::V1, FkdLayout::V2] {
            candle_rollout_equals_the_contract_rollout_of(layout);
        }
    }

    fn candle_rollout_equals_the_contract_rollout_of(layout: FkdLayout) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(4);
        let mut norm = random_norm(&mut rng, layout.inputs(), FKD_OUT);
        // Outputs that look like a drive forward, so poses move between calls.
        for i in 0..CHUNK {
            norm.out_mean[i * 6] = 0.1 * (i + 1) as f32;
            norm.out_mean[i * 6 + 2] = 0.02 * (i + 1) as f32;
        }
        let net = random_net(&mut rng, norm, 64, 3, 0.5);
        let w = net.export().unwrap();
        let control = |rng: &mut rand::rngs::StdRng| Control {
            v: rng.random_range(0.0..4.0),
            omega: rng.random_range(-1.0..1.0),
        };
        let windows: Vec<Window> = (0..8)
            .map(|_| Window {
                history: std::array::from_fn(|_| rand_state(&mut rng, 5.0)),
                past: std::array::from_fn(|_| control(&mut rng)),
                controls: std::array::from_fn(|_| control(&mut rng)),
                future: [State::default(); HORIZON],
            })
            .collect();
        let rows = Rows::from_windows(&windows);
        let dev = Device::Cpu;
        let got = rollout(
            &net.mlp().unwrap(),
            &Rows::tensor(&rows.hist, 8, &dev).unwrap(),
            &Rows::tensor(&rows.past, 8, &dev).unwrap(),
            &Rows::tensor(&rows.controls, 8, &dev).unwrap(),
        )
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
        for (b, win) in windows.iter().enumerate() {
            let mut hist = win.history;
            let mut past = win.past;
            let mut world = Vec::new();
            for c in 0..CHUNKS {
                let mut x = vec![0f32; layout.inputs()];
                let chunk = &win.controls[c * CHUNK..(c + 1) * CHUNK];
                let origin = features::fkd_input(&hist, &past, chunk, &mut x);
                past.copy_from_slice(chunk);
                let mut out = [State::default(); CHUNK];
                features::fkd_output(&origin, &w.forward(&x), &mut out);
                world.extend_from_slice(&out);
                hist = out;
            }
            let origin = win.history[HISTORY - 1];
            for (i, s) in world.iter().enumerate() {
                let want = crate::frame::to_local(&origin, s).to_array();
                for d in 0..STATE_DIM {
                    let g = got[b * 360 + i * 6 + d] as f64;
                    assert!(
                        (g - want[d]).abs() < 2e-4 * want[d].abs().max(1.0),
                        "window {b} step {i} component {d}: {g} vs {}",
                        want[d]
                    );
                }
            }
        }
    }

    /// One step of the known system: the speed and the turn rate follow the command `c` with first-order
    /// lags, the pose integrates them.
    fn lag_step(s: &mut State, c: &Control, tau: f64) {
        s.vx += 0.3 * (c.v - s.vx);
        s.omega += 0.5 * (c.omega - s.omega);
        s.vy = 0.05 * s.vx * s.omega;
        s.theta += s.omega * tau;
        s.x += tau * (s.vx * s.theta.cos() - s.vy * s.theta.sin());
        s.y += tau * (s.vx * s.theta.sin() + s.vy * s.theta.cos());
    }

    /// A known system ([`lag_step`]) driven by smooth random commands.
    pub(crate) fn lag_system(steps: usize, seed: u64) -> Trajectory {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let tau = 0.05;
        let mut s = State::default();
        let (mut v, mut w) = (1.0, 0.0);
        let mut states = Vec::new();
        let mut controls = Vec::new();
        for k in 0..steps {
            if k % 20 == 0 {
                v = rng.random_range(0.0..3.0);
                w = rng.random_range(-1.5..1.5);
            }
            let c = Control { v, omega: w };
            states.push(s);
            controls.push(c);
            lag_step(&mut s, &c, tau);
        }
        Trajectory { source: format!("lag{seed}"), t0_ns: 0, states, controls }
    }

    #[test]
    fn training_lowers_the_loss_and_is_reproducible() {
        let ts: Vec<Trajectory> = (0..5).map(|i| lag_system(400, i)).collect();
        let ds = Dataset::from_trajectories(ts, vec![], DatasetConfig { stride: 2, ..Default::default() }).unwrap();
        assert!(ds.counts.train_windows > 300 && ds.counts.val_windows > 50, "{:?}", ds.counts);
        let cfg = TrainConfig {
            hidden: 32,
            layers: 2,
            epochs: 4,
            lr: 1e-3,
            lr_final: 1e-4,
            batch: 64,
            seed: 5,
            fkd_layout: FkdLayout::V1,
            prior: Prior::None,
            max_grad_norm: 10.0,
            backend: Backend::Native,
            threads: None,
            ikd: true,
            ikd_candidates: 1,
            init: None,
            init_epochs: 20,
            init_lr: 3e-4,
            progress: false,
            stop: None,
        };
        let a = train(&ds, &cfg).unwrap();
        let e = &a.summary.fkd.epochs;
        assert!(e[3].train_loss < 0.5 * e[0].train_loss, "{e:?}");
        assert!(e[3].val_loss < e[0].val_loss, "{e:?}");
        let (ikd, ikd_summary) = (a.ikd.as_ref().unwrap(), a.summary.ikd.as_ref().unwrap());
        let ie = &ikd_summary.epochs;
        assert!(ie[3].train_loss < ie[0].train_loss, "{ie:?}");
        assert_eq!(a.summary.fkd.iterations, ikd_summary.iterations, "the same batches");
        a.fkd.validate().unwrap();
        ikd.validate().unwrap();
        assert_eq!((a.fkd.inputs(), a.fkd.outputs(), ikd.inputs(), ikd.outputs()), (80, 60, 120, 20));
        assert_eq!(
            a.summary.validation.len(),
            BANDS.len(),
            "all, 3 speed bands, 3 lateral-acceleration bands, reversing"
        );
        assert_eq!(a.summary.validation[0].windows, ds.counts.val_windows);

        let b = train(&ds, &cfg).unwrap();
        assert_eq!(a.fkd, b.fkd, "same seed, same FKD weights");
        assert_eq!(a.ikd, b.ikd, "same seed, same IKD weights");
        // Without the IKD: no IKD, and the same FKD (its batches and initialization do not depend on it).
        let f = train(&ds, &TrainConfig { ikd: false, ..cfg.clone() }).unwrap();
        assert!(f.ikd.is_none() && f.summary.ikd.is_none() && f.summary.ikd_val_rmse_v.is_none());
        assert_eq!(a.fkd, f.fkd, "the FKD does not depend on whether the IKD is trained");
        assert!(f.summary.ikd_candidates_val_loss.is_empty());
        // Three IKD candidates: the first is the single run's IKD, the kept one the lowest validation loss;
        // the FKD is unchanged.
        let k = train(&ds, &TrainConfig { ikd_candidates: 3, ..cfg.clone() }).unwrap();
        let losses = &k.summary.ikd_candidates_val_loss;
        assert_eq!(losses.len(), 3);
        assert_eq!(losses[0], ikd_summary.final_val_loss as f64, "candidate 0 is the single run's IKD");
        assert!(losses[1] != losses[0] && losses[2] != losses[1], "other initializations: {losses:?}");
        let best = losses.iter().cloned().fold(f64::INFINITY, f64::min);
        assert_eq!(k.summary.ikd.as_ref().unwrap().final_val_loss as f64, best, "{losses:?}");
        assert_eq!(k.fkd, a.fkd, "the FKD does not depend on the IKD candidates");
        assert_eq!(a.summary.ikd_candidates_val_loss, vec![ikd_summary.final_val_loss as f64]);
        assert!(train(&ds, &TrainConfig { ikd_candidates: 0, ..cfg.clone() }).is_err(), "0 candidates");
        let c = train(&ds, &TrainConfig { seed: 6, epochs: 1, ..cfg.clone() }).unwrap();
        assert_ne!(a.fkd.layers[0].weight, c.fkd.layers[0].weight);
        // A raised stop flag (a training beside this one failed) ends it at the next batch; a lowered one
        // changes nothing.
        let flag = Arc::new(AtomicBool::new(true));
        let stopped = train(&ds, &TrainConfig { stop: Some(flag.clone()), ..cfg.clone() });
        assert!(matches!(stopped, Err(TrainError::Stopped)), "{:?}", stopped.err());
        flag.store(false, Ordering::Relaxed);
        let c2 = train(&ds, &TrainConfig { seed: 6, epochs: 1, stop: Some(flag), ..cfg.clone() }).unwrap();
        assert_eq!(c2.fkd, c.fkd);

        // Training on from a trained FKD (fine-tuning): it starts where that one ended, not from scratch,
        // with its normalization; a model of another size or prior is refused, naming both.
        let one = TrainConfig { epochs: 1, init_epochs: 1, ikd: false, ..cfg.clone() };
        let d = train_from(&ds, &one, Some(&a.fkd)).unwrap();
        let fresh = train(&ds, &one).unwrap();
        assert!(
            d.summary.fkd.epochs[0].val_loss < 0.5 * fresh.summary.fkd.epochs[0].val_loss,
            "from the trained model {:?} vs fresh {:?}",
            d.summary.fkd.epochs,
            fresh.summary.fkd.epochs
        );
        assert_eq!((&d.fkd.in_mean, &d.fkd.out_std), (&a.fkd.in_mean, &a.fkd.out_std));
        assert_ne!(d.fkd.layers[0].weight, a.fkd.layers[0].weight, "and trained on");
        let e = train_from(&ds, &TrainConfig { hidden: 16, ..one.clone() }, Some(&a.fkd))
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("[32, 32]") && e.contains("16 x 2"), "{e}");
        let e = train_from(&ds, &TrainConfig { prior: Prior::Unicycle, ..one }, Some(&a.fkd))
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("prior None") && e.contains("prior Unicycle"), "{e}");
    }

    /// An actuator with a dead time: like [`lag_system`], but the speed and turn rate follow the command of
    /// 3 steps ago, and the commands jump every 4-10 steps. The states of a history cannot tell what was
    /// commanded over its last steps; the past controls can.
    fn dead_time_system(steps: usize, seed: u64) -> Trajectory {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let tau = 0.05;
        let mut s = State::default();
        let (mut v, mut w, mut next_jump) = (1.0, 0.0, 0);
        let mut states = Vec::new();
        let mut controls: Vec<Control> = Vec::new();
        for k in 0..steps {
            if k == next_jump {
                v = rng.random_range(0.5..3.0);
                w = rng.random_range(-1.5..1.5);
                next_jump = k + rng.random_range(4..11);
            }
            states.push(s);
            controls.push(Control { v, omega: w });
            let c = controls[k.saturating_sub(3)];
            lag_step(&mut s, &c, tau);
        }
        Trajectory { source: format!("dead{seed}"), t0_ns: 0, states, controls }
    }

    #[test]
    fn with_a_dead_time_the_past_controls_lower_the_validation_loss() {
        let ts: Vec<Trajectory> = (0..6).map(|i| dead_time_system(400, 10 + i)).collect();
        let ds = Dataset::from_trajectories(ts, vec![], DatasetConfig { stride: 2, ..Default::default() }).unwrap();
        let cfg = TrainConfig {
            hidden: 64,
            layers: 2,
            epochs: 20,
            lr: 1e-3,
            lr_final: 1e-4,
            batch: 64,
            seed: 3,
            fkd_layout: FkdLayout::V1,
            prior: Prior::None,
            max_grad_norm: 10.0,
            backend: Backend::Native,
            threads: None,
            ikd: true,
            ikd_candidates: 1,
            init: None,
            init_epochs: 20,
            init_lr: 3e-4,
            progress: false,
            stop: None,
        };
        let v1 = train(&ds, &cfg).unwrap();
        let v2 = train(&ds, &TrainConfig { fkd_layout: FkdLayout::V2, ..cfg }).unwrap();
        assert_eq!((v1.fkd.inputs(), v2.fkd.inputs()), (FKD_IN, FKD_IN_V2));
        let (l1, l2) = (v1.summary.fkd.final_val_loss, v2.summary.fkd.final_val_loss);
        // Measured: v1 1.73, v2 0.87.
        assert!(l2 < 0.7 * l1, "validation loss with past controls {l2}, without {l1}");
    }

    #[test]
    fn gradients_are_clipped_to_the_global_norm() {
        let dev = Device::Cpu;
        let (a, b) = (Var::new(&[1f32, 2.0], &dev).unwrap(), Var::new(&[1f32], &dev).unwrap());
        // d/da = (3, 0), d/db = 4: norm 5.
        let loss = || {
            let la = (a.as_tensor().narrow(0, 0, 1).unwrap() * 3.0).unwrap().sum_all().unwrap();
            (la + (b.as_tensor() * 4.0).unwrap().sum_all().unwrap()).unwrap()
        };
        let vars = [a.clone(), b.clone()];
        let mut g = loss().backward().unwrap();
        assert!((clip_gradients(&mut g, &vars, 10.0).unwrap() - 5.0).abs() < 1e-6);
        assert_eq!(g.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap(), vec![4.0], "under the limit: unchanged");
        let mut g = loss().backward().unwrap();
        assert!((clip_gradients(&mut g, &vars, 1.0).unwrap() - 5.0).abs() < 1e-6, "the norm before clipping");
        let ga = g.get(a.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        let gb = g.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert!((ga[0] - 0.6).abs() < 1e-6 && ga[1] == 0.0 && (gb[0] - 0.8).abs() < 1e-6, "{ga:?} {gb:?}");
    }

    /// A batch of random rows (every column a plausible magnitude; the rows need not be a real window).
    fn random_rows(rng: &mut impl Rng, n: usize) -> Rows {
        let mut v = |k: usize, a: f32| (0..k).map(|_| rng.random_range(-a..a)).collect::<Vec<f32>>();
        Rows {
            n,
            hist: v(n * 60, 1.0),
            controls: v(n * 120, 2.0),
            past: v(n * 20, 2.0),
            future: v(n * 360, 2.0),
            ikd_in: v(n * IKD_IN, 1.0),
            ikd_out: v(n * IKD_OUT, 2.0),
        }
    }

    /// candle's loss and gradients of `net` on `rows`, and the native step's with `threads` scratches of
    /// `per` rows each.
    fn both_gradients(net: &Trainable, loss: &Loss, task: native::Task, rows: &Rows, threads: usize, per: usize) {
        let l = loss.batch(&net.mlp().unwrap(), rows, &Device::Cpu).unwrap();
        let grads = l.backward().unwrap();
        let w = net.export().unwrap();
        let params = native::Params::of(&w);
        let inv = loss.inv_scale.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let n = native::Net { params: &params, norm: &net.norm, inv_scale: &inv, task };
        let mut scratch: Vec<_> = (0..threads).map(|_| native::Scratch::new(&params.sizes, per)).collect();
        let nl = native::batch_loss(&n, rows, &mut scratch, true);
        let cl = l.to_scalar::<f32>().unwrap() as f64;
        assert!((nl - cl).abs() <= 1e-4 * cl.abs(), "{task:?} loss: native {nl}, candle {cl}");
        for (i, ((cw, cb), (nw, nb))) in net.params.iter().zip(&scratch[0].grads.layers).enumerate() {
            for (what, cv, nv) in [("weight", cw, nw), ("bias", cb, nb)] {
                let c = grads.get(cv.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let scale = c.iter().fold(0f32, |m, v| m.max(v.abs()));
                let worst = c.iter().zip(nv).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
                assert!(scale > 0.0, "{task:?} layer {i} {what}: a zero gradient tests nothing");
                assert!(
                    worst <= 2e-3 * scale,
                    "{task:?} layer {i} {what}: largest difference {worst}, largest gradient {scale}"
                );
            }
        }
    }

    #[test]
    fn the_native_step_has_candles_loss_and_gradients() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(17);
        let rows = random_rows(&mut rng, 37);
        for (layout, prior) in [
            (FkdLayout::V1, Prior::None),
            (FkdLayout::V2, Prior::None),
            (FkdLayout::V2, Prior::Unicycle),
            (FkdLayout::V1, Prior::FadedUnicycle),
        ] {
            let norm = Normalization { prior, ..random_norm(&mut rng, layout.inputs(), FKD_OUT) };
            let net = random_net(&mut rng, norm, 48, 3, 0.9);
            let inv: Vec<f32> = fkd_loss_scale(&net.norm).iter().map(|v| 1.0 / v).collect();
            let loss = Loss { kind: Kind::Fkd, inv_scale: row(&inv, &Device::Cpu).unwrap() };
            // One thread with room for every row; three threads of 13 rows; two of 8 (each in pieces).
            for (threads, per) in [(1, 64), (3, 13), (2, 8)] {
                both_gradients(&net, &loss, native::Task::Fkd, &rows, threads, per);
            }
        }
        let norm = random_norm(&mut rng, IKD_IN, IKD_OUT);
        let net = random_net(&mut rng, norm, 48, 3, 0.9);
        let inv: Vec<f32> = net.norm.out_std.iter().map(|v| 1.0 / v).collect();
        let loss = Loss { kind: Kind::Ikd, inv_scale: row(&inv, &Device::Cpu).unwrap() };
        both_gradients(&net, &loss, native::Task::Ikd, &rows, 2, 20);
    }

    #[test]
    fn native_and_candle_steps_move_the_weights_alike() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let rows = random_rows(&mut rng, 24);
        let norm = random_norm(&mut rng, FKD_IN_V2, FKD_OUT);
        let init = random_net(&mut rng, norm, 32, 2, 0.9);
        let inv: Vec<f32> = fkd_loss_scale(&init.norm).iter().map(|v| 1.0 / v).collect();
        let loss = Loss { kind: Kind::Fkd, inv_scale: row(&inv, &Device::Cpu).unwrap() };
        let w0 = init.export().unwrap();
        let mut native = NativeLearner::new(&w0, Kind::Fkd, 24, 2);
        let mut candle = CandleLearner::new(Trainable::from_weights(&w0).unwrap(), loss, 1e-3).unwrap();
        for (k, lr) in [1e-3, 5e-4, 2e-4].into_iter().enumerate() {
            // Clipped at the first two steps (a random network's gradient is large), not at the third.
            let max = if k < 2 { 1.0 } else { 0.0 };
            let (ln, gn) = native.step(&rows, lr, max).unwrap();
            let (lc, gc) = candle.step(&rows, lr, max).unwrap();
            assert!(
                (ln - lc).abs() <= 1e-4 * lc.abs() && (gn - gc).abs() <= 1e-3 * gc,
                "step {k}: {ln} {lc} {gn} {gc}"
            );
        }
        let (wn, wc) = (native.weights(), candle.net.export().unwrap());
        let mut moved = 0f32;
        for ((n, c), o) in wn.layers.iter().zip(&wc.layers).zip(&w0.layers) {
            for ((a, b), z) in n.weight.iter().zip(&c.weight).zip(&o.weight) {
                assert!((a - b).abs() <= 1e-5 + 1e-3 * (b - z).abs(), "native {a}, candle {b}, start {z}");
                moved = moved.max((b - z).abs());
            }
        }
        assert!(moved > 1e-4, "the steps moved the weights by {moved} at most");
    }

    /// A car that is exactly the unicycle of [`features::unicycle_prior`]: each control driven for τ from the
    /// state before it (midpoint heading), the state's twist the control's.
    fn unicycle_system(steps: usize, seed: u64) -> Trajectory {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let tau = 0.05;
        let mut s = State::default();
        let (mut states, mut controls) = (Vec::new(), Vec::new());
        for k in 0..steps {
            if k % 7 == 0 {
                let c = Control { v: rng.random_range(0.0..3.0), omega: rng.random_range(-1.5..1.5) };
                controls.push(c);
            } else {
                controls.push(controls[k - 1]);
            }
            states.push(s);
            let c: Control = controls[k];
            let mid = s.theta + 0.5 * c.omega * tau;
            s = State {
                x: s.x + c.v * tau * mid.cos(),
                y: s.y + c.v * tau * mid.sin(),
                theta: s.theta + c.omega * tau,
                vx: c.v,
                vy: 0.0,
                omega: c.omega,
            };
        }
        Trajectory { source: format!("unicycle{seed}"), t0_ns: 0, states, controls }
    }

    #[test]
    fn with_the_unicycle_prior_the_network_learns_the_residual() {
        let ts: Vec<Trajectory> = (0..3).map(|i| unicycle_system(300, 40 + i)).collect();
        let ds = Dataset::from_trajectories(ts, vec![], DatasetConfig { stride: 3, ..Default::default() }).unwrap();
        let (plain, _) = normalizations(&ds, FkdLayout::V1, Prior::None);
        let (res, _) = normalizations(&ds, FkdLayout::V1, Prior::Unicycle);
        assert_eq!((plain.prior, res.prior), (Prior::None, Prior::Unicycle));
        // On a unicycle car the residual is zero but for f32 rounding; the plain targets spread.
        for j in 0..FKD_OUT {
            let d = j % STATE_DIM;
            if d == 4 {
                continue; // vy: 0 in both
            }
            assert!(plain.out_std[j] > 1e-3, "column {j}: plain std {}", plain.out_std[j]);
            assert!(
                res.out_mean[j].abs() < 1e-4 && (res.out_std[j] < 1e-4 || res.out_std[j] == 1.0),
                "column {j}: residual mean {} std {}",
                res.out_mean[j],
                res.out_std[j]
            );
        }
        // A fresh network predicts the residual's mean: with the prior it already drives this car.
        let net = Trainable::new(FKD_IN, FKD_OUT, 16, 2, res, 1).unwrap();
        let w = net.export().unwrap();
        let win = ds.train_window(5);
        let r = Rows::from_windows([&win]);
        let mut x = fkd_first_inputs(&r, FkdLayout::V1);
        let y = w.forward(&x);
        for (g, t) in y.iter().zip(&fkd_first_targets(&r)) {
            assert!((g - t).abs() < 1e-3, "{g} vs {t}");
        }
        // ... and the prior follows the commanded controls: other controls, another prediction.
        x[features::CONTROLS.start] += 1.0;
        assert!((w.forward(&x)[0] - y[0] - 0.05).abs() < 1e-4, "v + 1 moves the first state 5 cm");
    }

    #[test]
    fn column_stats_of_a_constant_column_are_one() {
        let (m, s) = column_stats(&[1.0, 5.0, 3.0, 5.0], 2);
        assert_eq!(m, vec![2.0, 5.0]);
        assert_eq!(s, vec![1.0, 1.0]);
    }

    /// A learner whose loss turns NaN whenever the learning rate is above `max_lr` (after a few good steps),
    /// counting saves and restores.
    struct Brittle {
        max_lr: f64,
        steps: usize,
        saves: usize,
        restores: usize,
    }

    impl Learner for Brittle {
        fn step(&mut self, _: &Rows, lr: f64, _: f64) -> Result<(f32, f64)> {
            self.steps += 1;
            Ok((if lr > self.max_lr && self.steps % 5 == 0 { f32::NAN } else { 1.0 }, 1.0))
        }
        fn val_loss(&mut self, _: &ValSet) -> Result<f32> {
            Ok(1.0)
        }
        fn save(&mut self) -> Result<()> {
            self.saves += 1;
            Ok(())
        }
        fn restore(&mut self) -> Result<()> {
            self.restores += 1;
            Ok(())
        }
    }

    #[test]
    fn a_non_finite_loss_restarts_the_epoch_at_half_the_learning_rate_then_gives_up() {
        let ts: Vec<Trajectory> = (0..2).map(|i| lag_system(300, i)).collect();
        let ds = Dataset::from_trajectories(ts, vec![], DatasetConfig { stride: 2, ..Default::default() }).unwrap();
        let val = ValSet::new(&ds, 64);
        let cfg = TrainConfig { epochs: 3, lr: 1e-3, lr_final: 1e-4, batch: 16, progress: false, ..Default::default() };
        // 1e-3 and 5e-4 blow up, 2.5e-4 (and the cosine below it) does not: two restarts, both of epoch 1.
        let mut l = Brittle { max_lr: 3e-4, steps: 0, saves: 0, restores: 0 };
        let s = train_one(Kind::Fkd, &ds, &val, &mut l, &cfg).unwrap();
        assert_eq!(s.epochs.len(), 3, "every epoch trained once it went through");
        let b: Vec<(usize, f64)> = s.lr_backoffs.iter().map(|b| (b.epoch, b.lr_scale)).collect();
        assert_eq!(b, vec![(1, 0.5), (1, 0.25)]);
        assert_eq!((l.restores, l.saves), (2, 5), "saved at each epoch's start (epoch 1 three times)");
        assert_eq!(s.iterations, 3 * ds.train_windows.len().div_ceil(16), "the restarted steps are not counted");
        // Never good enough: after MAX_LR_BACKOFFS restarts, the error says so.
        let mut l = Brittle { max_lr: 1e-9, steps: 0, saves: 0, restores: 0 };
        match train_one(Kind::Fkd, &ds, &val, &mut l, &cfg) {
            Err(e @ TrainError::Diverged { epoch: 1, restarts: MAX_LR_BACKOFFS, .. }) => {
                assert!(e.to_string().contains("try a lower --lr"), "{e}")
            }
            other => panic!("expected Diverged after {MAX_LR_BACKOFFS} restarts, got {:?}", other.map(|s| s.epochs)),
        }
        assert_eq!(l.restores, MAX_LR_BACKOFFS);
    }
}
