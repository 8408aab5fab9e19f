//! The training step written out by hand: forward, backward and Adam of the MLP over preallocated buffers,
//! the batch split across threads. The same loss and gradients as the candle graph of [`crate::train`]
//! (`train::tests` compares them), 2.5× its throughput on this project's 2-core machines
//! (`cargo bench -p fkd-learn --bench train_step`): candle spends most of a step outside its matrix products
//! (one small tensor per frame column, per call), and on 2 cores its worker pool cannot be used (see
//! fkd-train's `main`).
//!
//! **FKD.** Per window (row) and call `c` of the 6: input `x_c = [h_c, u_c (, p_c)]` (history in the frame of
//! its newest state, the call's controls, layout v2: the previous call's controls), output `y_c` (10 states in
//! the call's frame). The call's pose in the window's frame `P_c` (`P_0` = 0) gives `ŷ_c = to_outer(P_c, y_c)`;
//! `P_{c+1} = ŷ_c[9]` (x, y, θ), `h_{c+1} = reframe(y_c)`. Loss: mean over rows and the 360 columns of
//! `((ŷ - target) · inv_scale)²`. The backward pass walks the calls from the last: the loss's and `P_{c+1}`'s
//! gradients through `to_outer`, the next call's history gradient through `reframe`, then the network.
//!
//! **IKD.** One call, loss the mean of `((y - target) · inv_scale)²`.

use crate::dataset::CHUNKS;
use crate::features::{Prior, FKD_OUT, IKD_IN, IKD_OUT};
use crate::mlp::{Dense, MlpWeights};
use crate::model::{CHUNK, CONTROL_DIM, HISTORY, STATE_DIM};
use crate::train::{Normalization, Rows};

const H: usize = HISTORY * STATE_DIM; // 60 history floats
const U: usize = CHUNK * CONTROL_DIM; // 20 control floats of one call
const OUT: usize = HORIZON_COLS; // 360 predicted floats of a window
const HORIZON_COLS: usize = CHUNKS * FKD_OUT;

/// Weights (or their gradients, or Adam's moments): per layer `(weight [out * in] row-major, bias [out])`.
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    /// Layer widths, input first.
    pub sizes: Vec<usize>,
    pub layers: Vec<(Vec<f32>, Vec<f32>)>,
}

impl Params {
    pub fn zeros(sizes: &[usize]) -> Self {
        let layers = sizes.windows(2).map(|w| (vec![0.0; w[0] * w[1]], vec![0.0; w[1]])).collect();
        Self { sizes: sizes.to_vec(), layers }
    }

    pub fn of(w: &MlpWeights) -> Self {
        let mut sizes = vec![w.inputs()];
        sizes.extend(w.layers.iter().map(|l| l.outputs));
        Self { sizes, layers: w.layers.iter().map(|l| (l.weight.clone(), l.bias.clone())).collect() }
    }

    pub fn to_weights(&self, norm: &Normalization) -> MlpWeights {
        let layers = self
            .layers
            .iter()
            .zip(self.sizes.windows(2))
            .map(|((w, b), s)| Dense { inputs: s[0], outputs: s[1], weight: w.clone(), bias: b.clone() })
            .collect();
        MlpWeights {
            layers,
            in_mean: norm.in_mean.clone(),
            in_std: norm.in_std.clone(),
            out_mean: norm.out_mean.clone(),
            out_std: norm.out_std.clone(),
            prior: norm.prior,
        }
    }

    fn fill(&mut self, v: f32) {
        for (w, b) in &mut self.layers {
            w.fill(v);
            b.fill(v);
        }
    }

    fn add(&mut self, o: &Params) {
        for ((w, b), (ow, ob)) in self.layers.iter_mut().zip(&o.layers) {
            w.iter_mut().zip(ow).for_each(|(a, b)| *a += b);
            b.iter_mut().zip(ob).for_each(|(a, b)| *a += b);
        }
    }

    fn scale(&mut self, k: f32) {
        for (w, b) in &mut self.layers {
            w.iter_mut().chain(b.iter_mut()).for_each(|a| *a *= k);
        }
    }

    /// Global L2 norm.
    pub fn norm(&self) -> f64 {
        self.layers.iter().flat_map(|(w, b)| w.iter().chain(b)).map(|v| (*v as f64) * (*v as f64)).sum::<f64>().sqrt()
    }

