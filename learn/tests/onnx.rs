//! The ONNX export and the models over ONNX Runtime, end to end. These tests need the ONNX Runtime library
//! that `scripts/setup` installs (or ORT_DYLIB_PATH): without it they fail and say what to run.

use std::path::{Path, PathBuf};
use std::process::Command;

use fkd_common::{Control, State};
use fkd_learn::features::{self, FkdLayout, Prior, FKD_IN, FKD_OUT, IKD_IN, IKD_OUT};
use fkd_learn::mlp::MlpWeights;
use fkd_learn::model::{ForwardModel, ModelError, CHUNK, HISTORY};
use fkd_learn::onnx_export::{self, proto, random_mlp, write_onnx};
use fkd_learn::onnx_model::{
    fkd_metadata, fkd_metadata_for, ikd_metadata, runtime, MlpFkd, OnnxFkd, OnnxIkd, FKD_LAYOUT, IKD_LAYOUT, TAU_S,
};
use rand::{Rng, SeedableRng};

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// The check in front of every test that needs ONNX Runtime: fails, saying what to run, when it is missing.
fn need_ort() {
    if let Err(e) = runtime(None) {
        panic!("\n\nthis test needs ONNX Runtime and cannot find it:\n  {e}\n  => run `scripts/setup` in {}\n", {
            repo_root().display()
        });
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fkd-onnx-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn close(got: f64, want: f64, tol: f64) -> bool {
    (got - want).abs() <= tol * want.abs().max(1.0)
}

fn random_rows(rng: &mut impl Rng, rows: usize, width: usize) -> Vec<f32> {
    (0..rows * width).map(|_| rng.random_range(-3.0..3.0)).collect()
}

fn random_history(rng: &mut impl Rng) -> [State; HISTORY] {
    let (mut x, mut y, mut th) =
        (rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(-3.0..3.0));
    let v: f64 = rng.random_range(0.5..3.0);
    let w: f64 = rng.random_range(-1.0..1.0);
    std::array::from_fn(|_| {
        x += v * 0.05 * f64::cos(th);
        y += v * 0.05 * f64::sin(th);
        th += w * 0.05;
        State { x, y, theta: th, vx: v, vy: 0.1 * w, omega: w }
    })
}

fn export(dir: &Path, name: &str, w: &MlpWeights, md: &[(String, String)]) -> PathBuf {
    let p = dir.join(name);
    write_onnx(&p, w, md).unwrap();
    p
}

fn load_err(p: &Path) -> String {
    match OnnxFkd::load(p) {
        Ok(_) => panic!("{} loaded as FKD", p.display()),
        Err(e @ ModelError::Load { .. }) => {
            println!("{e}");
            e.to_string()
        }
        Err(e) => panic!("not a Load error: {e}"),
    }
}

#[test]
fn ort_matches_the_reference_forward_pass_batches_1_and_41() {
    need_ort();
    let dir = temp_dir("forward");
    let w = random_mlp(&[FKD_IN, 16, 16, FKD_OUT], 7);
    let mut m = OnnxFkd::load(export(&dir, "fkd.onnx", &w, &fkd_metadata())).unwrap();
    assert_eq!(m.tau_s(), TAU_S);
    assert!(m.library().to_string_lossy().contains("libonnxruntime"), "{}", m.library().display());
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let rows = random_rows(&mut rng, 100, FKD_IN);
    for batch in [1, 41] {
        let mut worst = 0f64;
        for chunk in rows.chunks(batch * FKD_IN) {
            let got = m.forward_rows(chunk).unwrap().to_vec();
            assert_eq!(got.len(), chunk.len() / FKD_IN * FKD_OUT);
            for (x, y) in chunk.chunks_exact(FKD_IN).zip(got.chunks_exact(FKD_OUT)) {
                for (g, e) in y.iter().zip(w.forward(x)) {
                    assert!(close(*g as f64, e as f64, 1e-4), "batch {batch}: ort {g}, reference {e}");
                    worst = worst.max((g - e).abs() as f64);
                }
            }
        }
        println!("batch {batch}: max |ort - reference| = {worst:.2e}");
    }
    let e = m.forward_rows(&rows[..FKD_IN + 1]).unwrap_err().to_string();
    assert!(e.contains("multiple of 80"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Runs `learn/tests/onnx_check.py` on `model` with `rows` (`w.inputs()` wide) and `w`'s reference outputs:
/// (success, stdout, stderr).
fn onnx_check(dir: &Path, model: &Path, w: &MlpWeights, rows: &[f32]) -> (bool, String, String) {
    onnx_check_with(dir, model, w.inputs(), rows, |r| w.forward(r))
}

/// [`onnx_check`] against the outputs of `reference` (`width` inputs a row).
fn onnx_check_with(
    dir: &Path,
    model: &Path,
    width: usize,
    rows: &[f32],
    reference: impl Fn(&[f32]) -> Vec<f32>,
) -> (bool, String, String) {
    let rows2: Vec<Vec<f32>> = rows.chunks(width).map(<[f32]>::to_vec).collect();
    let expected: Vec<Vec<f32>> = rows2.iter().map(|r| reference(r)).collect();
    let io = dir.join("io.json");
    std::fs::write(&io, serde_json::json!({"rows": rows2, "expected": expected, "tol": 1e-4}).to_string()).unwrap();
    let out = Command::new(repo_root().join(".venv/bin/python3"))
        .arg(repo_root().join("learn/tests/onnx_check.py"))
        .arg(model)
        .arg("--io")
        .arg(&io)
        .output()
        .unwrap();
    let (so, se) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), so.into_owned(), se.into_owned())
}

#[test]
fn the_exported_file_passes_the_onnx_checker_and_python_onnxruntime() {
    let python = repo_root().join(".venv/bin/python3");
    assert!(
        python.is_file(),
        "\n\nthis test needs {} with the `onnx` package:\n  => run `scripts/setup` in {}\n",
        python.display(),
        repo_root().display()
    );
    let dir = temp_dir("checker");
    let w = random_mlp(&[FKD_IN, 16, 16, FKD_OUT], 8);
    let model = export(&dir, "fkd.onnx", &w, &fkd_metadata());
    let mut rng = rand::rngs::StdRng::seed_from_u64(2);
    let rows = random_rows(&mut rng, 41, FKD_IN);
    let (ok, so, se) = onnx_check(&dir, &model, &w, &rows);
    println!("{so}{se}");
    assert!(ok, "onnx_check.py failed:\n{so}\n{se}");
    assert!(so.contains("input: ['batch', 80]") && so.contains("output: ['batch', 60]"), "{so}");
    assert!(so.contains(&format!("layout={FKD_LAYOUT}")) && so.contains("tau_s=0.05"), "{so}");
    assert!(so.contains("ir_version=8 opset=[('', 17)]"), "{so}");
    assert!(so.contains("41 rows match the reference"), "{so}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_model_with_the_unicycle_prior_computes_it_in_the_graph() {
    need_ort();
    let dir = temp_dir("prior");
    for (layout, prior) in
        [(FkdLayout::V1, Prior::Unicycle), (FkdLayout::V2, Prior::Unicycle), (FkdLayout::V1, Prior::FadedUnicycle)]
    {
        let plain = random_mlp(&[layout.inputs(), 16, FKD_OUT], 12);
        let w = MlpWeights { prior, ..plain.clone() };
        let model = export(&dir, "prior.onnx", &w, &fkd_metadata_for(layout));
        let mut m = OnnxFkd::load(&model).unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut rows = random_rows(&mut rng, 41, layout.inputs());
        // Row r's commanded speeds scaled by r / 16: mean |v| from 0 to about 3.8 m/s, across the fade.
        for (r, x) in rows.chunks_exact_mut(layout.inputs()).enumerate() {
            x[features::CONTROLS].iter_mut().step_by(2).for_each(|v| *v *= r as f32 / 16.0);
        }
        let mut weights = Vec::new();
        let got = m.forward_rows(&rows).unwrap().to_vec();
        for (x, y) in rows.chunks_exact(layout.inputs()).zip(got.chunks_exact(FKD_OUT)) {
            let mut unicycle = [0f32; FKD_OUT];
            features::unicycle_prior(&x[features::CONTROLS], &mut unicycle);
            let k = if prior == Prior::FadedUnicycle { features::fade_weight(&x[features::CONTROLS]) } else { 1.0 };
            weights.push(k);
            for ((g, e), (n, p)) in y.iter().zip(w.forward(x)).zip(plain.forward(x).into_iter().zip(unicycle)) {
                assert!(close(*g as f64, e as f64, 1e-4), "{layout:?} {prior:?}: ort {g}, reference {e}");
                assert!(
                    close(e as f64, (n + k * p) as f64, 1e-5),
                    "{layout:?} {prior:?}: the reference is the network plus the prior"
                );
            }
        }
        if prior == Prior::FadedUnicycle {
            // The rows cover the whole prior, none of it, and the ramp between.
            let n = |f: fn(f32) -> bool| weights.iter().filter(|&&k| f(k)).count();
            assert!(n(|k| k == 1.0) > 5 && n(|k| k == 0.0) > 5 && n(|k| k > 0.0 && k < 1.0) > 5, "{weights:?}");
        }
        // The independent checker (full shape inference) and Python onnxruntime agree.
        let (ok, so, se) = onnx_check(&dir, &model, &w, &rows);
        assert!(ok && so.contains("41 rows match the reference"), "{layout:?}: onnx_check.py:\n{so}\n{se}");
    }
    // A prior on a network that is not an FKD is refused by name.
    let e =
        onnx_export::export_onnx(&MlpWeights { prior: Prior::Unicycle, ..random_mlp(&[IKD_IN, 8, IKD_OUT], 1) }, &[])
            .unwrap_err()
            .to_string();
    assert!(e.contains("prior needs an FKD"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_ensemble_predicts_the_mean_of_its_members_and_reads_back() {
    need_ort();
    let dir = temp_dir("ensemble");
    for (layout, prior) in [(FkdLayout::V1, Prior::None), (FkdLayout::V2, Prior::FadedUnicycle)] {
        // Three members with their own weights and normalizations (as if trained on different splits).
        let members: Vec<MlpWeights> =
            (0..3).map(|k| MlpWeights { prior, ..random_mlp(&[layout.inputs(), 16, 16, FKD_OUT], 20 + k) }).collect();
        let model = dir.join("ensemble.onnx");
        onnx_export::write_ensemble_onnx(&model, &members, &fkd_metadata_for(layout)).unwrap();
        let mut m = OnnxFkd::load(&model).unwrap();
        assert_eq!(m.layout(), layout);
        let mut rng = rand::rngs::StdRng::seed_from_u64(4);
        let rows = random_rows(&mut rng, 41, layout.inputs());
        let got = m.forward_rows(&rows).unwrap().to_vec();
        let mut off_member0 = 0f64;
        for (x, y) in rows.chunks_exact(layout.inputs()).zip(got.chunks_exact(FKD_OUT)) {
            let want = onnx_export::ensemble_forward(&members, x);
            let by_hand: Vec<f32> =
                (0..FKD_OUT).map(|j| members.iter().map(|w| w.forward(x)[j]).sum::<f32>() / 3.0).collect();
            for ((g, e), h) in y.iter().zip(&want).zip(&by_hand) {
                assert!(close(*g as f64, *e as f64, 1e-4), "{layout:?} {prior:?}: ort {g}, reference {e}");
                assert!(close(*e as f64, *h as f64, 1e-5), "the reference is the members' mean");
            }
            off_member0 = off_member0.max(
                y.iter().zip(members[0].forward(x)).map(|(a, b)| (*a as f64 - b as f64).abs()).fold(0.0, f64::max),
            );
        }
        assert!(off_member0 > 1e-2, "the ensemble is not member 0 alone ({off_member0})");
        let (ok, so, se) =
            onnx_check_with(&dir, &model, layout.inputs(), &rows, |x| onnx_export::ensemble_forward(&members, x));
        assert!(ok && so.contains("41 rows match the reference"), "{layout:?}: onnx_check.py:\n{so}\n{se}");
        // The members read back exactly, in order; what takes one network refuses the ensemble by name.
        let (back, _) = onnx_export::read_members_onnx(&model).unwrap();
        assert_eq!(back, members);
        let e = onnx_export::read_onnx(&model).unwrap_err().to_string();
        assert!(e.contains("ensemble of 3 networks") && e.contains("ensemble.onnx"), "{e}");
        // A single model reads back as one member.
        let single = export(&dir, "single.onnx", &members[1], &fkd_metadata_for(layout));
        assert_eq!(onnx_export::read_members_onnx(&single).unwrap().0, vec![members[1].clone()]);
    }
    // Members that do not match, and an ensemble of one, are refused by name.
    let a = random_mlp(&[FKD_IN, 8, FKD_OUT], 1);
    let b = MlpWeights { prior: Prior::Unicycle, ..random_mlp(&[FKD_IN, 8, FKD_OUT], 2) };
    let e = onnx_export::ensemble_proto(&[a.clone(), b], &[]).unwrap_err().to_string();
    assert!(e.contains("member 1") && e.contains("must share their inputs, outputs and prior"), "{e}");
    let c = random_mlp(&[FkdLayout::V2.inputs(), 8, FKD_OUT], 3);
    assert!(onnx_export::ensemble_proto(&[a.clone(), c], &[]).unwrap_err().to_string().contains("member 1"));
    let e = onnx_export::ensemble_proto(&[a], &[]).unwrap_err().to_string();
    assert!(e.contains("at least 2 members, got 1"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn load_errors_name_the_problem() {
    need_ort();
    let dir = temp_dir("errors");
    let md = fkd_metadata();

    let missing = dir.join("nothing-here.onnx");
    let e = load_err(&missing);
    assert!(e.contains("FKD model file not found") && e.contains("nothing-here.onnx"), "{e}");

    let garbage = dir.join("garbage.onnx");
    std::fs::write(&garbage, "this is not a model\n").unwrap();
    let e = load_err(&garbage);
    assert!(e.contains("not an ONNX file"), "{e}");
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let noise: Vec<u8> = (0..4096).map(|_| rng.random()).collect();
    std::fs::write(&garbage, noise).unwrap();
    let e = load_err(&garbage);
    assert!(e.contains("not an ONNX file"), "{e}");
    std::fs::write(&garbage, b"").unwrap();
    let e = load_err(&garbage);
    assert!(e.contains("not an ONNX file"), "{e}");

    let e = load_err(&export(&dir, "80-20.onnx", &random_mlp(&[FKD_IN, 20], 1), &md));
    assert!(e.contains("wrong output shape: `output` is [batch, 20], the FKD contract is [batch, 60]"), "{e}");
    let e = load_err(&export(&dir, "70-60.onnx", &random_mlp(&[70, 60], 1), &md));
    assert!(e.contains("wrong input shape: `input` is [batch, 70], the FKD contract is [batch, 80]"), "{e}");

    // A fixed batch dimension (PyTorch's default without dynamic_axes).
    let mut p = onnx_export::model_proto(&random_mlp(&[FKD_IN, 8, FKD_OUT], 1), &md).unwrap();
    for vi in p.graph.as_mut().unwrap().input.iter_mut() {
        if let Some(proto::type_proto::Value::TensorType(t)) = vi.r#type.as_mut().unwrap().value.as_mut() {
            t.shape.as_mut().unwrap().dim[0].value = Some(proto::tensor_shape_proto::dimension::Value::DimValue(1));
        }
    }
    let fixed = dir.join("fixed.onnx");
    std::fs::write(&fixed, prost::Message::encode_to_vec(&p)).unwrap();
    let e = load_err(&fixed);
    assert!(e.contains("`input` is [1, 80] with a fixed batch size") && e.contains("dynamic_axes"), "{e}");

    let w = random_mlp(&[FKD_IN, 8, FKD_OUT], 2);
    let without = |key: &str| -> Vec<(String, String)> { md.iter().filter(|(k, _)| k != key).cloned().collect() };
    let e = load_err(&export(&dir, "no-md.onnx", &w, &[]));
    assert!(e.contains("missing metadata: key `layout`"), "{e}");
    let e = load_err(&export(&dir, "no-tau.onnx", &w, &without("tau_s")));
    assert!(e.contains("missing metadata: key `tau_s`"), "{e}");
    let mut md_tau = without("tau_s");
    md_tau.push(("tau_s".into(), "0.1".into()));
    let e = load_err(&export(&dir, "tau-0.1.onnx", &w, &md_tau));
    assert!(e.contains("wrong metadata: `tau_s` is 0.1, expected 0.05"), "{e}");
    md_tau.last_mut().unwrap().1 = "fast".into();
    let e = load_err(&export(&dir, "tau-text.onnx", &w, &md_tau));
    assert!(e.contains("`tau_s` is \"fast\", not a number"), "{e}");
    md_tau.last_mut().unwrap().1 = "0.0500000000001".into();
    OnnxFkd::load(export(&dir, "tau-close.onnx", &w, &md_tau)).expect("tau_s within 1e-9 is accepted");
    let e = load_err(&export(&dir, "ikd-layout.onnx", &w, &ikd_metadata()));
    assert!(e.contains(&format!("`layout` is \"{IKD_LAYOUT}\", expected \"{FKD_LAYOUT}\"")), "{e}");
    // Layout v2's metadata on a v1-sized network (and the other way round): the file contradicts itself.
    let e = load_err(&export(&dir, "v2-on-80.onnx", &w, &fkd_metadata_for(FkdLayout::V2)));
    assert!(
        e.contains("`layout` is \"optim-fkd/fkd-v2\", whose input is [batch, 100]") && e.contains("contradicts"),
        "{e}"
    );
    let w2 = random_mlp(&[FkdLayout::V2.inputs(), 8, FKD_OUT], 2);
    let e = load_err(&export(&dir, "v1-on-100.onnx", &w2, &md));
    assert!(e.contains("`layout` is \"optim-fkd/fkd-v1\", whose input is [batch, 80]"), "{e}");
    let e = load_err(&export(&dir, "v2-no-layout.onnx", &w2, &[]));
    assert!(e.contains("expected \"optim-fkd/fkd-v2\""), "{e}");

    // An FKD file is not an IKD.
    let e = OnnxIkd::load(export(&dir, "fkd.onnx", &w, &md)).err().unwrap().to_string();
    assert!(e.contains("wrong input shape: `input` is [batch, 80], the IKD contract is [batch, 120]"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The chunked recurrence written out by hand with the reference forward pass.
/// With layout v2 the first call sees `past`, each later one the controls of the call before it.
fn rollout_by_hand(
    w: &MlpWeights,
    history: &[State; HISTORY],
    past: &[Control; HISTORY],
    controls: &[Control],
) -> Vec<State> {
    let n = controls.len();
    let mut hist = *history;
    let mut past = *past;
    let mut out = Vec::new();
    for k in 0..n.div_ceil(CHUNK) {
        let chunk: Vec<Control> = (0..CHUNK).map(|i| controls[(k * CHUNK + i).min(n - 1)]).collect();
        let mut row = vec![0f32; w.inputs()];
        let origin = features::fkd_input(&hist, &past, &chunk, &mut row);
        past.copy_from_slice(&chunk);
        let mut states = [State::default(); CHUNK];
        features::fkd_output(&origin, &w.forward(&row), &mut states);
        out.extend(states.iter().take(n - k * CHUNK));
        hist = states;
    }
    out
}

fn assert_states_close(got: &[State], want: &[State], what: &str) {
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        for (a, b) in g.to_array().iter().zip(w.to_array()) {
            assert!(close(*a, b, 1e-4), "{what}: state {i}: {g:?} vs {w:?}");
        }
    }
}

/// A small random FKD of `layout` exported into `dir`: its weights, the file through ONNX Runtime, and the
/// reference forward pass.
fn small_fkd(dir: &Path, layout: FkdLayout, seed: u64) -> (MlpWeights, OnnxFkd, MlpFkd) {
    let w = random_mlp(&[layout.inputs(), 32, 32, FKD_OUT], seed);
    let m = OnnxFkd::load(export(dir, "fkd.onnx", &w, &fkd_metadata_for(layout))).unwrap();
    let reference = MlpFkd::new(w.clone(), TAU_S).unwrap();
    (w, m, reference)
}

/// A forward-difference Jacobian's batch: candidate 0 and copies of it with one control changed each. The
/// chunks a copy shares with candidate 0 run no row of their own; every candidate's states must still be its
/// own rollout's.
#[test]
fn candidates_sharing_candidate_0s_first_chunks_get_their_own_rollouts() {
    need_ort();
    let dir = temp_dir("shared-chunks");
    for layout in [FkdLayout::V1, FkdLayout::V2] {
        let (w, mut m, mut reference) = small_fkd(&dir, layout, 12);
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let n = 25;
        let history = random_history(&mut rng);
        let past: [Control; HISTORY] =
            std::array::from_fn(|_| Control { v: rng.random_range(0.0..3.0), omega: rng.random_range(-1.0..1.0) });
        let base: Vec<Control> =
            (0..n).map(|_| Control { v: rng.random_range(0.0..4.0), omega: rng.random_range(-2.0..2.0) }).collect();
        // Candidate 0, one changed control at every step, and candidate 0 again (shares every chunk).
        let mut controls = base.clone();
        for i in 0..n {
            let mut c = base.clone();
            c[i].omega += 0.3;
            controls.extend(c);
        }
        controls.extend(base.iter().copied());
        let batch = controls.len() / n;
        let mut out = vec![State::default(); batch * n];
        let mut ref_out = out.clone();
        m.rollout(&[history], &[past], &controls, n, &mut out).unwrap();
        reference.rollout(&[history], &[past], &controls, n, &mut ref_out).unwrap();
        for b in 0..batch {
            let want = rollout_by_hand(&w, &history, &past, &controls[b * n..(b + 1) * n]);
            let what = format!("{layout:?}: candidate {b} of {batch}");
            assert_states_close(&out[b * n..(b + 1) * n], &want, &what);
            assert_states_close(&ref_out[b * n..(b + 1) * n], &want, &format!("{what} (MlpFkd)"));
            // A control changed at step i leaves the chunks before its own as candidate 0's, and changes its own.
            if (1..=n).contains(&b) {
                let (start, end) = ((b - 1) / CHUNK * CHUNK, ((b - 1) / CHUNK * CHUNK + CHUNK).min(n));
                assert!(out[b * n..b * n + start] == out[..start], "{what}: the chunks before step {}", b - 1);
                assert!(out[b * n + start..b * n + end] != out[start..end], "{what}: its own chunk must differ");
            }
        }
        assert!(out[(batch - 1) * n..] == out[..n], "{layout:?}: a copy of candidate 0 gets its states");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn rollout_of_25_steps_batch_3_matches_the_chunks_by_hand() {
    need_ort();
    let dir = temp_dir("rollout");
    for layout in [FkdLayout::V1, FkdLayout::V2] {
        let (w, mut m, mut reference) = small_fkd(&dir, layout, 11);
        assert_eq!(m.layout(), layout);
        let mut rng = rand::rngs::StdRng::seed_from_u64(4);
        let control = |rng: &mut rand::rngs::StdRng| Control {
            v: rng.random_range(0.0..4.0),
            omega: rng.random_range(-2.0..2.0),
        };
        for (n, batch) in [(25, 3), (10, 2), (1, 1), (20, 41)] {
            let histories: Vec<[State; HISTORY]> = (0..batch).map(|_| random_history(&mut rng)).collect();
            let pasts: Vec<[Control; HISTORY]> =
                (0..batch).map(|_| std::array::from_fn(|_| control(&mut rng))).collect();
            let controls: Vec<Control> = (0..batch * n).map(|_| control(&mut rng)).collect();
            let mut out = vec![State::default(); batch * n];
            m.rollout(&histories, &pasts, &controls, n, &mut out).unwrap();
            let mut ref_out = out.clone();
            reference.rollout(&histories, &pasts, &controls, n, &mut ref_out).unwrap();
            for b in 0..batch {
                let want = rollout_by_hand(&w, &histories[b], &pasts[b], &controls[b * n..(b + 1) * n]);
                let what = format!("{layout:?}: n {n}, candidate {b} of {batch}");
                assert_states_close(&out[b * n..(b + 1) * n], &want, &what);
                assert_states_close(&ref_out[b * n..(b + 1) * n], &want, &format!("{what} (MlpFkd)"));
            }
            // One history and past for every candidate.
            m.rollout(&histories[..1], &pasts[..1], &controls, n, &mut out).unwrap();
            for b in 0..batch {
                let want = rollout_by_hand(&w, &histories[0], &pasts[0], &controls[b * n..(b + 1) * n]);
                let what = format!("{layout:?}: n {n}, shared history, candidate {b}");
                assert_states_close(&out[b * n..(b + 1) * n], &want, &what);
            }
            // The past controls matter to a v2 model only.
            let other: Vec<[Control; HISTORY]> = vec![[Control { v: 9.0, omega: -3.0 }; HISTORY]];
            let mut out2 = out.clone();
            m.rollout(&histories[..1], &other, &controls, n, &mut out2).unwrap();
            assert_eq!(out2 == out, layout == FkdLayout::V1, "{layout:?}: past controls used iff v2");
        }
        let np = [[Control::default(); HISTORY]];
        let e = m.rollout(&[random_history(&mut rng); 2], &np, &[Control::default(); 3], 3, &mut [State::default(); 3]);
        assert!(matches!(e, Err(ModelError::Shape { what: "histories", .. })), "{e:?}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_non_finite_prediction_is_an_error_naming_candidate_and_step() {
    need_ort();
    let dir = temp_dir("nonfinite");
    let mut w = random_mlp(&[FKD_IN, 8, FKD_OUT], 5);
    // Output 6 (state 1's x) of every row overflows f32 to infinity.
    w.out_std[6] = 3e38;
    w.layers[1].bias[6] = 1e3;
    let mut m = OnnxFkd::load(export(&dir, "inf.onnx", &w, &fkd_metadata())).unwrap();
    let h = [State::default(); HISTORY];
    let mut out = [State::default(); 2 * 5];
    let e = m
        .rollout(&[h], &[[Control::default(); HISTORY]], &[Control { v: 1.0, omega: 0.0 }; 10], 5, &mut out)
        .unwrap_err();
    assert!(matches!(e, ModelError::NonFinite { candidate: 0, step: 1 }), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn ikd_controls_match_the_reference() {
    need_ort();
    let dir = temp_dir("ikd");
    let w = random_mlp(&[IKD_IN, 16, IKD_OUT], 9);
    let mut m = OnnxIkd::load(export(&dir, "ikd.onnx", &w, &ikd_metadata())).unwrap();
    assert_eq!(m.tau_s(), TAU_S);
    assert!(m.metadata().iter().any(|(k, v)| k == "layout" && v == IKD_LAYOUT));
    let mut rng = rand::rngs::StdRng::seed_from_u64(6);
    for _ in 0..5 {
        let h = random_history(&mut rng);
        let desired: [State; CHUNK] = random_history(&mut rng);
        let got = m.controls(&h, &desired).unwrap();
        let mut row = [0f32; IKD_IN];
        features::ikd_input(&h, &desired, &mut row);
        let mut want = [Control::default(); CHUNK];
        features::ikd_output(&w.forward(&row), &mut want);
        for (g, e) in got.iter().zip(&want) {
            assert!(close(g.v, e.v, 1e-4) && close(g.omega, e.omega, 1e-4), "{g:?} vs {e:?}");
        }
    }
    // An IKD file is not an FKD.
    let e = load_err(&export(&dir, "ikd.onnx", &w, &ikd_metadata()));
    assert!(e.contains("the FKD contract is [batch, 80]"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Run by `library_problems_are_clear_errors` in a child process (ONNX Runtime loads once per process).
#[test]
#[ignore = "a child of library_problems_are_clear_errors"]
fn child_load_model() {
    let path = std::env::var("FKD_CHILD_MODEL").expect("FKD_CHILD_MODEL");
    match OnnxFkd::load(&path) {
        Ok(_) => println!("CHILD-OK"),
        Err(e) => println!("CHILD-ERROR: {e}"),
    }
}

fn load_in_child(model: &Path, ort_dylib_path: &str) -> String {
    let out = Command::new(std::env::current_exe().unwrap())
        .args(["child_load_model", "--exact", "--ignored", "--nocapture", "--test-threads=1"])
        .env("FKD_CHILD_MODEL", model)
        .env("ORT_DYLIB_PATH", ort_dylib_path)
        .output()
        .unwrap();
    let so = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "child failed: {so}\n{}", String::from_utf8_lossy(&out.stderr));
    let line = so.lines().find_map(|l| l.find("CHILD-").map(|i| &l[i..]));
    line.unwrap_or_else(|| panic!("no result from the child: {so}")).to_string()
}

#[test]
fn library_problems_are_clear_errors() {
    need_ort();
    let dir = temp_dir("library");
    let model = export(&dir, "fkd.onnx", &random_mlp(&[FKD_IN, 8, FKD_OUT], 3), &fkd_metadata());
    let e = load_in_child(&model, "/nonexistent/libonnxruntime.so.1.31.1");
    assert!(e.contains("ONNX Runtime library not found"), "{e}");
    assert!(e.contains("ORT_DYLIB_PATH is /nonexistent/libonnxruntime.so.1.31.1, which is not a file"), "{e}");
    assert!(e.contains("scripts/setup"), "{e}");
    // A shared library that is not ONNX Runtime: the wheel's providers_shared library.
    let lib = fkd_learn::onnx_model::runtime_library().unwrap();
    let foreign = lib.with_file_name("libonnxruntime_providers_shared.so");
    if foreign.is_file() {
        let e = load_in_child(&model, &foreign.to_string_lossy());
        assert!(e.contains("is not an ONNX Runtime library"), "{e}");
    }
    // The library the parent found works the same when named explicitly.
    assert_eq!(load_in_child(&model, &lib.to_string_lossy()), "CHILD-OK");
    std::fs::remove_dir_all(&dir).unwrap();
}
