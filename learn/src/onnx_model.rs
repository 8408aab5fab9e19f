//! The learned models over ONNX Runtime: [`OnnxFkd`] (a [`ForwardModel`]) and [`OnnxIkd`], through `ort`
//! with ONNX Runtime loaded at run time (`load-dynamic`; nothing is downloaded at build or run time).
//!
//! **Where the library comes from** ([`find_runtime_library`]), first hit wins:
//! 1. `ORT_DYLIB_PATH`, when set and not empty (a path that does not exist is an error, never skipped);
//! 2. `<dir>/.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.<version>` (what
//!    `scripts/setup` installs; the newest version if there are several) for `<dir>` = the model file's
//!    folder and every folder above it, then the current directory and every folder above it, then the
//!    running executable's folder and every folder above it. So a model anywhere in the repository, a
//!    process started anywhere in it, or a binary under `<repo>/target/` all find `<repo>/.venv`.
//!
//! The library is loaded once per process ([`runtime`]); every session shares its environment and runs with
//! one intra-op thread (two threads on two cores put the p99 latency in milliseconds).
//!
//! **The contract** a model file must meet (docs/onnx.md): one f32 input `[batch, 80]` ([`FKD_IN`], layout
//! v1) or `[batch, 100]` ([`crate::features::FKD_IN_V2`], layout v2: also the past controls) and one f32
//! output `[batch, 60]` ([`FKD_OUT`]) for FKD (`[batch, 120]` → `[batch, 20]` for IKD) with a symbolic
//! batch dimension, the layout of [`crate::features`], normalization inside the graph, and the metadata
//! `layout` = the [`FkdLayout`]'s (`optim-fkd/fkd-v1` = [`FKD_LAYOUT`] or `optim-fkd/fkd-v2`) / [`IKD_LAYOUT`]
//! and `tau_s` = 0.05 ([`TAU_S`]). Anything else is a
//! [`ModelError::Load`] that says what is wrong.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use fkd_common::{Control, State};
use ort::environment::Environment;
use ort::memory::Allocator;
use ort::session::{HasSelectedOutputs, OutputSelector, RunOptions, Session};
use ort::value::{Tensor, TensorElementType, ValueType};
use prost::Message;

use crate::features::{self, FkdLayout, FKD_IN, FKD_OUT, IKD_IN, IKD_OUT};
use crate::mlp::MlpWeights;
use crate::model::{
    check_rollout_shapes, history_of, past_of, steps_shared_with_first, ForwardModel, ModelError, CHUNK, HISTORY,
};

/// `layout` metadata of an FKD model of layout v1: the tensor layout of [`crate::features`] (input `[B, 80]` =
/// 10 past states then 10 controls, output `[B, 60]` = the next 10 states, all in the frame of the newest
/// past state). Layout v2's is [`FkdLayout::V2`]`.metadata()`.
pub const FKD_LAYOUT: &str = FkdLayout::V1.metadata();
/// `layout` metadata of an IKD model (input `[B, 120]` = 10 past states then 10 desired states, output
/// `[B, 20]` = 10 controls).
pub const IKD_LAYOUT: &str = "optim-fkd/ikd-v1";
/// The control step every model is made for [s]; a model's `tau_s` must equal it within [`TAU_TOLERANCE`].
pub const TAU_S: f64 = 0.05;
pub const TAU_TOLERANCE: f64 = 1e-9;
/// The ONNX Runtime version `scripts/setup` installs; `ort` 2.0.0-rc.15 with `api-31` needs 1.31 or newer.
pub const ORT_VERSION: &str = "1.31.1";
const SETUP_HINT: &str = "run `scripts/setup` (installs onnxruntime 1.31.1 into <repo>/.venv) or set ORT_DYLIB_PATH \
     to a libonnxruntime.so of version 1.31 or newer";

/// The metadata an FKD model of layout v1 must carry, plus what describes the contract (write it with the
/// export).
pub fn fkd_metadata() -> Vec<(String, String)> {
    fkd_metadata_for(FkdLayout::V1)
}

/// The metadata an FKD model of `layout` must carry, plus what describes the contract.
pub fn fkd_metadata_for(layout: FkdLayout) -> Vec<(String, String)> {
    contract_metadata(layout.metadata(), layout.describe(), "the next 10 states")
}

/// The metadata an IKD model must carry, plus what describes the contract.
pub fn ikd_metadata() -> Vec<(String, String)> {
    contract_metadata(IKD_LAYOUT, "10 past states then 10 desired next states", "the next 10 controls")
}