    fn inputs(&self) -> usize {
        self.sizes[0]
    }
}

/// A matrix operand: its floats and strides (row, column).
type Operand<'a> = (&'a [f32], usize, usize);

/// `c [m x n] = a [m x k] · b [k x n] + beta c`, `a` and `b` strided (a transpose is a swap of strides), `c`
/// row-major.
fn gemm(m: usize, k: usize, n: usize, (a, rsa, csa): Operand, (b, rsb, csb): Operand, beta: f32, c: &mut [f32]) {
    let end = |rows: usize, cols: usize, rs: usize, cs: usize| (rows - 1) * rs + (cols - 1) * cs + 1;
    assert!(a.len() >= end(m, k, rsa, csa) && b.len() >= end(k, n, rsb, csb) && c.len() >= m * n);
    // SAFETY: every element the strides reach lies in its slice (asserted above).
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            rsa as isize,
            csa as isize,
            b.as_ptr(),
            rsb as isize,
            csb as isize,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        )
    }
}

/// The activations of one network call over a slice of rows: `acts[0]` the normalized input, `acts[l]`
/// layer `l`'s output (after its ReLU; the last one is the normalized output).
struct Call {
    acts: Vec<Vec<f32>>,
}

impl Call {
    fn new(sizes: &[usize], rows: usize) -> Self {
        Self { acts: sizes.iter().map(|s| vec![0.0; s * rows]).collect() }
    }
}

/// Forward through the network of `acts[0]` (normalized input, `n` rows).
fn forward(p: &Params, call: &mut Call, n: usize) {
    let last = p.layers.len() - 1;
    for (l, (w, b)) in p.layers.iter().enumerate() {
        let (i, o) = (p.sizes[l], p.sizes[l + 1]);
        let (lo, hi) = call.acts.split_at_mut(l + 1);
        let (x, z) = (&lo[l][..n * i], &mut hi[0][..n * o]);
        gemm(n, i, o, (x, i, 1), (w, 1, i), 0.0, z); // x · Wᵀ
        for r in z.chunks_exact_mut(o) {
            r.iter_mut().zip(b).for_each(|(v, b)| *v += b);
            if l < last {
                r.iter_mut().for_each(|v| *v = v.max(0.0));
            }
        }
    }
}

/// Backward through the network: `dz` holds the gradient of the normalized output (`n` rows), and is
/// overwritten; the weight gradients are added to `g`; returns with `dx` = the gradient of the normalized
/// input.
fn backward(p: &Params, call: &Call, n: usize, dz: &mut Vec<f32>, dh: &mut Vec<f32>, g: &mut Params) {
    for l in (0..p.layers.len()).rev() {
        let (i, o) = (p.sizes[l], p.sizes[l + 1]);
        let x = &call.acts[l][..n * i];
        let (gw, gb) = &mut g.layers[l];
        gemm(o, n, i, (&dz[..n * o], 1, o), (x, i, 1), 1.0, gw); // += dzᵀ · x
        for r in dz[..n * o].chunks_exact(o) {
            gb.iter_mut().zip(r).for_each(|(a, v)| *a += v);
        }
        let w = &p.layers[l].0;
        gemm(n, o, i, (&dz[..n * o], o, 1), (w, i, 1), 0.0, &mut dh[..n * i]); // dz · W
        if l > 0 {
            // Through the ReLU of layer l - 1: its output is `x`.
            for (d, a) in dh[..n * i].iter_mut().zip(x) {
                if *a <= 0.0 {
                    *d = 0.0;
                }
            }
        }
        std::mem::swap(dz, dh);
    }
    // The input gradient ended in `dz` after the last swap; callers read it there.
}

/// One thread's buffers, sized once for `rows` rows.
pub struct Scratch {
    rows: usize,
    calls: Vec<Call>,
    /// Per call: the raw output `y_c` (call frame) `[rows x 60]` and the call's pose `P_c` `[rows x 3]`.
    y: Vec<Vec<f32>>,
    pose: Vec<Vec<f32>>,
    /// The rollout in the window's frame `[rows x 360]`.
    pred: Vec<f32>,
    dz: Vec<f32>,
    dh: Vec<f32>,
    /// The gradient of the next call's raw history `[rows x 60]`.
    dhist: Vec<f32>,
    /// The gradient of `P_{c+1}` `[rows x 3]`.
    dpose: Vec<f32>,
    pub grads: Params,
}

