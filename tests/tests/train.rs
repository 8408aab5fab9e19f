//! fkd-train on a fast collection: a tiny model trains, lowers its loss, is reproducible, writes ONNX models
//! that pass the ONNX checker and compute what candle computes on the validation windows, and fkd-evaluate
//! reads them; and its errors name what is wrong.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use candle_core::{Device, Tensor};
use fkd_e2e::{bin, temp_path};
use fkd_learn::dataset::{Dataset, DatasetConfig};
use fkd_learn::features::{self, FKD_OUT, IKD_IN, IKD_OUT};
use fkd_learn::mlp::MlpWeights;
use fkd_learn::model::CHUNK;
use fkd_learn::onnx_model::{OnnxFkd, OnnxIkd};
use fkd_learn::train::Mlp;

fn train(data: &[&Path], out: &Path, extra: &[&str]) -> Output {
    let mut c = Command::new(bin("fkd-train"));
    c.arg("--data").args(data).arg("--out").arg(out).args(extra).env("RAYON_NUM_THREADS", "1");
    c.output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn a_tiny_model_trains_on_a_fast_collection_reproducibly() {
    let rec = temp_path("train.fkdlog");
    let st = Command::new(bin("fkd-collect-fast"))
        .args(["--minutes", "2", "--seed", "11", "--out", rec.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", stderr(&st));
    let tiny = ["--hidden", "32", "--layers", "2", "--epochs", "4", "--lr", "1e-3", "--segment-s", "15", "--quiet"];
    let (a, b) = (temp_path("train_a"), temp_path("train_b"));
    let oa = train(&[&rec], &a, &tiny);
    assert!(oa.status.success(), "{}", stderr(&oa));
    let ob = train(&[&rec], &b, &tiny);
    assert!(ob.status.success(), "{}", stderr(&ob));

    let read = |d: &Path, f: &str| std::fs::read_to_string(d.join(f)).unwrap();
    assert_eq!(read(&a, "fkd_weights.json"), read(&b, "fkd_weights.json"), "same seed, same FKD weights");
    assert_eq!(read(&a, "ikd_weights.json"), read(&b, "ikd_weights.json"), "same seed, same IKD weights");

    let fkd: serde_json::Value = serde_json::from_str(&read(&a, "fkd_weights.json")).unwrap();
    let layers = fkd["layers"].as_array().unwrap();
    assert_eq!(layers.len(), 3);
    // Layout v2: 60 past-state floats, 20 of the next controls, 20 of the past controls.
    assert_eq!((layers[0]["inputs"].as_u64(), layers[2]["outputs"].as_u64()), (Some(100), Some(60)));
    assert_eq!(fkd["in_std"].as_array().unwrap().len(), 100);
    let ikd: serde_json::Value = serde_json::from_str(&read(&a, "ikd_weights.json")).unwrap();
    assert_eq!(ikd["layers"][0]["inputs"].as_u64(), Some(120));

    let s: serde_json::Value = serde_json::from_str(&read(&a, "summary.json")).unwrap();
    let d = &s["data"];
    assert!(d["train_windows"].as_u64().unwrap() > 1000 && d["val_windows"].as_u64().unwrap() > 100, "{d}");
    assert!((d["hours_read"].as_f64().unwrap() - 2.0 / 60.0).abs() < 0.002, "{d}");
    for m in ["fkd", "ikd"] {
        let e = s[m]["epochs"].as_array().unwrap();
        assert_eq!(e.len(), 4);
        let first = e[0]["train_loss"].as_f64().unwrap();
        let last = e[3]["train_loss"].as_f64().unwrap();
        assert!(last < first, "{m}: loss {first} -> {last}");
        assert!(s[m]["samples_per_s"].as_f64().unwrap() > 0.0);
    }
    let v = s["validation"].as_array().unwrap();
    let bands: Vec<&str> = v.iter().map(|b| b["band"].as_str().unwrap()).collect();
    assert_eq!(
        bands,
        ["all", "< 1.5 m/s", "1.5-2.5 m/s", "> 2.5 m/s", "< 4 m/s²", "4-7 m/s²", "> 7 m/s²", "reversing"]
    );
    let share: f64 = d["lateral_share"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).sum();
    assert!((share - 1.0).abs() < 1e-9, "the lateral-acceleration shares of the data add up to 1: {d}");
    let h = v[0]["fkd"].as_array().unwrap();
    assert_eq!(h.iter().map(|h| h["horizon_s"].as_f64().unwrap()).collect::<Vec<_>>(), [0.5, 1.0, 2.0, 3.0]);
    assert!(h.iter().all(|h| h["pos_median_m"].as_f64().unwrap().is_finite()));

    // --fkd-only into b (which holds ob's IKD): the same FKD, and no IKD left from the earlier run.
    let of = train(&[&rec], &b, &[&tiny[..], &["--fkd-only"]].concat());
    assert!(of.status.success(), "{}", stderr(&of));
    assert_eq!(read(&a, "fkd_weights.json"), read(&b, "fkd_weights.json"), "--fkd-only trains the same FKD");
    assert!(b.join("fkd.onnx").exists() && !b.join("ikd.onnx").exists() && !b.join("ikd_weights.json").exists());
    let s: serde_json::Value = serde_json::from_str(&read(&b, "summary.json")).unwrap();
    assert!(s["ikd"].is_null() && s["fkd"]["epochs"].as_array().unwrap().len() == 4, "{}", s["ikd"]);

    // --init: fine-tuning a's FKD (layout, prior, size and normalization from the model) starts where a ended.
    let c = temp_path("train_c");
    let init = a.join("fkd.onnx");
    let oc = train(
        &[&rec],
        &c,
        &["--init", init.to_str().unwrap(), "--init-epochs", "2", "--segment-s", "15", "--fkd-only", "--quiet"],
    );
    assert!(oc.status.success(), "{}", stderr(&oc));
    let sc: serde_json::Value = serde_json::from_str(&read(&c, "summary.json")).unwrap();
    let sa: serde_json::Value = serde_json::from_str(&read(&a, "summary.json")).unwrap();
    assert_eq!(sc["train_config"]["init"].as_str(), init.to_str(), "the summary names the model it started from");
    let (ec, ea) = (sc["fkd"]["epochs"].as_array().unwrap(), sa["fkd"]["epochs"].as_array().unwrap());
    assert_eq!(ec.len(), 2);
    assert!(
        ec[0]["val_loss"].as_f64().unwrap() < ea[0]["val_loss"].as_f64().unwrap(),
        "fine-tuning starts from the trained model: {ec:?} vs {ea:?}"
    );
    let fc: serde_json::Value = serde_json::from_str(&read(&c, "fkd_weights.json")).unwrap();
    assert_eq!((&fc["in_mean"], &fc["prior"]), (&fkd["in_mean"], &fkd["prior"]), "its normalization and prior kept");
    let bad = train(&[&rec], &c, &["--init", init.to_str().unwrap(), "--layout", "v1", "--quiet"]);
    assert!(
        !bad.status.success() && stderr(&bad).contains("100") && stderr(&bad).contains("layout V1"),
        "{}",
        stderr(&bad)
    );
    let bad = train(&[&rec], &c, &["--init", rec.to_str().unwrap(), "--quiet"]);
    assert!(
        !bad.status.success() && stderr(&bad).contains(&format!("cannot read the weights of {}", rec.display())),
        "{}",
        stderr(&bad)
    );

    // fkd-export --blend: halfway between a's FKD and its fine-tuned version c, a model of the same contract;
    // an FKD and an IKD (another size and normalization) are refused, the error naming what differs.
    let blended = c.join("blend.onnx");
    let blend = |to: &Path, out: &Path| {
        let mut cmd = Command::new(bin("fkd-export"));
        cmd.arg("--blend").arg(&init).arg(to).arg("--out").arg(out).output().unwrap()
    };
    let ob = blend(&c.join("fkd.onnx"), &blended);
    assert!(ob.status.success(), "{}", stderr(&ob));
    let wb = fkd_learn::onnx_export::read_onnx(&blended).unwrap();
    let (wa, wc) = (
        fkd_learn::onnx_export::read_onnx(&init).unwrap(),
        fkd_learn::onnx_export::read_onnx(c.join("fkd.onnx")).unwrap(),
    );
    let (x, y, z) = (wa.layers[0].weight[7], wc.layers[0].weight[7], wb.layers[0].weight[7]);
    assert!(x != y && (z - (x + y) / 2.0).abs() < 1e-6, "{x} {y} {z}");
    assert!(OnnxFkd::load(&blended).is_ok(), "the blend loads as an FKD");
    let meta = fkd_learn::onnx_export::read_onnx_with_metadata(&blended).unwrap().1;
    assert!(meta.iter().any(|(k, v)| k == "blend" && v.contains("\"alpha\":0.5")), "{meta:?}");
    let bad = blend(&a.join("ikd.onnx"), &c.join("bad.onnx"));
    assert!(!bad.status.success() && stderr(&bad).contains("differ in size"), "{}", stderr(&bad));

    // An ensemble: a member from another initialization on the same split (--init-seed), the two written as
    // one model (fkd-export --ensemble), fine-tuned member by member (--init), blended member by member, and
    // rewritten from its JSON (fkd-export --dir).
    let e = temp_path("train_e");
    let oe = train(&[&rec], &e, &[&tiny[..], &["--init-seed", "1", "--fkd-only"]].concat());
    assert!(oe.status.success(), "{}", stderr(&oe));
    let fe: serde_json::Value = serde_json::from_str(&read(&e, "fkd_weights.json")).unwrap();
    assert_eq!(fe["in_mean"], fkd["in_mean"], "the same split, so the same normalization");
    assert_ne!(fe["layers"], fkd["layers"], "another initialization");
    let se: serde_json::Value = serde_json::from_str(&read(&e, "summary.json")).unwrap();
    assert_eq!(se["data"]["val_windows"], sa["data"]["val_windows"], "the same validation windows");
    let ens = e.join("ensemble.onnx");
    let ox = Command::new(bin("fkd-export"))
        .arg("--ensemble")
        .arg(&init)
        .arg(e.join("fkd.onnx"))
        .arg("--out")
        .arg(&ens)
        .output()
        .unwrap();
    assert!(ox.status.success(), "{}", stderr(&ox));
    assert!(OnnxFkd::load(&ens).is_ok(), "the ensemble loads as an FKD");
    let members = |p: &Path| fkd_learn::onnx_export::read_members_onnx(p).unwrap().0;
    assert_eq!(members(&ens).len(), 2);
    let f = temp_path("train_f");
    let of = train(
        &[&rec],
        &f,
        &["--init", ens.to_str().unwrap(), "--init-epochs", "2", "--segment-s", "15", "--fkd-only", "--quiet"],
    );
    assert!(of.status.success(), "{}", stderr(&of));
    let (before, after) = (members(&ens), members(&f.join("fkd.onnx")));
    assert_eq!(after.len(), 2, "a fine-tuned ensemble is an ensemble");
    for k in 0..2 {
        assert_eq!(after[k].in_mean, before[k].in_mean, "member {k} keeps its normalization");
        assert_ne!(after[k].layers[0].weight, before[k].layers[0].weight, "member {k} was fine-tuned");
    }
    // The members are fine-tuned side by side, each as it would be alone: member 1 is, to the bit, its own
    // model fine-tuned alone with its batch order (the training seed + 1).
    let g = temp_path("train_g");
    let og = train(
        &[&rec],
        &g,
        &[
            "--init",
            e.join("fkd.onnx").to_str().unwrap(),
            "--init-seed",
            "1",
            "--init-epochs",
            "2",
            "--segment-s",
            "15",
            "--fkd-only",
            "--quiet",
        ],
    );
    assert!(og.status.success(), "{}", stderr(&og));
    let alone = members(&g.join("fkd.onnx"));
    assert_eq!(alone.len(), 1);
    for (l, (a1, b1)) in alone[0].layers.iter().zip(&after[1].layers).enumerate() {
        assert!(a1.weight == b1.weight && a1.bias == b1.bias, "member 1's layer {l} differs from it fine-tuned alone");
    }
    let sf: serde_json::Value = serde_json::from_str(&read(&f, "summary.json")).unwrap();
    assert_eq!(sf["ensemble_members"].as_u64(), Some(2));
    let fb = f.join("blend.onnx");
    let obf = Command::new(bin("fkd-export"))
        .arg("--blend")
        .arg(&ens)
        .arg(f.join("fkd.onnx"))
        .arg("--out")
        .arg(&fb)
        .output()
        .unwrap();
    assert!(obf.status.success(), "{}", stderr(&obf));
    let wb = members(&fb);
    assert!(
        (wb[1].layers[0].weight[7] - (before[1].layers[0].weight[7] + after[1].layers[0].weight[7]) / 2.0).abs() < 1e-6
    );
    let bad =
        Command::new(bin("fkd-export")).arg("--blend").arg(&init).arg(&ens).arg("--out").arg(&fb).output().unwrap();
    assert!(!bad.status.success() && stderr(&bad).contains("1 and 2 networks"), "{}", stderr(&bad));
    std::fs::remove_file(f.join("fkd.onnx")).unwrap();
    let od = Command::new(bin("fkd-export")).arg("--dir").arg(&f).output().unwrap();
    assert!(od.status.success(), "{}", stderr(&od));
    assert_eq!(members(&f.join("fkd.onnx")), after, "fkd-export --dir rewrites the ensemble");
    let bad =
        Command::new(bin("fkd-export")).arg("--ensemble").arg(&ens).arg(&init).arg("--out").arg(&fb).output().unwrap();
    assert!(!bad.status.success() && stderr(&bad).contains("already an ensemble"), "{}", stderr(&bad));
    // --member: one member as a model of its own.
    let one = f.join("member1.onnx");
    let om = Command::new(bin("fkd-export")).args(["--member", "1"]).arg(&ens).arg("--out").arg(&one).output().unwrap();
    assert!(om.status.success(), "{}", stderr(&om));
    assert_eq!(members(&one), vec![before[1].clone()]);
    assert!(OnnxFkd::load(&one).is_ok());
    let bad =
        Command::new(bin("fkd-export")).args(["--member", "2"]).arg(&ens).arg("--out").arg(&one).output().unwrap();
    assert!(!bad.status.success() && stderr(&bad).contains("from 0 to 1"), "{}", stderr(&bad));

    exported_models_match_candle_on_the_validation_windows(&rec, &a);
    for p in [&rec, &a, &b, &c, &e, &f] {
        let _ = std::fs::remove_dir_all(p);
        let _ = std::fs::remove_file(p);
    }
}

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// The files fkd-train exported from its own training run: the ONNX checker passes them, ort computes what
/// candle computes (max abs difference <= 1e-4) on every validation window's FKD and IKD input, and
/// fkd-evaluate evaluates them.
fn exported_models_match_candle_on_the_validation_windows(rec: &Path, dir: &Path) {
    let python = repo_root().join(".venv/bin/python3");
    assert!(python.is_file(), "this test needs {} with `onnx`: run scripts/setup", python.display());
    // fkd-train's default FKD: layout v2 (with the past controls) and the unicycle prior (in the graph, so
    // ort below computes it as candle does).
    for (m, layout) in [("fkd.onnx", "optim-fkd/fkd-v2"), ("ikd.onnx", "optim-fkd/ikd-v1")] {
        let o =
            Command::new(&python).arg(repo_root().join("learn/tests/onnx_check.py")).arg(dir.join(m)).output().unwrap();
        let so = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success(), "onnx checker on {m}: {so}{}", stderr(&o));
        assert!(so.contains(&format!("layout={layout}")) && so.contains("training_seconds="), "{so}");
        assert_eq!(so.contains("prior=unicycle"), m == "fkd.onnx", "{m}: {so}");
    }

    let weights =
        |f: &str| -> MlpWeights { serde_json::from_str(&std::fs::read_to_string(dir.join(f)).unwrap()).unwrap() };
    let dev = Device::Cpu;
    let (fkd_c, ikd_c) = (
        Mlp::from_weights(&weights("fkd_weights.json"), &dev).unwrap(),
        Mlp::from_weights(&weights("ikd_weights.json"), &dev).unwrap(),
    );
    let mut fkd = OnnxFkd::load(dir.join("fkd.onnx")).unwrap();
    let mut ikd = OnnxIkd::load(dir.join("ikd.onnx")).unwrap();
    // The split fkd-train used (the same flags as `tiny`).
    let ds = Dataset::from_recordings(&[rec.to_path_buf()], DatasetConfig { segment_s: 15.0, ..Default::default() })
        .unwrap();
    let n = ds.val_windows.len();
    assert!(n > 100, "{n} validation windows");
    // The layout fkd-train chose (its default): the rows are as wide as the model's input.
    let fw = fkd.layout().inputs();
    assert_eq!(fkd_c.inputs(), fw);
    let (mut xf, mut xi) = (vec![0f32; n * fw], vec![0f32; n * IKD_IN]);
    for i in 0..n {
        let w = ds.val_window(i);
        features::fkd_input(&w.history, &w.past, &w.controls[..CHUNK], &mut xf[i * fw..(i + 1) * fw]);
        features::ikd_input(&w.history, &w.future[..CHUNK], &mut xi[i * IKD_IN..(i + 1) * IKD_IN]);
    }
    let candle = |mlp: &Mlp, x: &[f32], width: usize| -> Vec<f32> {
        let t = Tensor::from_slice(x, (x.len() / width, width), &dev).unwrap();
        mlp.predict(&t).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    let max_diff = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    let (yf, yi) = (candle(&fkd_c, &xf, fw), candle(&ikd_c, &xi, IKD_IN));
    let of = fkd.forward_rows(&xf).unwrap().to_vec();
    let oi = ikd.forward_rows(&xi).unwrap().to_vec();
    assert_eq!((of.len(), oi.len()), (n * FKD_OUT, n * IKD_OUT));
    let (df, di) = (max_diff(&of, &yf), max_diff(&oi, &yi));
    println!(
        "{n} validation windows: max |ort - candle| FKD {df:e}, IKD {di:e}; first outputs ort {:?} candle {:?}",
        &of[..3],
        &yf[..3]
    );
    assert!(df <= 1e-4 && di <= 1e-4, "ort vs candle: FKD {df}, IKD {di}");
    assert!(yf.iter().any(|v| v.abs() > 1e-3), "a model that outputs zeros proves nothing");

    let eval = dir.join("eval");
    let o = Command::new(bin("fkd-evaluate"))
        .arg("--model")
        .arg(dir.join("fkd.onnx"))
        .arg("--data")
        .arg(rec)
        .arg("--out")
        .arg(&eval)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(eval.join("evaluation.json")).unwrap()).unwrap();
    assert_eq!(e["validation_windows"].as_u64(), Some(n as u64), "fkd-evaluate used the training split");
    let models: Vec<&str> =
        e["bands"][0]["models"].as_array().unwrap().iter().map(|m| m["model"].as_str().unwrap()).collect();
    assert_eq!(models.len(), 3);
    assert!(models.contains(&"kinematic bicycle") && models.contains(&"constant velocity"), "{models:?}");
    assert!(std::fs::read_to_string(eval.join("evaluation.md")).unwrap().contains("| all |"));
}

#[test]
fn help_and_errors_name_what_is_wrong() {
    let h = Command::new(bin("fkd-train")).arg("--help").output().unwrap();
    assert!(h.status.success());
    let text = String::from_utf8_lossy(&h.stdout);
    for flag in ["--data", "--out", "--epochs", "--seed", "--hidden", "--layers", "--lr", "--init"] {
        assert!(text.contains(flag), "--help lacks {flag}: {text}");
    }

    let out = temp_path("train_err");
    let none = Command::new(bin("fkd-train")).arg("--out").arg(&out).output().unwrap();
    assert!(!none.status.success());
    assert!(stderr(&none).contains("--data"), "{}", stderr(&none));

    let junk = temp_path("junk.fkdlog");
    std::fs::write(&junk, "this is not a recording").unwrap();
    let o = train(&[&junk], &out, &["--quiet"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("not an Optim-FKD recording") && stderr(&o).contains(junk.to_str().unwrap()));

    let missing = temp_path("missing.fkdlog");
    let o = train(&[&missing], &out, &["--quiet"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains(missing.to_str().unwrap()), "{}", stderr(&o));

    // 3 s of driving: shorter than one window (3.45 s).
    let short = temp_path("short.fkdlog");
    let st = Command::new(bin("fkd-collect-fast"))
        .args(["--minutes", "0.05", "--out", short.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", stderr(&st));
    let o = train(&[&short], &out, &["--quiet"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("too little data"), "{}", stderr(&o));

    let o = train(&[&short], &out, &["--epochs", "0"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("epochs 0"), "{}", stderr(&o));
    assert!(!out.join("summary.json").exists());
    for p in [&junk, &short] {
        let _ = std::fs::remove_file(p);
    }
    let _ = std::fs::remove_dir_all(&out);
}
