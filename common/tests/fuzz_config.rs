//! Bad input for the configuration (issue 12): random TOML-ish text, the default configuration with one value
//! replaced (a wrong type, NaN, infinity, a negative or huge number, an array, a table), unknown keys and
//! truncated files, both as a whole configuration (`ConfigFile::parse`) and as an override of the default
//! (`apply_str`). Every bad input must be a typed `ConfigError` naming the file, and the key where there is
//! one; nothing may panic. Seeded: the same cases on every run.

use fkd_common::config::{Calibration, ConfigError, ConfigFile, IpcConfig, DEFAULT_ORIGIN, DEFAULT_TOML};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};

fn config(cases: u32) -> Config {
    Config { cases, rng_seed: RngSeed::Fixed(0x_c0_4f_12), failure_persistence: None, ..Config::default() }
}

/// `(section, key)` of every value of the default configuration.
fn default_keys() -> Vec<(String, String)> {
    ConfigFile::builtin().leaves()
}

/// Values of every kind, most of them wrong somewhere.
fn arb_value() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("nan".to_string()),
        Just("-nan".to_string()),
        Just("inf".to_string()),
        Just("-inf".to_string()),
        Just("-1.0".to_string()),
        Just("-1".to_string()),
        Just("0".to_string()),
        Just("0.0".to_string()),
        Just("1e308".to_string()),
        Just("9223372036854775807".to_string()),
        Just("-9223372036854775808".to_string()),
        Just("true".to_string()),
        Just("\"fast\"".to_string()),
        Just("\"\"".to_string()),
        Just("[]".to_string()),
        Just("[1, 2, 3]".to_string()),
        Just("{}".to_string()),
        Just("{ a = 1 }".to_string()),
        Just("1979-05-27T07:32:00Z".to_string()),
        any::<i64>().prop_map(|v| v.to_string()),
        any::<f64>().prop_map(|v| format!("{v:?}")),
        "[a-z0-9_.\\-+\"\\[\\]{}=, ]{0,12}",
    ]
}

/// The sections this crate has types for; each must deserialize or name the key and the file.
fn check_sections(c: &ConfigFile, files: &[&str]) -> Result<(), TestCaseError> {
    // A calibration that deserializes is checked too: a bad value is named with its key.
    if let Ok(cal) = c.section::<Calibration>("calibration") {
        if let Err(e) = cal.validate() {
            prop_assert!(e.to_string().contains(&format!("`{}`", e.key)) && e.key.starts_with("calibration."), "{e}");
        }
    }
    for (section, result) in [
        ("calibration", c.section::<Calibration>("calibration").map(|_| ())),
        ("ipc", c.section::<IpcConfig>("ipc").map(|_| ())),
    ] {
        if let Err(e) = result {
            let msg = e.to_string();
            prop_assert!(files.iter().any(|f| msg.contains(f)), "{section}: the message names no file: {msg}");
            match &e {
                ConfigError::Invalid { key, .. } => {
                    prop_assert!(key.starts_with(section) && msg.contains(&format!("`{key}`")), "{msg}")
                }
                ConfigError::MissingSection { section: s, .. } => prop_assert!(msg.contains(s.as_str()), "{msg}"),
                other => prop_assert!(false, "unexpected error from a section: {other}"),
            }
        }
    }
    Ok(())
}

/// TOML-ish text: lines of section headers, keys, values, comments and stray punctuation.
fn arb_tomlish() -> impl Strategy<Value = String> {
    let line = prop_oneof![
        "\\[[a-z_.]{0,12}\\]?",
        "\\[\\[[a-z]{0,6}\\]\\]",
        ("[a-z_\"]{0,10}", arb_value()).prop_map(|(k, v)| format!("{k} = {v}")),
        "#[ -~]{0,20}",
        "[ -~]{0,30}",
        "\"\"\"[a-z\n]{0,10}",
        Just("calibration.wheelbase_m = 1".to_string()),
        Just("[calibration]".to_string()),
    ];
    proptest::collection::vec(line, 0..20).prop_map(|l| l.join("\n"))
}