fn contract_metadata(layout: &str, input: &str, output: &str) -> Vec<(String, String)> {
    [
        ("layout", layout),
        ("tau_s", "0.05"),
        ("t_model_s", "0.5"),
        ("history", "10"),
        ("chunk", "10"),
        ("state", "x,y,theta,vx,vy,omega"),
        ("control", "v,omega"),
        ("frame", "the newest past state (x forward, y left, theta relative, body-frame vx,vy,omega)"),
        ("input", input),
        ("output", output),
    ]
    .iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect()
}

// ---------------------------------------------------------------------------------------------------------
// Finding and loading ONNX Runtime

/// Where [`runtime`] looks for the library (see the module doc); `Err` says where it looked and what to run.
pub fn find_runtime_library(model_path: Option<&Path>) -> Result<PathBuf, String> {
    let mut starts = Vec::new();
    if let Some(p) = model_path {
        let p = std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
        if let Some(d) = p.parent() {
            starts.push(d.to_path_buf());
        }
    }
    if let Ok(d) = std::env::current_dir() {
        starts.push(d);
    }
    if let Some(d) = std::env::current_exe().ok().and_then(|e| e.parent().map(Path::to_path_buf)) {
        starts.push(d);
    }
    find_runtime_library_from(std::env::var_os("ORT_DYLIB_PATH"), &starts)
}

/// [`find_runtime_library`] with the environment variable's value and the start folders given.
pub fn find_runtime_library_from(env: Option<std::ffi::OsString>, starts: &[PathBuf]) -> Result<PathBuf, String> {
    if let Some(v) = env.filter(|v| !v.is_empty()) {
        let p = PathBuf::from(v);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(format!(
                "ONNX Runtime library not found: ORT_DYLIB_PATH is {}, which is not a file; {SETUP_HINT}",
                p.display()
            ))
        };
    }
    for start in starts {
        for dir in start.ancestors() {
            if let Some(lib) = venv_library(dir) {
                return Ok(lib);
            }
        }
    }
    let looked: Vec<String> = starts.iter().map(|s| s.display().to_string()).collect();
    Err(format!(
        "ONNX Runtime library not found: ORT_DYLIB_PATH is not set and there is no \
         .venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* in {} or any folder above; {SETUP_HINT}",
        looked.join(", ")
    ))
}

/// The newest `libonnxruntime.so.<version>` of `<dir>/.venv`, if any.
fn venv_library(dir: &Path) -> Option<PathBuf> {
    let lib = dir.join(".venv").join("lib");
    let mut best: Option<(Vec<u64>, PathBuf)> = None;
    for py in std::fs::read_dir(&lib).ok()?.flatten() {
        if !py.file_name().to_string_lossy().starts_with("python3") {
            continue;
        }
        let capi = py.path().join("site-packages/onnxruntime/capi");
        let Ok(entries) = std::fs::read_dir(&capi) else { continue };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let Some(ver) = name.strip_prefix("libonnxruntime.so.") else { continue };
            let Ok(ver) = ver.split('.').map(str::parse::<u64>).collect::<Result<Vec<_>, _>>() else { continue };
            if e.path().is_file() && best.as_ref().is_none_or(|(b, _)| ver > *b) {
                best = Some((ver, e.path()));
            }
        }
    }
    best.map(|(_, p)| p)
}

/// The message for a library that was found but could not be used.
pub fn library_error_message(e: &ort::LoadDynamicError) -> String {
    use ort::LoadDynamicError as E;
    match e {
        E::BadVersion { version_str, path } => format!(
            "ONNX Runtime at {} is version {version_str}, too old: this build (ort 2.0.0-rc.15, API 31) needs 1.31 or \
             newer; {SETUP_HINT}",
            path.display()
        ),
        E::MissingApi { path } => {
            format!("{} is not an ONNX Runtime library (it has no OrtGetApiBase); {SETUP_HINT}", path.display())
        }
        E::Dlopen { error, path } => format!("cannot load ONNX Runtime from {}: {error}; {SETUP_HINT}", path.display()),
        other => format!("cannot load ONNX Runtime: {other}; {SETUP_HINT}"),
    }
}

struct Runtime {
    env: Environment,
    library: PathBuf,
}

static RUNTIME: Mutex<Option<Runtime>> = Mutex::new(None);

/// Loads ONNX Runtime once per process (see the module doc for where from) and returns its environment and
/// the library's path. A failure is not remembered: a later call looks again.
pub fn runtime(model_path: Option<&Path>) -> Result<(Environment, PathBuf), String> {
    let mut g = RUNTIME.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(r) = g.as_ref() {
        return Ok((r.env.clone(), r.library.clone()));
    }
    let library = find_runtime_library(model_path)?;
    let builder = ort::init_from(&library).map_err(|e| library_error_message(&e))?;
    let env = builder
        .with_name("fkd")
        .with_telemetry(false)
        .build()
        .map_err(|e| format!("cannot create the ONNX Runtime environment (library {}): {e}", library.display()))?;
    *g = Some(Runtime { env: env.clone(), library: library.clone() });
    Ok((env, library))
}

