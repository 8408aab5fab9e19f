//! Bad input for path CSV files (issue 12): random text, NaN and infinity, duplicate points, 0 to 2 points,
//! huge coordinates, wrong column counts, bad steps. Every bad file must be a typed `PathError` naming the
//! file (and the line where there is one); a path that parses must be well formed (finite, at most
//! `MAX_PATH_POINTS`); nothing may panic or allocate without bound. Seeded: the same cases on every run.

use fkd_common::geometry::{Path, PathError, MAX_PATH_POINTS};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};

fn config(cases: u32) -> Config {
    Config { cases, rng_seed: RngSeed::Fixed(0x_9a_7_12), failure_persistence: None, ..Config::default() }
}

const NAME: &str = "fuzz.csv";

/// Parses and checks the result: an error names the file (and the line), a path is well formed.
fn check(text: &str, step: f64) -> Result<Option<Path>, TestCaseError> {
    match Path::parse(text, NAME, step) {
        Ok(p) => {
            prop_assert!(p.len() >= 2 && p.len() <= MAX_PATH_POINTS + 1, "{} points", p.len());
            prop_assert!(p.length.is_finite() && p.length > 0.0, "length {}", p.length);
            for v in [&p.x, &p.y, &p.s, &p.heading] {
                prop_assert_eq!(v.len(), p.len());
                prop_assert!(v.iter().all(|x| x.is_finite()), "a non-finite value in a parsed path");
            }
            prop_assert_eq!(p.curvature.len(), p.len());
            let _ = p.at(p.length * 0.37);
            Ok(Some(p))
        }
        Err(e) => {
            let msg = e.to_string();
            prop_assert!(msg.starts_with(NAME), "{msg}");
            if let PathError::Line { line, .. } = e {
                prop_assert!(line >= 1 && line <= text.lines().count(), "line {line} of {}", text.lines().count());
                prop_assert!(msg.contains(&format!("line {line}")), "{msg}");
            }
            Ok(None)
        }
    }
}

fn arb_number() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => (-50.0f64..50.0).prop_map(|v| format!("{v:.3}")),
        1 => Just("nan".to_string()),
        1 => Just("inf".to_string()),
        1 => Just("-inf".to_string()),
        1 => Just("1e308".to_string()),
        1 => Just("-1e308".to_string()),
        1 => Just("1e400".to_string()),
        1 => Just("1e9".to_string()),
        1 => Just(String::new()),
        1 => Just("x".to_string()),
        1 => Just("0x10".to_string()),
        1 => any::<f64>().prop_map(|v| format!("{v:e}")),
    ]
}

fn arb_line() -> impl Strategy<Value = String> {
    prop_oneof![
        6 => proptest::collection::vec(arb_number(), 0..5).prop_map(|f| f.join(",")),
        1 => Just("x,y".to_string()),
        1 => Just("x,y,v".to_string()),
        1 => Just("# closed".to_string()),
        1 => Just("# a comment".to_string()),
        1 => Just(String::new()),
        1 => "[ -~]{0,30}",
    ]
}

fn arb_step() -> impl Strategy<Value = f64> {
    prop_oneof![
        8 => Just(0.05),
        1 => Just(0.0),
        1 => Just(-0.1),
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(1e-300),
        1 => 0.001f64..10.0,
    ]
}

proptest! {
    #![proptest_config(config(500))]

    #[test]
    fn random_lines_are_a_path_or_a_named_error(lines in proptest::collection::vec(arb_line(), 0..25), step in arb_step()) {
        check(&lines.join("\n"), step)?;
    }

    #[test]
    fn random_text_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..500)) {
        check(&String::from_utf8_lossy(&bytes), 0.05)?;
    }

    /// A valid path with one line damaged.
    #[test]
    fn a_valid_path_with_one_bad_line(n in 3usize..30, at in any::<prop::sample::Index>(), bad in arb_line(), closed in any::<bool>()) {
        let mut lines: Vec<String> = (0..n)
            .map(|k| {
                let a = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
                format!("{:.4},{:.4}", 3.0 * a.cos(), 3.0 * a.sin())
            })
            .collect();
        let i = at.index(n);
        lines[i] = bad.clone();
        if closed {
            lines.insert(0, "# closed".to_string());
        }
        check(&lines.join("\n"), 0.05)?;
    }

    /// Points a few at a time, duplicates included: too few and duplicates are named errors.
    #[test]
    fn few_and_duplicate_points(points in proptest::collection::vec((0i32..3, 0i32..3), 0..6)) {
        let text: Vec<String> = points.iter().map(|(x, y)| format!("{x},{y}")).collect();
        let text = text.join("\n");
        let r = check(&text, 0.1)?;
        if points.len() < 3 {
            prop_assert!(r.is_none(), "{} points parsed", points.len());
        }
        if points.windows(2).any(|w| w[0] == w[1]) {
            prop_assert!(r.is_none(), "duplicate points parsed: {text}");
        }
    }
}

#[test]
fn huge_coordinates_and_bad_steps_are_named_errors() {
    // 1e300 m at 5 cm would be 2e301 points.
    let e = Path::parse("0,0\n1e300,0\n1e300,1e300\n", "huge.csv", 0.05).unwrap_err();
    assert!(matches!(e, PathError::TooLong { .. }) && e.to_string().contains("huge.csv"), "{e}");
    // Differences of finite coordinates that overflow to infinity.
    let e = Path::parse("-1e308,0\n1e308,0\n1e308,1e308\n", "inf.csv", 0.05).unwrap_err();
    assert!(matches!(e, PathError::TooLong { .. }), "{e}");
    // 100 km at 5 cm: two million points, more than a path may have.
    let e = Path::parse("0,0\n50000,0\n50000,50000\n", "long.csv", 0.05).unwrap_err().to_string();
    assert!(e.contains("long.csv") && e.contains(&MAX_PATH_POINTS.to_string()), "{e}");
    for step in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let e = Path::parse("0,0\n1,0\n1,1\n", "step.csv", step).unwrap_err().to_string();
        assert!(e.contains("step.csv") && e.contains("step") && e.contains("positive finite"), "{e}");
    }
    let e = Path::parse("0,0\n1,0\n1,1\n", "tiny-step.csv", 1e-300).unwrap_err();
    assert!(matches!(e, PathError::TooLong { .. }), "{e}");
    assert!(Path::parse("", "empty.csv", 0.05).unwrap_err().to_string().contains("0 points"));
    assert!(Path::parse("1,2", "one.csv", 0.05).unwrap_err().to_string().contains("1 points"));
    let e = Path::parse("0,0\n1,0,2,3\n", "cols.csv", 0.05).unwrap_err().to_string();
    assert!(e.contains("cols.csv, line 2") && e.contains("4 fields"), "{e}");
}