proptest! {
    #![proptest_config(config(300))]

    /// Random text as a whole configuration and as an override: an error names the file; nothing panics.
    #[test]
    fn random_text_is_an_error_naming_the_file_or_a_config(text in arb_tomlish()) {
        match ConfigFile::parse(&text, "random.toml") {
            Ok(c) => check_sections(&c, &["random.toml"])?,
            Err(e) => prop_assert!(e.to_string().contains("random.toml"), "{e}"),
        }
        let mut c = ConfigFile::builtin();
        match c.apply_str(&text, "over.toml") {
            Ok(()) => check_sections(&c, &["over.toml", DEFAULT_ORIGIN])?,
            Err(e) => prop_assert!(e.to_string().contains("over.toml"), "{e}"),
        }
    }

    /// Random bytes (lossily as text): never a panic.
    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        let text = String::from_utf8_lossy(&bytes);
        if let Err(e) = ConfigFile::parse(&text, "bytes.toml") {
            prop_assert!(e.to_string().contains("bytes.toml"), "{e}");
        }
    }

    /// One value of the default replaced, as an override: accepted, or an error naming the key and the file.
    #[test]
    fn a_mutated_value_names_its_key_and_file(pick in any::<prop::sample::Index>(), value in arb_value()) {
        let keys = default_keys();
        let (section, key) = &keys[pick.index(keys.len())];
        let text = format!("[{section}]\n{key} = {value}\n");
        let mut c = ConfigFile::builtin();
        match c.apply_str(&text, "over.toml") {
            Ok(()) => {
                check_sections(&c, &["over.toml"])?;
                if section == "calibration" || section == "ipc" {
                    // A wrong type for a typed key is named with the key.
                    if let Err(e) = c.section::<Calibration>("calibration").map(|_| ()).and(c.section::<IpcConfig>("ipc").map(|_| ())) {
                        prop_assert!(e.to_string().contains(&format!("{section}.{key}")), "{e}");
                    }
                }
            }
            Err(e) => {
                let msg = e.to_string();
                prop_assert!(msg.contains("over.toml"), "{msg}");
                match e {
                    // `{ a = 1 }` is a table: its key `a` is not in the default.
                    ConfigError::UnknownKey { key: k, .. } => prop_assert!(k.starts_with(&format!("{section}.{key}.")), "{msg}"),
                    ConfigError::Syntax { .. } => {}
                    other => prop_assert!(false, "unexpected: {other}"),
                }
            }
        }
    }

    /// An unknown key anywhere is an error naming it and the file, with the keys that are known there.
    #[test]
    fn an_unknown_key_is_named(pick in any::<prop::sample::Index>(), extra in "[a-z][a-z_]{0,12}") {
        let keys = default_keys();
        let (section, key) = &keys[pick.index(keys.len())];
        let unknown = format!("{key}_{extra}x");
        let e = ConfigFile::builtin().apply_str(&format!("[{section}]\n{unknown} = 1\n"), "typo.toml").unwrap_err();
        let msg = e.to_string();
        prop_assert!(matches!(e, ConfigError::UnknownKey { .. }), "{msg}");
        prop_assert!(msg.contains("typo.toml") && msg.contains(&format!("`{section}.{unknown}`")) && msg.contains(key.as_str()), "{msg}");
    }

    /// The default cut anywhere: a syntax error naming the file, or a configuration whose sections are
    /// complete or name the missing key or section.
    #[test]
    fn a_truncated_default_is_an_error_or_names_what_is_missing(cut in 0usize..DEFAULT_TOML.len()) {
        let mut cut = cut;
        while !DEFAULT_TOML.is_char_boundary(cut) {
            cut -= 1;
        }
        match ConfigFile::parse(&DEFAULT_TOML[..cut], "cut.toml") {
            Ok(c) => check_sections(&c, &["cut.toml"])?,
            Err(e) => prop_assert!(matches!(e, ConfigError::Syntax { .. }) && e.to_string().contains("cut.toml"), "{e}"),
        }
    }
}