/// The library [`runtime`] loaded, if it has.
pub fn runtime_library() -> Option<PathBuf> {
    RUNTIME.lock().unwrap_or_else(|e| e.into_inner()).as_ref().map(|r| r.library.clone())
}

// ---------------------------------------------------------------------------------------------------------
// Sessions

/// What a model file must be.
struct Contract {
    what: &'static str,
    /// The layouts it may have: (`layout` metadata, input floats, what the input holds); the input width
    /// picks the layout, and the metadata must name that one.
    layouts: &'static [(&'static str, usize, &'static str)],
    outputs: usize,
    describe_out: &'static str,
}

const FKD_CONTRACT: Contract = Contract {
    what: "FKD",
    layouts: &[
        (FkdLayout::V1.metadata(), FkdLayout::V1.inputs(), FkdLayout::V1.describe()),
        (FkdLayout::V2.metadata(), FkdLayout::V2.inputs(), FkdLayout::V2.describe()),
    ],
    outputs: FKD_OUT,
    describe_out: "10 next states",
};

const IKD_CONTRACT: Contract = Contract {
    what: "IKD",
    layouts: &[(IKD_LAYOUT, IKD_IN, "10 past states and 10 desired states")],
    outputs: IKD_OUT,
    describe_out: "10 controls",
};

/// Just enough of `ModelProto` to tell an ONNX file from something else before ONNX Runtime sees it.
#[derive(Clone, PartialEq, prost::Message)]
struct ModelHeader {
    #[prost(int64, tag = "1")]
    ir_version: i64,
    #[prost(bytes = "vec", tag = "7")]
    graph: Vec<u8>,
}

/// Input and output tensors for one batch size, kept between calls.
struct Io {
    batch: usize,
    input: Tensor<f32>,
    options: RunOptions<HasSelectedOutputs>,
    output: Vec<f32>,
}

/// Up to this many batch sizes keep their tensors (an optimizer alternates a few: the Jacobian's calls, which
/// run fewer rows in the chunks its columns share with candidate 0 ([`Recurrence`]), and the line search).
const IO_CACHE: usize = 8;

/// A loaded, checked session and its buffers.
struct Runner {
    session: Session,
    output_name: String,
    inputs: usize,
    outputs: usize,
    /// Most recently used first.
    io: Vec<Io>,
    path: PathBuf,
    library: PathBuf,
    metadata: Vec<(String, String)>,
    tau_s: f64,
}

fn runtime_error(e: impl std::fmt::Display) -> ModelError {
    ModelError::Runtime(e.to_string())
}

fn fmt_shape(shape: &[i64], symbols: &[String]) -> String {
    let dims: Vec<String> = shape
        .iter()
        .enumerate()
        .map(|(i, &d)| {
            if d >= 0 {
                d.to_string()
            } else {
                symbols.get(i).filter(|s| !s.is_empty()).cloned().unwrap_or_else(|| "?".into())
            }
        })
        .collect();
    format!("[{}]", dims.join(", "))
}

impl Runner {
    fn load(path: &Path, c: &Contract) -> Result<Runner, ModelError> {
        let err = |reason: String| ModelError::Load { path: path.display().to_string(), reason };
        let bytes = match std::fs::read(path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(err(format!("{} model file not found", c.what)))
            }
            Err(e) => return Err(err(format!("cannot read the {} model file: {e}", c.what))),
        };
        match ModelHeader::decode(bytes.as_slice()) {
            Ok(h) if h.ir_version > 0 && !h.graph.is_empty() => {}
            Ok(_) => return Err(err("not an ONNX file: no ir_version or no graph in it".into())),
            Err(e) => return Err(err(format!("not an ONNX file: it does not parse as an ONNX ModelProto ({e})"))),
        }
        let (env, library) = runtime(Some(path)).map_err(err)?;
        let session = Session::builder(&env)
            .and_then(|b| b.with_intra_threads(1).map_err(Into::into))
            .and_then(|b| b.with_inter_threads(1).map_err(Into::into))
            .and_then(|mut b| b.commit_from_memory(&bytes))
            .map_err(|e| err(format!("ONNX Runtime cannot load it: {e}")))?;