impl Scratch {
    pub fn new(sizes: &[usize], rows: usize) -> Self {
        let widest = sizes.iter().copied().max().unwrap_or(1);
        Self {
            rows,
            calls: (0..CHUNKS).map(|_| Call::new(sizes, rows)).collect(),
            y: (0..CHUNKS).map(|_| vec![0.0; rows * FKD_OUT]).collect(),
            pose: (0..CHUNKS).map(|_| vec![0.0; rows * 3]).collect(),
            pred: vec![0.0; rows * OUT],
            dz: vec![0.0; rows * widest],
            dh: vec![0.0; rows * widest],
            dhist: vec![0.0; rows * H],
            dpose: vec![0.0; rows * 3],
            grads: Params::zeros(sizes),
        }
    }
}

/// What a loss is taken against: FKD (recurrent rollout, 360 columns) or IKD (one call).
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum Task {
    Fkd,
    Ikd,
}

/// A network with its normalization and loss scale.
pub struct Net<'a> {
    pub params: &'a Params,
    pub norm: &'a Normalization,
    /// 1 / the loss scale per output column (FKD: 360, IKD: 20).
    pub inv_scale: &'a [f32],
    pub task: Task,
}

impl Net<'_> {
    /// The FKD rollout of rows `[r0, r0 + n)` of `b` into `s.pred` (window frame) and the per-call buffers.
    fn fkd_forward(&self, b: &Rows, r0: usize, n: usize, s: &mut Scratch) {
        let p = self.params;
        let nin = p.inputs();
        let with_past = nin == H + 2 * U;
        let (im, is) = (&self.norm.in_mean, &self.norm.in_std);
        let (om, os) = (&self.norm.out_mean, &self.norm.out_std);
        for c in 0..CHUNKS {
            // The input, normalized.
            {
                let x = &mut s.calls[c].acts[0];
                for r in 0..n {
                    let row = &mut x[r * nin..(r + 1) * nin];
                    let g = r0 + r;
                    if c == 0 {
                        row[..H].copy_from_slice(&b.hist[g * H..(g + 1) * H]);
                    } else {
                        // h_c = reframe(y_{c-1}).
                        let y = &s.y[c - 1][r * FKD_OUT..(r + 1) * FKD_OUT];
                        let o = &y[(CHUNK - 1) * STATE_DIM..];
                        let (cs, sn) = (o[2].cos(), o[2].sin());
                        for i in 0..CHUNK {
                            let (q, d) = (&y[i * STATE_DIM..(i + 1) * STATE_DIM], &mut row[i * STATE_DIM..]);
                            let (dx, dy) = (q[0] - o[0], q[1] - o[1]);
                            d[0] = dx * cs + dy * sn;
                            d[1] = dy * cs - dx * sn;
                            d[2] = q[2] - o[2];
                            d[3..STATE_DIM].copy_from_slice(&q[3..]);
                        }
                    }
                    let ctl = &b.controls[g * CHUNKS * U..(g + 1) * CHUNKS * U];
                    row[H..H + U].copy_from_slice(&ctl[c * U..(c + 1) * U]);
                    if with_past {
                        if c == 0 {
                            row[H + U..].copy_from_slice(&b.past[g * U..(g + 1) * U]);
                        } else {
                            row[H + U..].copy_from_slice(&ctl[(c - 1) * U..c * U]);
                        }
                    }
                    for ((v, m), sd) in row.iter_mut().zip(im).zip(is) {
                        *v = (*v - m) / sd;
                    }
                }
            }
            forward(p, &mut s.calls[c], n);
            let yn = &s.calls[c].acts[p.layers.len()];
            let y = &mut s.y[c];
            for (j, (v, q)) in y[..n * FKD_OUT].iter_mut().zip(&yn[..n * FKD_OUT]).enumerate() {
                *v = q * os[j % FKD_OUT] + om[j % FKD_OUT];
            }
            if self.norm.prior != Prior::None {
                // The prior depends on the call's controls only (data): a constant for the backward pass.
                for r in 0..n {
                    let g = r0 + r;
                    let u = &b.controls[g * CHUNKS * U + c * U..g * CHUNKS * U + (c + 1) * U];
                    self.norm.prior.add(u, &mut y[r * FKD_OUT..(r + 1) * FKD_OUT]);
                }
            }
            // The pose of this call and the prediction in the window's frame.
            for r in 0..n {
                let (px, py, pth) = if c == 0 {
                    (0.0, 0.0, 0.0)
                } else {
                    let q = &s.pose[c][r * 3..r * 3 + 3];
                    (q[0], q[1], q[2])
                };
                if c == 0 {
                    s.pose[0][r * 3..r * 3 + 3].fill(0.0);
                }
                let (cs, sn) = (pth.cos(), pth.sin());
                let yl = &s.y[c][r * FKD_OUT..(r + 1) * FKD_OUT];
                let out = &mut s.pred[r * OUT + c * FKD_OUT..r * OUT + (c + 1) * FKD_OUT];
                for i in 0..CHUNK {
                    let (l, d) = (&yl[i * STATE_DIM..(i + 1) * STATE_DIM], &mut out[i * STATE_DIM..]);
                    d[0] = l[0] * cs - l[1] * sn + px;
                    d[1] = l[0] * sn + l[1] * cs + py;
                    d[2] = l[2] + pth;
                    d[3..STATE_DIM].copy_from_slice(&l[3..]);
                }
                if c + 1 < CHUNKS {
                    let last = &out[(CHUNK - 1) * STATE_DIM..];
                    let (a, b2, t) = (last[0], last[1], last[2]);
                    s.pose[c + 1][r * 3..r * 3 + 3].copy_from_slice(&[a, b2, t]);
                }
            }
        }
    }

    /// Loss (sum over the rows' scaled squared errors, divided by `total` rows × columns) and, when
    /// `grad`, the gradient added to `s.grads`, for rows `[r0, r0 + n)` of `b`.
    fn rows_loss(&self, b: &Rows, r0: usize, n: usize, total: usize, s: &mut Scratch, grad: bool) -> f64 {
        assert!(n <= s.rows, "{n} rows in a scratch for {}", s.rows);
        let p = self.params;
        let nl = p.layers.len();
        let os = &self.norm.out_std;
        let om = &self.norm.out_mean;
        match self.task {
            Task::Ikd => {
                let nin = p.inputs();
                debug_assert_eq!(nin, IKD_IN);
                let (im, is) = (&self.norm.in_mean, &self.norm.in_std);
                let x = &mut s.calls[0].acts[0];
                for (j, (v, q)) in x[..n * nin].iter_mut().zip(&b.ikd_in[r0 * nin..(r0 + n) * nin]).enumerate() {
                    *v = (q - im[j % nin]) / is[j % nin];
                }
                forward(p, &mut s.calls[0], n);
                let yn = &s.calls[0].acts[nl];
                let t = &b.ikd_out[r0 * IKD_OUT..(r0 + n) * IKD_OUT];
                let k = 1.0 / (total * IKD_OUT) as f32;
                let mut loss = 0f64;
                for (j, (q, tv)) in yn[..n * IKD_OUT].iter().zip(t).enumerate() {
                    let col = j % IKD_OUT;
                    let e = (q * os[col] + om[col] - tv) * self.inv_scale[col];
                    loss += (e * e) as f64;
                    s.dz[j] = 2.0 * e * self.inv_scale[col] * k * os[col];
                }
                if grad {
                    backward(p, &s.calls[0], n, &mut s.dz, &mut s.dh, &mut s.grads);
                }
                loss / (total * IKD_OUT) as f64
            }
            Task::Fkd => {
                self.fkd_forward(b, r0, n, s);
                let k = 1.0 / (total * OUT) as f32;
                let t = &b.future[r0 * OUT..(r0 + n) * OUT];
                let mut loss = 0f64;
                for (j, (q, tv)) in s.pred[..n * OUT].iter().zip(t).enumerate() {
                    let e = (q - tv) * self.inv_scale[j % OUT];
                    loss += (e * e) as f64;
                }
                if grad {
                    self.fkd_backward(b, r0, n, k, s);
                }
                loss / (total * OUT) as f64
            }
        }
    }

    fn fkd_backward(&self, b: &Rows, r0: usize, n: usize, k: f32, s: &mut Scratch) {
        let p = self.params;
        let os = &self.norm.out_std;
        let is = &self.norm.in_std;
        let nin = p.inputs();
        let t = &b.future[r0 * OUT..(r0 + n) * OUT];
        s.dpose[..n * 3].fill(0.0);
        for c in (0..CHUNKS).rev() {
            // dz = d loss / d yn_c, through to_outer(P_c, y_c) and, for c < 5, reframe(y_c) = h_{c+1}.
            for r in 0..n {
                let yl = &s.y[c][r * FKD_OUT..(r + 1) * FKD_OUT];
                let pth = s.pose[c][r * 3 + 2];
                let (cs, sn) = (pth.cos(), pth.sin());
                let pred = &s.pred[r * OUT + c * FKD_OUT..];
                let tg = &t[r * OUT + c * FKD_OUT..];
                let inv = &self.inv_scale[c * FKD_OUT..];
                let mut gy = [0f32; FKD_OUT];
                let (mut gpx, mut gpy, mut gpth) = (0f32, 0f32, 0f32);
                for i in 0..CHUNK {
                    let mut g = [0f32; STATE_DIM];
                    for (d, gd) in g.iter_mut().enumerate() {
                        let j = i * STATE_DIM + d;
                        let e = (pred[j] - tg[j]) * inv[j];
                        *gd = 2.0 * e * inv[j] * k;
                    }
                    if i == CHUNK - 1 && c + 1 < CHUNKS {
                        g[0] += s.dpose[r * 3];
                        g[1] += s.dpose[r * 3 + 1];
                        g[2] += s.dpose[r * 3 + 2];
                    }
                    let l = &yl[i * STATE_DIM..];
                    let gl = &mut gy[i * STATE_DIM..(i + 1) * STATE_DIM];
                    gl[0] = g[0] * cs + g[1] * sn;
                    gl[1] = -g[0] * sn + g[1] * cs;
                    gl[2] = g[2];
                    gl[3..].copy_from_slice(&g[3..]);
                    gpx += g[0];
                    gpy += g[1];
                    gpth += g[2] + g[0] * (-l[0] * sn - l[1] * cs) + g[1] * (l[0] * cs - l[1] * sn);
                }
                if c + 1 < CHUNKS {
                    // reframe: the next call's history gradient (raw units) onto y_c.
                    let dh = &s.dhist[r * H..(r + 1) * H];
                    let o = &yl[(CHUNK - 1) * STATE_DIM..];
                    let (oc, osn) = (o[2].cos(), o[2].sin());
                    let (mut gox, mut goy, mut goth) = (0f32, 0f32, 0f32);
                    for i in 0..CHUNK {
                        let q = &yl[i * STATE_DIM..];
                        let g = &dh[i * STATE_DIM..(i + 1) * STATE_DIM];
                        let (dx, dy) = (q[0] - o[0], q[1] - o[1]);
                        let (lx, ly) = (dx * oc + dy * osn, dy * oc - dx * osn);
                        let gx = g[0] * oc - g[1] * osn;
                        let gyy = g[0] * osn + g[1] * oc;
                        let gi = &mut gy[i * STATE_DIM..(i + 1) * STATE_DIM];
                        gi[0] += gx;
                        gi[1] += gyy;
                        gi[2] += g[2];
                        for d in 3..STATE_DIM {
                            gi[d] += g[d];
                        }
                        gox -= gx;
                        goy -= gyy;
                        goth += -g[2] + g[0] * ly - g[1] * lx;
                    }
                    let go = &mut gy[(CHUNK - 1) * STATE_DIM..];
                    go[0] += gox;
                    go[1] += goy;
                    go[2] += goth;
                }
                s.dpose[r * 3..r * 3 + 3].copy_from_slice(&[gpx, gpy, gpth]);
                for (j, v) in gy.iter().enumerate() {
                    s.dz[r * FKD_OUT + j] = v * os[j];
                }
            }
            backward(p, &s.calls[c], n, &mut s.dz, &mut s.dh, &mut s.grads);
            if c > 0 {
                // The history part of the input gradient, in raw units: d x = d xn / in_std.
                for r in 0..n {
                    let src = &s.dz[r * nin..r * nin + H];
                    for (j, (d, v)) in s.dhist[r * H..(r + 1) * H].iter_mut().zip(src).enumerate() {
                        *d = v / is[j];
                    }
                }
            }
        }
    }
}

