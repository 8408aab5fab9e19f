//! Bad model files (issue 12): a valid FKD model cut short, with bytes flipped, random bytes, and a valid
//! model with wrong metadata values, through `OnnxFkd::load` and `OnnxIkd::load`. Every bad file must be a
//! `ModelError::Load` naming the file and what is wrong; nothing may panic. A few deterministic cases: each
//! load starts an ONNX Runtime session. Needs ONNX Runtime like tests/onnx.rs (`scripts/setup`).

use std::path::{Path, PathBuf};

use fkd_learn::features::{FKD_IN, FKD_OUT, IKD_IN, IKD_OUT};
use fkd_learn::model::ModelError;
use fkd_learn::onnx_export::{export_onnx, random_mlp};
use fkd_learn::onnx_model::{fkd_metadata, ikd_metadata, runtime, OnnxFkd, OnnxIkd};
use rand::{Rng, SeedableRng};

fn need_ort() {
    if let Err(e) = runtime(None) {
        panic!("\n\nthis test needs ONNX Runtime and cannot find it:\n  {e}\n  => run `scripts/setup`\n");
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fkd-fuzz-onnx-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Loads `bytes` as FKD and as IKD: `Ok` (the bytes still meet the contract) or a load error naming the
/// file; returns the FKD error message, if any.
fn load_both(dir: &Path, name: &str, bytes: &[u8]) -> Option<String> {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    let check = |r: Result<(), ModelError>| -> Option<String> {
        match r {
            Ok(()) => None,
            Err(e @ ModelError::Load { .. }) => {
                let msg = e.to_string();
                assert!(msg.contains(name), "the error does not name the file: {msg}");
                Some(msg)
            }
            Err(e) => panic!("{name}: not a load error: {e}"),
        }
    };
    let fkd = check(OnnxFkd::load(&p).map(|_| ()));
    check(OnnxIkd::load(&p).map(|_| ()));
    fkd
}

#[test]
fn damaged_and_random_model_files_are_load_errors() {
    need_ort();
    let dir = temp_dir("damaged");
    let good = export_onnx(&random_mlp(&[FKD_IN, 16, FKD_OUT], 5), &fkd_metadata()).unwrap();
    assert!(load_both(&dir, "good.onnx", &good).is_none(), "the undamaged FKD model loads");
    let e = OnnxIkd::load(dir.join("good.onnx")).err().expect("an FKD model is not an IKD model").to_string();
    assert!(e.contains("good.onnx") && e.contains("wrong input shape"), "{e}");

    let mut rng = rand::rngs::StdRng::seed_from_u64(12);
    let n = good.len();
    // Cut short: at the start, inside the header, in the weights, just before the end.
    let mut errors = 0;
    for (k, cut) in [0, 1, 7, 40, n / 3, n / 2, n - 200, n - 1].into_iter().enumerate() {
        if let Some(msg) = load_both(&dir, &format!("cut{k}.onnx"), &good[..cut]) {
            errors += 1;
            println!("cut at {cut}: {msg}");
        }
    }
    assert_eq!(errors, 8, "every cut of the file is an error");
    // Bytes flipped: an error, or (a flipped weight) a model that still meets the contract.
    for k in 0..8 {
        let mut b = good.clone();
        for _ in 0..1 + k % 3 {
            let i = rng.random_range(0..n);
            b[i] ^= rng.random_range(1..=255u8);
        }
        if let Some(msg) = load_both(&dir, &format!("flip{k}.onnx"), &b) {
            println!("flip {k}: {msg}");
        }
    }
    // Random bytes, and random bytes behind a plausible first field.
    for (k, len) in [3usize, 100, 5000].into_iter().enumerate() {
        let mut b: Vec<u8> = (0..len).map(|_| rng.random()).collect();
        let msg = load_both(&dir, &format!("random{k}.onnx"), &b).expect("random bytes are not a model");
        assert!(msg.contains("not an ONNX file"), "{msg}");
        b[0] = 0x08; // field 1 (ir_version), varint
        b[1] = 0x08;
        load_both(&dir, &format!("random{k}b.onnx"), &b).expect("random bytes are not a model");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn wrong_metadata_values_are_named() {
    need_ort();
    let dir = temp_dir("metadata");
    let w = random_mlp(&[FKD_IN, 8, FKD_OUT], 3);
    let with = |key: &str, value: &str| -> Vec<(String, String)> {
        let mut md: Vec<(String, String)> = fkd_metadata().into_iter().filter(|(k, _)| k != key).collect();
        md.push((key.to_string(), value.to_string()));
        md
    };
    for (k, (key, value, want)) in [
        ("tau_s", "NaN", "`tau_s` is NaN, expected 0.05"),
        ("tau_s", "inf", "`tau_s` is inf, expected 0.05"),
        ("tau_s", "-0.05", "`tau_s` is -0.05, expected 0.05"),
        ("tau_s", "", "`tau_s` is \"\", not a number"),
        ("tau_s", "0.05 s", "`tau_s` is \"0.05 s\", not a number"),
        ("layout", "", "`layout` is \"\", expected \"optim-fkd/fkd-v1\""),
        ("layout", "OPTIM-FKD/FKD-V1", "`layout` is \"OPTIM-FKD/FKD-V1\""),
    ]
    .into_iter()
    .enumerate()
    {
        let name = format!("md{k}.onnx");
        let msg = load_both(&dir, &name, &export_onnx(&w, &with(key, value)).unwrap()).expect("wrong metadata");
        assert!(msg.contains(want), "{key} = {value:?}: {msg}");
    }
    // An IKD file with FKD metadata, and a valid IKD file.
    let ikd = random_mlp(&[IKD_IN, 8, IKD_OUT], 4);
    let p = dir.join("ikd-with-fkd-md.onnx");
    std::fs::write(&p, export_onnx(&ikd, &fkd_metadata()).unwrap()).unwrap();
    let e = OnnxIkd::load(&p).err().expect("FKD metadata on an IKD model").to_string();
    assert!(e.contains("ikd-with-fkd-md.onnx") && e.contains("wrong metadata: `layout`"), "{e}");
    std::fs::write(&p, export_onnx(&ikd, &ikd_metadata()).unwrap()).unwrap();
    OnnxIkd::load(&p).expect("a valid IKD model loads");
    std::fs::remove_dir_all(&dir).unwrap();
}