        // Shapes, as the session sees them.
        let describe = |n: usize, d: &str| format!("[batch, {n}] ({d})");
        let expected_in: Vec<String> = c.layouts.iter().map(|(_, n, d)| describe(*n, d)).collect();
        let expected_in = expected_in.join(" or ");
        let expected_out = describe(c.outputs, c.describe_out);
        let mut width_in = 0;
        for (kind, outlets, widths, expected) in [
            ("input", session.inputs(), c.layouts.iter().map(|l| l.1).collect::<Vec<_>>(), &expected_in),
            ("output", session.outputs(), vec![c.outputs], &expected_out),
        ] {
            if outlets.len() != 1 {
                let names: Vec<&str> = outlets.iter().map(|o| o.name()).collect();
                return Err(err(format!(
                    "wrong {kind}s: it has {} ({}), the {} contract is one float {kind} {expected}",
                    outlets.len(),
                    names.join(", "),
                    c.what
                )));
            }
            let o = &outlets[0];
            let ValueType::Tensor { ty, shape, dimension_symbols } = o.dtype() else {
                return Err(err(format!("wrong {kind}: `{}` is not a tensor ({:?})", o.name(), o.dtype())));
            };
            if *ty != TensorElementType::Float32 {
                return Err(err(format!("wrong {kind} type: `{}` is {ty:?}, expected float32", o.name())));
            }
            let shown = fmt_shape(shape, dimension_symbols);
            if shape.len() != 2 || !widths.iter().any(|&w| shape[1] == w as i64) {
                return Err(err(format!(
                    "wrong {kind} shape: `{}` is {shown}, the {} contract is {expected}",
                    o.name(),
                    c.what
                )));
            }
            if kind == "input" {
                width_in = shape[1] as usize;
            }
            if shape[0] >= 0 {
                return Err(err(format!(
                    "wrong {kind} shape: `{}` is {shown} with a fixed batch size; the batch dimension must be symbolic \
                     (PyTorch: torch.onnx.export(..., dynamic_axes={{'{}': {{0: 'batch'}}}}))",
                    o.name(),
                    o.name()
                )));
            }
        }
        let output_name = session.outputs()[0].name().to_string();

        // Metadata.
        let md = session.metadata().map_err(|e| err(format!("cannot read the model's metadata: {e}")))?;
        let keys = md.custom_keys().map_err(|e| err(format!("cannot read the model's metadata: {e}")))?;
        let mut metadata: Vec<(String, String)> =
            keys.iter().map(|k| (k.clone(), md.custom(k).unwrap_or_default())).collect();
        metadata.sort();
        drop(md);
        let get = |k: &str| metadata.iter().find(|(key, _)| key == k).map(|(_, v)| v.as_str());
        let (layout, _, _) = *c.layouts.iter().find(|l| l.1 == width_in).expect("the input width was checked");
        match get("layout") {
            None => {
                return Err(err(format!(
                    "missing metadata: key `layout` is not in the model (expected \"{layout}\" for {} with \
                     [batch, {width_in}] inputs)",
                    c.what
                )))
            }
            Some(l) if l != layout => {
                let other = c.layouts.iter().find(|o| o.0 == l);
                return Err(err(match other {
                    Some((_, n, _)) => format!(
                        "wrong metadata: `layout` is \"{l}\", whose input is [batch, {n}], but the model's input is \
                         [batch, {width_in}] (layout \"{layout}\"): the file contradicts itself"
                    ),
                    None => format!(
                        "wrong metadata: `layout` is \"{l}\", expected \"{layout}\": the model was not made for the {} \
                         contract",
                        c.what
                    ),
                }));
            }
            Some(_) => {}
        }
        let tau_s = match get("tau_s") {
            None => return Err(err(format!("missing metadata: key `tau_s` is not in the model (expected {TAU_S})"))),
            Some(t) => match t.trim().parse::<f64>() {
                Ok(v) if (v - TAU_S).abs() <= TAU_TOLERANCE => v,
                Ok(v) => {
                    return Err(err(format!(
                        "wrong metadata: `tau_s` is {v}, expected {TAU_S} (the model was made for another control step)"
                    )))
                }
                Err(_) => {
                    return Err(err(format!("wrong metadata: `tau_s` is \"{t}\", not a number (expected {TAU_S})")))
                }
            },
        };