/// Loss of batch `b` and (with `grad`) its gradient in `scratch[0].grads`, the rows split evenly over the
/// scratches (one thread each; summed in a fixed order, so the result does not depend on timing).
pub fn batch_loss(net: &Net, b: &Rows, scratch: &mut [Scratch], grad: bool) -> f64 {
    let n = b.n;
    let parts = scratch.len().clamp(1, n.max(1));
    let per = n.div_ceil(parts);
    for s in scratch.iter_mut() {
        if grad {
            s.grads.fill(0.0);
        }
    }
    let mut losses = vec![0f64; parts];
    if parts == 1 {
        losses[0] = chunked(net, b, 0, n, n, &mut scratch[0], grad);
    } else {
        std::thread::scope(|sc| {
            for (i, (s, l)) in scratch.iter_mut().zip(losses.iter_mut()).enumerate() {
                let r0 = (i * per).min(n);
                let m = per.min(n - r0);
                if m == 0 {
                    continue;
                }
                sc.spawn(move || *l = chunked(net, b, r0, m, n, s, grad));
            }
        });
    }
    if grad {
        let (first, rest) = scratch.split_first_mut().expect("at least one scratch");
        for s in rest.iter().take(parts - 1) {
            first.grads.add(&s.grads);
        }
    }
    losses.iter().sum()
}

