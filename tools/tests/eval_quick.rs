//! The experiment harness end to end, small: `fkd-eval follow` on the rounded rectangle at 2 m/s for one lap with the
//! cheap controllers (and Optim-FKD when the shipped model is there), and `fkd-eval connect`; the outputs
//! exist and their numbers are sane. What `scripts/experiments --quick` runs, smaller.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn out_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fkd_eval_{tag}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn eval(args: &[&str]) -> std::process::Output {
    let o = Command::new(env!("CARGO_BIN_EXE_fkd-eval")).current_dir(repo()).args(args).output().unwrap();
    assert!(o.status.success(), "fkd-eval {args:?}: {}", String::from_utf8_lossy(&o.stderr));
    o
}

/// `fkd-eval follow` with `controllers` on the rounded rectangle at 2 m/s for one lap into `out`, `extra` before
/// `--out` (what these tests drive).
fn follow_rr_one_lap(controllers: &str, extra: &[&str], out: &Path) -> std::process::Output {
    let head = ["follow", "--controllers", controllers, "--paths", "paths/rounded_rectangle.csv", "--speeds", "2.0"];
    eval(&[&head[..], &["--laps", "1"], extra, &["--out", out.to_str().unwrap()]].concat())
}

fn fkd_available() -> bool {
    repo().join("models/fkd.onnx").exists()
        && fkd_learn::onnx_model::OnnxFkd::load(repo().join("models/fkd.onnx")).is_ok()
}