        Ok(Runner {
            session,
            output_name,
            inputs: width_in,
            outputs: c.outputs,
            io: Vec::new(),
            path: path.to_path_buf(),
            library,
            metadata,
            tau_s,
        })
    }

    /// Runs one batch: `fill` writes the `[batch, inputs]` rows; returns the `[batch, outputs]` rows.
    fn run(&mut self, batch: usize, fill: impl FnOnce(&mut [f32])) -> Result<&[f32], ModelError> {
        match self.io.iter().position(|io| io.batch == batch) {
            Some(0) => {}
            Some(i) => {
                let io = self.io.remove(i);
                self.io.insert(0, io);
            }
            None => {
                let alloc = Allocator::default();
                let input = Tensor::<f32>::new(&alloc, [batch, self.inputs]).map_err(runtime_error)?;
                let out = Tensor::<f32>::new(&alloc, [batch, self.outputs]).map_err(runtime_error)?;
                let options = RunOptions::new()
                    .map_err(runtime_error)?
                    .with_outputs(OutputSelector::default().preallocate(&self.output_name, out));
                self.io.truncate(IO_CACHE - 1);
                self.io.insert(0, Io { batch, input, options, output: vec![0.0; batch * self.outputs] });
            }
        }
        let io = &mut self.io[0];
        fill(io.input.extract_tensor_mut().1);
        let outputs = self.session.run_with_options(ort::inputs![&io.input], &io.options).map_err(runtime_error)?;
        let (shape, data) = outputs[0].try_extract_tensor::<f32>().map_err(runtime_error)?;
        if **shape != [batch as i64, self.outputs as i64] {
            return Err(ModelError::Runtime(format!(
                "the model returned shape {shape:?} for a batch of {batch}, expected [{batch}, {}]",
                self.outputs
            )));
        }
        io.output.copy_from_slice(data);
        drop(outputs);
        Ok(&io.output)
    }

    fn forward_rows(&mut self, rows: &[f32]) -> Result<&[f32], ModelError> {
        if rows.is_empty() || !rows.len().is_multiple_of(self.inputs) {
            return Err(ModelError::Shape {
                what: "rows",
                got: rows.len(),
                expected: format!("a non-zero multiple of {}", self.inputs),
            });
        }
        self.run(rows.len() / self.inputs, |inp| inp.copy_from_slice(rows))
    }
}

// ---------------------------------------------------------------------------------------------------------
// The recurrence shared by every chunked FKD

/// The chunked recurrence of an FKD rollout, with its scratch kept between calls: `ceil(n / 10)` model calls,
/// each one batch of every candidate; the first call sees the given history (and past controls), each later
/// call the 10 states the previous call predicted (and the 10 controls it was given); the controls of the last
/// chunk are padded with the last control.
///
/// A candidate whose inputs to a chunk equal candidate 0's (the same history and past controls, the same
/// controls over that chunk and every chunk before) gets candidate 0's prediction without a row of its own:
/// the columns of a forward-difference Jacobian perturb one control each, so in the chunks before that
/// control they are candidate 0 (with 2 committed + 18 free steps the first call runs 17 rows, not 37). The
/// states are the same as with every row run, since the row would be the same row.
struct Recurrence {
    layout: FkdLayout,
    hist: Vec<[State; HISTORY]>,
    past: Vec<[Control; HISTORY]>,
    origins: Vec<State>,
    /// The leading steps candidate `b` shares with candidate 0 ([`steps_shared_with_first`]).
    shared: Vec<usize>,
    /// The row of candidate `b` in this chunk's call (candidate 0's row where it shares it).
    slot: Vec<usize>,
    /// Distinct rows of this chunk's call, and the rows it runs (padded: [`padded_rows`]).
    distinct: usize,
    rows: usize,
}

const _: () = assert!(HISTORY == CHUNK, "the recurrence feeds one chunk of predictions back as the next history");

/// The batch a call with `distinct` rows runs, out of `batch` candidates: above 4 rows, a multiple of 4 (at most
/// `batch`), so that the few batch sizes the runner keeps tensors for ([`IO_CACHE`]) cover a solver's calls.
fn padded_rows(distinct: usize, batch: usize) -> usize {
    if distinct <= 4 {
        distinct
    } else {
        distinct.next_multiple_of(4).min(batch)
    }
}

impl Recurrence {
    fn new(layout: FkdLayout) -> Self {
        Recurrence {
            layout,
            hist: Vec::new(),
            past: Vec::new(),
            origins: Vec::new(),
            shared: Vec::new(),
            slot: Vec::new(),
            distinct: 0,
            rows: 0,
        }
    }

    fn start(
        &mut self,
        histories: &[[State; HISTORY]],
        past: &[[Control; HISTORY]],
        controls: &[Control],
        n: usize,
        batch: usize,
    ) {
        self.hist.clear();
        self.hist.extend((0..batch).map(|b| *history_of(histories, b)));
        self.past.clear();
        self.past.extend((0..batch).map(|b| *past_of(past, b)));
        self.origins.clear();
        self.origins.resize(batch, State::default());
        self.shared.clear();
        self.shared.extend((0..batch).map(|b| steps_shared_with_first(histories, past, controls, n, b)));
        self.slot.clear();
        self.slot.resize(batch, 0);
    }

    /// Chunk `k`'s controls of candidate `b` (the last control repeated past `n`).
    fn chunk(controls: &[Control], n: usize, k: usize, b: usize) -> [Control; CHUNK] {
        let mine = &controls[b * n..(b + 1) * n];
        std::array::from_fn(|i| mine[(k * CHUNK + i).min(n - 1)])
    }