/// Rows `[r0, r0 + n)` in pieces of at most the scratch's size.
fn chunked(net: &Net, b: &Rows, r0: usize, n: usize, total: usize, s: &mut Scratch, grad: bool) -> f64 {
    let mut loss = 0.0;
    let mut i = 0;
    while i < n {
        let m = s.rows.min(n - i);
        loss += net.rows_loss(b, r0 + i, m, total, s, grad);
        i += m;
    }
    loss
}

/// The FKD rollouts of every row of `b` in the window's frame (`[n x 360]`), e.g. for validation.
pub fn rollout(params: &Params, norm: &Normalization, b: &Rows, s: &mut Scratch) -> Vec<f32> {
    let net = Net { params, norm, inv_scale: &[], task: Task::Fkd };
    let mut out = Vec::with_capacity(b.n * OUT);
    let mut i = 0;
    while i < b.n {
        let m = s.rows.min(b.n - i);
        net.fkd_forward(b, i, m, s);
        out.extend_from_slice(&s.pred[..m * OUT]);
        i += m;
    }
    out
}

/// Adam (candle's AdamW with weight decay 0: bias-corrected moments, `eps` outside the square root).
#[derive(Debug, Clone)]
pub struct Adam {
    m: Params,
    v: Params,
    step: i32,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Adam {
    pub fn new(p: &Params) -> Self {
        Self { m: Params::zeros(&p.sizes), v: Params::zeros(&p.sizes), step: 0, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }

    /// One step of `p` along `g` at learning rate `lr`.
    pub fn step(&mut self, p: &mut Params, g: &Params, lr: f64) {
        self.step += 1;
        let (b1, b2) = (self.beta1 as f32, self.beta2 as f32);
        let sm = 1.0 / (1.0 - self.beta1.powi(self.step)) as f32;
        let sv = 1.0 / (1.0 - self.beta2.powi(self.step)) as f32;
        let (lr, eps) = (lr as f32, self.eps as f32);
        for (((pw, pb), (gw, gb)), ((mw, mb), (vw, vb))) in
            p.layers.iter_mut().zip(&g.layers).zip(self.m.layers.iter_mut().zip(self.v.layers.iter_mut()))
        {
            let pairs = pw.iter_mut().zip(gw.iter()).zip(mw.iter_mut().zip(vw.iter_mut()));
            let pairs_b = pb.iter_mut().zip(gb.iter()).zip(mb.iter_mut().zip(vb.iter_mut()));
            for ((t, g), (m, v)) in pairs.chain(pairs_b) {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *t -= lr * (*m * sm) / ((*v * sv).sqrt() + eps);
            }
        }
    }
}

/// Scales `g` down to a global L2 norm of `max` when it is larger (`max` 0: never); returns the norm before.
pub fn clip(g: &mut Params, max: f64) -> f64 {
    let norm = g.norm();
    if max > 0.0 && norm > max {
        g.scale((max / norm) as f32);
    }
    norm
}

/// The number of threads a training step uses: `FKD_TRAIN_THREADS`, else the available cores.
pub fn threads() -> usize {
    std::env::var("FKD_TRAIN_THREADS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .filter(|n| *n >= 1)
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}
