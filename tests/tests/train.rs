//! fkd-train on a fast collection: a tiny model trains, lowers its loss, is reproducible, and writes what the
//! ONNX export reads; and its errors name what is wrong.

use std::path::Path;
use std::process::{Command, Output};

use fkd_e2e::{bin, temp_path};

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
    assert_eq!((layers[0]["inputs"].as_u64(), layers[2]["outputs"].as_u64()), (Some(80), Some(60)));
    assert_eq!(fkd["in_std"].as_array().unwrap().len(), 80);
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
    assert_eq!(v.len(), 4);
    assert_eq!(v[0]["band"], "all");
    let h = v[0]["fkd"].as_array().unwrap();
    assert_eq!(h.iter().map(|h| h["horizon_s"].as_f64().unwrap()).collect::<Vec<_>>(), [0.5, 1.0, 2.0, 3.0]);
    assert!(h.iter().all(|h| h["pos_median_m"].as_f64().unwrap().is_finite()));
    for p in [&rec, &a, &b] {
        let _ = std::fs::remove_dir_all(p);
        let _ = std::fs::remove_file(p);
    }
}

#[test]
fn help_and_errors_name_what_is_wrong() {
    let h = Command::new(bin("fkd-train")).arg("--help").output().unwrap();
    assert!(h.status.success());
    let text = String::from_utf8_lossy(&h.stdout);
    for flag in ["--data", "--out", "--epochs", "--seed", "--hidden", "--layers", "--lr"] {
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