    /// Decides which candidates chunk `k` runs a row for; returns the rows of the call.
    fn plan(&mut self, n: usize, k: usize) -> usize {
        // Chunk k and every chunk before it equal candidate 0's: its steps up to the chunk's end are shared (the
        // padding past n repeats control n - 1, inside the last chunk's range).
        let end = ((k + 1) * CHUNK).min(n);
        let mut distinct = 1;
        for b in 1..self.slot.len() {
            if self.shared[b] >= end {
                self.slot[b] = 0;
            } else {
                self.slot[b] = distinct;
                distinct += 1;
            }
        }
        self.distinct = distinct;
        self.rows = padded_rows(distinct, self.slot.len());
        self.rows
    }

    /// The input rows of chunk `k` (after [`Recurrence::plan`]); chunk `k`'s controls become the next chunk's
    /// past controls.
    fn fill(&mut self, controls: &[Control], n: usize, k: usize, rows: &mut [f32]) {
        let w = self.layout.inputs();
        for b in 0..self.slot.len() {
            if b == 0 || self.slot[b] != 0 {
                let chunk = Self::chunk(controls, n, k, b);
                let row = &mut rows[self.slot[b] * w..(self.slot[b] + 1) * w];
                self.origins[b] = features::fkd_input(&self.hist[b], &self.past[b], &chunk, row);
                self.past[b] = chunk;
            } else {
                // Candidate 0's inputs (`plan` checked): its origin, and its controls as the next past.
                self.origins[b] = self.origins[0];
                self.past[b] = self.past[0];
            }
        }
        for pad in self.distinct..self.rows {
            rows.copy_within(0..w, pad * w);
        }
    }