#[test]
fn quick_follow_writes_every_lap_and_sane_metrics() {
    let out = out_dir("follow");
    let mut controllers = vec!["pure-pursuit", "ikd", "ikd-pursuit", "optim-bicycle"];
    if fkd_available() {
        controllers.push("optim-fkd");
    }
    follow_rr_one_lap(&controllers.join(","), &[], &out);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("follow.json")).unwrap()).unwrap();
    let runs = json["runs"].as_array().unwrap();
    assert_eq!(runs.len(), controllers.len());
    for (r, c) in runs.iter().zip(&controllers) {
        assert_eq!(r["controller"], *c);
        assert_eq!(r["status"], "ok", "{r}");
        let laps = r["laps"].as_array().unwrap();
        assert_eq!(laps.len(), 1);
        let h = r["mean"]["hausdorff_m"].as_f64().unwrap();
        let md = r["mean"]["mean_distance_m"].as_f64().unwrap();
        let t = r["mean"]["lap_time_s"].as_f64().unwrap();
        // Every controller follows the rounded rectangle at 2 m/s within 0.2 m; a lap of 21.42 m takes about 10.7 s.
        assert!(h > 0.0 && h < 0.2 && md > 0.0 && md <= h, "{c}: {r}");
        assert!((10.0..13.0).contains(&t), "{c}: lap time {t}");
        assert!(r["solve"]["count"].as_u64().unwrap() > 100, "{c}: {r}");
        assert!(r["solve"]["p50_ms"].as_f64().unwrap() <= r["solve"]["p99_ms"].as_f64().unwrap());
        let trace = out.join(format!("traces/follow/rounded_rectangle__{c}__2.csv"));
        let rows = std::fs::read_to_string(&trace).unwrap().lines().count();
        assert!(rows > 200, "{}: {rows} rows", trace.display());
    }
    let csv = std::fs::read_to_string(out.join("follow_laps.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + controllers.len());
    let md = std::fs::read_to_string(out.join("follow_summary.md")).unwrap();
    assert!(md.contains("**rounded_rectangle**") && controllers.iter().all(|c| md.contains(c)), "{md}");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_recorded_run_is_training_data() {
    // --record: the lockstep run's streams in fkd-record's format, as fkd-train reads them (on-policy data).
    let out = out_dir("record");
    let rec = out.join("rec");
    follow_rr_one_lap("pure-pursuit", &["--record", rec.to_str().unwrap()], &out);
    let file = rec.join("rounded_rectangle__pure-pursuit__2.fkdlog");
    let streams = fkd_learn::dataset::read_streams(&file).unwrap();
    // About 11 s of driving: 200 Hz estimates, 20 Hz actuations.
    assert!(streams.states.len() > 1500, "{} states", streams.states.len());
    assert!(streams.actuations.len() > 150, "{} actuations", streams.actuations.len());
    let top = streams.states.iter().map(|(_, s)| s.vx).fold(0.0, f64::max);
    assert!((1.8..2.5).contains(&top), "the recorded car drove at about 2 m/s: {top}");
    let trajectories = fkd_learn::dataset::resample(&streams, "rec", 0.05, 0.1);
    assert!(trajectories.iter().map(|t| t.len()).sum::<usize>() > 150, "resampled at tau");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn quick_connect_reaches_the_goal() {
    let out = out_dir("connect");
    let o = out.to_str().unwrap();
    eval(&["connect", "--controllers", "optim-bicycle,ikd", "--max-time", "15", "--out", o]);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("connect.json")).unwrap()).unwrap();
    let runs = json["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2);
    for r in runs {
        let c = r["controller"].as_str().unwrap();
        // The car moved off the start and came to the goal's side of the arena.
        assert!(r["peak_speed_mps"].as_f64().unwrap() > 0.5, "{c}: {r}");
        assert!(r["final_x"].as_f64().unwrap() < -3.0, "{c}: {r}");
        assert!(out.join(format!("traces/connect/{c}.csv")).exists());
    }
    // The IKD on the racing line arrives (the bicycle optimizer's arrival depends on its model error).
    let ikd = &runs[1];
    assert_eq!(ikd["method"], "racing line");
    assert_eq!(ikd["reached"], true, "{ikd}");
    assert!(ikd["time_to_goal_s"].as_f64().unwrap() > 1.0);
    assert!(std::fs::read_to_string(out.join("connect_summary.md")).unwrap().contains("time to goal"));
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn the_lead_sweep_writes_the_lead_it_chose_as_an_override_file_that_reproduces_its_run() {
    // fkd-eval lead with the bicycle optimizer (cheap) at three leads: a lead whose run does not complete, or that
    // steers harder than 1.2 times the smoothest lead, is never chosen; the best score among the others is, unless
    // the configured 0.075 s is within 2 % of it; and the chosen lead's override file drives that very run again.
    let out = out_dir("lead");
    let o = out.to_str().unwrap();
    let common = ["--paths", "paths/rounded_rectangle.csv", "--speeds", "2.0", "--out", o];
    // With the deployment check on the chosen lead's runs (a bound every completed run meets).
    let fit = ["--fit-hausdorff", "1.0", "--fit-paths", "paths/rounded_rectangle.csv"];
    let stdout =
        eval(&[&["lead", "--controller", "optim-bicycle", "--leads", "0.025,0.075,0.1"][..], &fit, &common].concat());
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("lead.json")).unwrap()).unwrap();
    let trials = json["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 3);
    assert_eq!(json["configured_epsilon_s"], 0.075);
    // The stability margin: a lead steering harder than 1.2 times the smoothest scored lead is not eligible.
    let hf_max = |t: &serde_json::Value| {
        t["runs"].as_array().unwrap().iter().map(|r| r["steer_hf_rms_radps"].as_f64().unwrap()).fold(0.0, f64::max)
    };
    let smoothest = trials.iter().filter(|t| !t["score_m"].is_null()).map(hf_max).fold(f64::INFINITY, f64::min);
    assert_eq!(json["max_steer_hf_ratio"], 1.2);
    let mut best: Option<(f64, f64)> = None;
    for t in trials {
        let runs = t["runs"].as_array().unwrap();
        assert_eq!(runs.len(), 1);
        let (e, ok) = (t["epsilon_s"].as_f64().unwrap(), runs[0]["status"] == "ok");
        assert_eq!(t["score_m"].is_null(), !ok, "{e}: a lead is scored when its run completed");
        let ratio = t["steer_hf_ratio"].as_f64().unwrap();
        assert!((ratio - hf_max(t) / smoothest).abs() < 1e-9, "{e}: {ratio}");
        if let Some(s) = t["score_m"].as_f64().filter(|_| ratio <= 1.2) {
            assert_eq!(Some(s), runs[0]["worst_hausdorff_m"].as_f64());
            best = Some(best.map_or((e, s), |b| if s < b.1 { (e, s) } else { b }));
        }
    }
    let (best_e, best_s) = best.expect("the smoothest lead that completes its lap is eligible");
    let configured = trials[1]["score_m"].as_f64().filter(|_| trials[1]["steer_hf_ratio"].as_f64() <= Some(1.2));
    let expect = if configured.is_some_and(|c| c <= best_s * 1.02) { 0.075 } else { best_e };
    let chosen = json["chosen_epsilon_s"].as_f64().unwrap();
    assert_eq!(chosen, expect, "{json}");
    assert!(String::from_utf8_lossy(&stdout.stdout).contains(&format!("lead {chosen} s")));
    let toml_text = std::fs::read_to_string(out.join("lead.toml")).unwrap();
    let t: toml::Value = toml::from_str(&toml_text).unwrap();
    assert_eq!(t["updater"]["epsilon_s"].as_float(), Some(chosen), "{toml_text}");
    let md = std::fs::read_to_string(out.join("lead.md")).unwrap();
    assert!(md.contains("**chosen**") && md.contains("configured"), "{md}");
    // The override file sets the lead: following with it gives the chosen trial's figure (lockstep, fixed latency).
    let again = out.join("again");
    follow_rr_one_lap("optim-bicycle", &["--config", out.join("lead.toml").to_str().unwrap()], &again);
    let f: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(again.join("follow.json")).unwrap()).unwrap();
    let trial = trials.iter().find(|t| t["epsilon_s"].as_f64() == Some(chosen)).unwrap();
    assert_eq!(f["runs"][0]["worst_hausdorff_m"], trial["runs"][0]["worst_hausdorff_m"]);
    // The check judged the chosen lead's run itself (not driven again), written as follow writes it.
    let c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("fitness.json")).unwrap()).unwrap();
    assert_eq!(c["runs"].as_array().unwrap().len(), 1);
    assert_eq!(c["runs"][0]["worst_hausdorff_m"], f["runs"][0]["worst_hausdorff_m"]);
    assert!(out.join("fitness_laps.csv").exists() && out.join("traces/fitness").is_dir());
    let verdict = std::fs::read_to_string(out.join("fitness_fitness.md")).unwrap();
    assert!(verdict.contains("**FIT TO DRIVE**") && verdict.contains(&format!("chosen lead {chosen} s")), "{verdict}");
    assert!(String::from_utf8_lossy(&stdout.stdout).contains("FIT TO DRIVE: 1 runs"));
    // A bound that run misses: not fit (status 3, the reason named), the lead still written.
    let strict = Command::new(env!("CARGO_BIN_EXE_fkd-eval"))
        .current_dir(repo())
        .args([&["lead", "--controller", "optim-bicycle", "--leads", &chosen.to_string()][..], &common].concat())
        .args(["--fit-hausdorff", "0.0001"])
        .output()
        .unwrap();
    assert_eq!(strict.status.code(), Some(3), "{}", String::from_utf8_lossy(&strict.stderr));
    let said = String::from_utf8_lossy(&strict.stdout);
    assert!(said.contains("NOT FIT TO DRIVE") && said.contains("(tracking)"), "{said}");
    assert!(out.join("lead.toml").exists());
    // A lead outside [0, 1] s, a stability margin below 1, or a check path the sweep does not drive, is refused
    // by name.
    let refusals: [(&[&str], &str); 3] = [
        (&["--leads", "0.05,-0.1"], "--leads: -0.1"),
        (&["--max-steer-hf-ratio", "0.5"], "--max-steer-hf-ratio 0.5: expected a ratio >= 1"),
        (&["--fit-hausdorff", "0.1", "--fit-paths", "paths/figure8.csv"], "--fit-paths paths/figure8.csv: not one of"),
    ];
    for (bad_args, says) in refusals {
        let bad = Command::new(env!("CARGO_BIN_EXE_fkd-eval"))
            .current_dir(repo())
            .args([&["lead", "--controller", "optim-bicycle"][..], bad_args, &common].concat())
            .output()
            .unwrap();
        assert!(!bad.status.success(), "{bad_args:?}");
        let err = String::from_utf8_lossy(&bad.stderr);
        assert!(err.contains(says), "{err}");
    }
    let _ = std::fs::remove_dir_all(&out);
}