    /// Chunk `k`'s output rows into `out` (world frame), checked finite; they become the next history.
    fn take(&mut self, rows: &[f32], n: usize, k: usize, out: &mut [State]) -> Result<(), ModelError> {
        for b in 0..self.slot.len() {
            let row = &rows[self.slot[b] * FKD_OUT..(self.slot[b] + 1) * FKD_OUT];
            let mut states = [State::default(); CHUNK];
            if b > 0 && self.slot[b] == 0 {
                states = self.hist[0];
            } else {
                features::fkd_output(&self.origins[b], row, &mut states);
            }
            for (i, s) in states.iter().enumerate() {
                let step = k * CHUNK + i;
                if step >= n {
                    break;
                }
                if !s.to_array().iter().all(|v| v.is_finite()) {
                    return Err(ModelError::NonFinite { candidate: b, step });
                }
                out[b * n + step] = *s;
            }
            self.hist[b] = states;
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------------------
// FKD and IKD

/// The learned forward model over ONNX Runtime.
pub struct OnnxFkd {
    runner: Runner,
    rec: Recurrence,
    name: String,
}

impl OnnxFkd {
    /// Loads and checks an FKD model file (see the module doc for the contract and where ONNX Runtime comes
    /// from). Every problem is a [`ModelError::Load`] naming the file and what is wrong.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ModelError> {
        let path = path.as_ref();
        let runner = Runner::load(path, &FKD_CONTRACT)?;
        let file = path.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
        let layout = FkdLayout::from_inputs(runner.inputs).expect("the contract admits only the FKD layouts");
        Ok(OnnxFkd { runner, rec: Recurrence::new(layout), name: format!("FKD {file}") })
    }

    /// The model's input layout (v2: it takes the past controls).
    pub fn layout(&self) -> FkdLayout {
        self.rec.layout
    }

    /// The model's metadata (`metadata_props`), sorted by key.
    pub fn metadata(&self) -> &[(String, String)] {
        &self.runner.metadata
    }

    pub fn path(&self) -> &Path {
        &self.runner.path
    }

    /// The ONNX Runtime library in use.
    pub fn library(&self) -> &Path {
        &self.runner.library
    }

    /// Raw rows through the network: `rows` is `[batch, 80]` (v1; `[batch, 100]` for v2) row-major in the model's frame (see
    /// [`crate::features`]); returns `[batch, 60]`.
    pub fn forward_rows(&mut self, rows: &[f32]) -> Result<&[f32], ModelError> {
        self.runner.forward_rows(rows)
    }
}

impl ForwardModel for OnnxFkd {
    fn name(&self) -> &str {
        &self.name
    }

    fn tau_s(&self) -> f64 {
        self.runner.tau_s
    }

    fn rollout(
        &mut self,
        histories: &[[State; HISTORY]],
        past: &[[Control; HISTORY]],
        controls: &[Control],
        n: usize,
        out: &mut [State],
    ) -> Result<(), ModelError> {
        let batch = check_rollout_shapes(histories, past, controls, n, out)?;
        self.rec.start(histories, past, controls, n, batch);
        for k in 0..n.div_ceil(CHUNK) {
            let rec = &mut self.rec;
            let rows = rec.plan(n, k);
            let rows = self.runner.run(rows, |inp| rec.fill(controls, n, k, inp))?;
            self.rec.take(rows, n, k, out)?;
        }
        Ok(())
    }
}

/// The same chunked FKD evaluated with [`MlpWeights::forward`] (no ONNX Runtime): the reference an exported
/// model is checked against, and the baseline of the benchmark.
pub struct MlpFkd {
    pub weights: MlpWeights,
    pub tau_s: f64,
    rec: Recurrence,
    input: Vec<f32>,
    output: Vec<f32>,
}

impl MlpFkd {
    /// `weights` must be `80 -> ... -> 60` (layout v1) or `100 -> ... -> 60` (v2).
    pub fn new(weights: MlpWeights, tau_s: f64) -> Result<Self, ModelError> {
        weights.validate().map_err(|reason| ModelError::Load { path: "<weights>".into(), reason })?;
        let layout = FkdLayout::from_inputs(weights.inputs());
        let Some(layout) = layout.filter(|_| weights.outputs() == FKD_OUT) else {
            return Err(ModelError::Load {
                path: "<weights>".into(),
                reason: format!(
                    "the MLP is {} -> {}, the FKD contract is {FKD_IN} (v1) or {} (v2) -> {FKD_OUT}",
                    weights.inputs(),
                    weights.outputs(),
                    FkdLayout::V2.inputs()
                ),
            });
        };
        Ok(MlpFkd { weights, tau_s, rec: Recurrence::new(layout), input: Vec::new(), output: Vec::new() })
    }
}

impl ForwardModel for MlpFkd {
    fn name(&self) -> &str {
        "FKD (reference MLP)"
    }

    fn tau_s(&self) -> f64 {
        self.tau_s
    }

    fn rollout(
        &mut self,
        histories: &[[State; HISTORY]],
        past: &[[Control; HISTORY]],
        controls: &[Control],
        n: usize,
        out: &mut [State],
    ) -> Result<(), ModelError> {
        let batch = check_rollout_shapes(histories, past, controls, n, out)?;
        self.rec.start(histories, past, controls, n, batch);
        let width = self.rec.layout.inputs();
        for k in 0..n.div_ceil(CHUNK) {
            let rows = self.rec.plan(n, k);
            self.input.resize(rows * width, 0.0);
            self.output.resize(rows * FKD_OUT, 0.0);
            self.rec.fill(controls, n, k, &mut self.input);
            for (x, y) in self.input.chunks_exact(width).zip(self.output.chunks_exact_mut(FKD_OUT)) {
                y.copy_from_slice(&self.weights.forward(x));
            }
            self.rec.take(&self.output, n, k, out)?;
        }
        Ok(())
    }
}

/// The learned inverse model (the IKD baseline) over ONNX Runtime: past states and desired next states →
/// the controls that should get there.
pub struct OnnxIkd {
    runner: Runner,
}

impl OnnxIkd {
    /// Loads and checks an IKD model file (`[batch, 120] -> [batch, 20]`, `layout` = [`IKD_LAYOUT`]).
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ModelError> {
        Ok(OnnxIkd { runner: Runner::load(path.as_ref(), &IKD_CONTRACT)? })
    }

    pub fn tau_s(&self) -> f64 {
        self.runner.tau_s
    }

    pub fn metadata(&self) -> &[(String, String)] {
        &self.runner.metadata
    }

    /// The next 10 controls from the last 10 states (oldest first) and the desired next 10 states (world
    /// frame); a non-finite control is [`ModelError::NonFinite`] (candidate 0, its step).
    pub fn controls(
        &mut self,
        history: &[State; HISTORY],
        desired_states: &[State; CHUNK],
    ) -> Result<[Control; CHUNK], ModelError> {
        let row = self.runner.run(1, |inp| {
            features::ikd_input(history, desired_states, inp);
        })?;
        let mut c = [Control::default(); CHUNK];
        features::ikd_output(row, &mut c);
        if let Some(step) = c.iter().position(|c| !(c.v.is_finite() && c.omega.is_finite())) {
            return Err(ModelError::NonFinite { candidate: 0, step });
        }
        Ok(c)
    }

    /// Raw rows: `[batch, 120]` → `[batch, 20]`.
    pub fn forward_rows(&mut self, rows: &[f32]) -> Result<&[f32], ModelError> {
        self.runner.forward_rows(rows)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chunk_runs_rows_only_for_the_candidates_that_differ_from_the_first() {
        let w = crate::onnx_export::random_mlp(&[FkdLayout::V1.inputs(), 8, FKD_OUT], 3);
        let mut m = MlpFkd::new(w, 0.05).unwrap();
        let n = 20;
        let base: Vec<Control> = (0..n).map(|i| Control { v: 1.0 + 0.05 * i as f64, omega: 0.1 }).collect();
        // Candidate 0 and one changed control at each step: 21 candidates.
        let mut controls = base.clone();
        for i in 0..n {
            let mut c = base.clone();
            c[i].v += 0.01;
            controls.extend(c);
        }
        let h = [[State { vx: 1.0, ..State::default() }; HISTORY]];
        let p = [[Control::default(); HISTORY]];
        let mut out = vec![State::default(); controls.len()];
        m.rollout(&h, &p, &controls, n, &mut out).unwrap();
        // The last chunk: every candidate differs (each changed control is in it or before it).
        assert_eq!(m.rec.rows, 21);
        m.rec.start(&h, &p, &controls, n, 21);
        assert_eq!(m.rec.plan(n, 0), padded_rows(11, 21), "chunk 0: candidate 0 and steps 0..9");
        assert_eq!(padded_rows(11, 21), 12);
        // Different histories share nothing.
        let hs: Vec<[State; HISTORY]> =
            (0..21).map(|b| [State { vx: 1.0 + b as f64 * 1e-3, ..State::default() }; HISTORY]).collect();
        m.rollout(&hs, &p, &controls, n, &mut out).unwrap();
        m.rec.start(&hs, &p, &controls, n, 21);
        assert_eq!(m.rec.plan(n, 0), 21);
        assert_eq!((padded_rows(3, 41), padded_rows(17, 37), padded_rows(37, 37)), (3, 20, 37));
    }

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("fkd-onnx-unit-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn the_library_is_found_in_a_venv_above_the_start_the_newest_first() {
        let root = temp("venv");
        let capi = root.join(".venv/lib/python3.11/site-packages/onnxruntime/capi");
        std::fs::create_dir_all(&capi).unwrap();
        for v in ["1.9.0", "1.31.1", "1.31.0"] {
            std::fs::write(capi.join(format!("libonnxruntime.so.{v}")), b"").unwrap();
        }
        std::fs::write(capi.join("libonnxruntime_providers_shared.so"), b"").unwrap();
        let deep = root.join("models/a/b");
        std::fs::create_dir_all(&deep).unwrap();
        let got = find_runtime_library_from(None, &[PathBuf::from("/nonexistent-start"), deep]).unwrap();
        assert_eq!(got, capi.join("libonnxruntime.so.1.31.1"));
        // ORT_DYLIB_PATH wins, and a wrong one is an error rather than a silent fallback.
        let other = root.join("libonnxruntime.so.1.32.0");
        std::fs::write(&other, b"").unwrap();
        assert_eq!(find_runtime_library_from(Some(other.clone().into()), std::slice::from_ref(&root)).unwrap(), other);
        let e = find_runtime_library_from(Some("/nonexistent/libonnxruntime.so".into()), std::slice::from_ref(&root))
            .unwrap_err();
        assert!(e.contains("ORT_DYLIB_PATH is /nonexistent/libonnxruntime.so, which is not a file"), "{e}");
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_missing_library_says_what_to_run() {
        let root = temp("none");
        let e = find_runtime_library_from(Some("".into()), std::slice::from_ref(&root)).unwrap_err();
        assert!(e.contains("ONNX Runtime library not found"), "{e}");
        assert!(e.contains("scripts/setup") && e.contains("ORT_DYLIB_PATH"), "{e}");
        assert!(e.contains(&root.display().to_string()), "{e}");
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn an_old_or_foreign_library_is_named() {
        let e = library_error_message(&ort::LoadDynamicError::BadVersion {
            version_str: "1.20.1".into(),
            path: "/x/libonnxruntime.so.1.20.1".into(),
        });
        assert!(e.contains("version 1.20.1, too old") && e.contains("1.31 or newer"), "{e}");
        assert!(e.contains("scripts/setup"), "{e}");
        let e = library_error_message(&ort::LoadDynamicError::MissingApi { path: "/lib/libc.so.6".into() });
        assert!(e.contains("/lib/libc.so.6 is not an ONNX Runtime library"), "{e}");
    }

    #[test]
    fn models_can_move_to_another_thread() {
        fn is_send<T: Send>() {}
        is_send::<OnnxFkd>();
        is_send::<OnnxIkd>();
        is_send::<MlpFkd>();
    }

    #[test]
    fn contract_metadata_has_the_required_keys() {
        for (md, layout) in [(fkd_metadata(), FKD_LAYOUT), (ikd_metadata(), IKD_LAYOUT)] {
            let get = |k: &str| md.iter().find(|(key, _)| key == k).map(|(_, v)| v.clone()).unwrap();
            assert_eq!(get("layout"), layout);
            assert_eq!(get("tau_s").parse::<f64>().unwrap(), TAU_S);
        }
    }
}
