//! Configuration: one TOML file with a section per process.
//!
//! The built-in default is `config/default.toml` (compiled in, so a binary runs from anywhere). Users pass
//! override files (`--config FILE`, repeatable) that set only the keys they change; a key an override sets
//! must exist in the default, so a typo is an error rather than a silently ignored setting. Each crate reads
//! its own section into its own typed struct with [`ConfigFile::section`]; a missing key, a key of the wrong
//! type or an unknown key is an error naming the key, the file it came from and what was expected.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Deserialize;
use toml::{Table, Value};

/// The text of `config/default.toml`.
pub const DEFAULT_TOML: &str = include_str!("../../config/default.toml");
/// How the built-in default is named in messages.
pub const DEFAULT_ORIGIN: &str = "config/default.toml (built in)";

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {file}: {reason}")]
    Read { file: PathBuf, reason: String },
    #[error("config file {file} is not valid TOML: {reason}")]
    Syntax { file: String, reason: String },
    #[error("config file {file}: unknown key `{key}` (it is not in {DEFAULT_ORIGIN}; known keys here: {known})")]
    UnknownKey { file: String, key: String, known: String },
    #[error("config file {file}: key `{key}` must be a table like the default ([{key}] ...), found {found}")]
    NotATable { file: String, key: String, found: String },
    #[error("config file {file}: missing section [{section}]")]
    MissingSection { file: String, section: String },
    #[error("config file {file}: key `{key}`: {reason}")]
    Invalid { file: String, key: String, reason: String },
}

/// A merged configuration: the base file with every override applied, and where each key came from.
#[derive(Debug, Clone)]
pub struct ConfigFile {
    table: Table,
    base_origin: String,
    /// Dotted key → file that set it (overrides only).
    origins: BTreeMap<String, String>,
}

impl ConfigFile {
    /// The built-in default.
    pub fn builtin() -> Self {
        Self::parse(DEFAULT_TOML, DEFAULT_ORIGIN).expect("config/default.toml parses (tested)")
    }

    /// The built-in default with `overrides` applied in order.
    pub fn load(overrides: &[PathBuf]) -> Result<Self, ConfigError> {
        let mut cfg = Self::builtin();
        for path in overrides {
            cfg.apply_file(path)?;
        }
        Ok(cfg)
    }

    /// A complete configuration from text (`origin` names it in messages).
    pub fn parse(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let table: Table = text
            .parse()
            .map_err(|e: toml::de::Error| ConfigError::Syntax { file: origin.to_string(), reason: e.to_string() })?;
        Ok(Self { table, base_origin: origin.to_string(), origins: BTreeMap::new() })
    }

    /// Applies an override file.
    pub fn apply_file(&mut self, path: &Path) -> Result<(), ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError::Read { file: path.to_path_buf(), reason: e.to_string() })?;
        self.apply_str(&text, &path.display().to_string())
    }

    /// Applies override text (`origin` names it in messages).
    pub fn apply_str(&mut self, text: &str, origin: &str) -> Result<(), ConfigError> {
        let over: Table = text
            .parse()
            .map_err(|e: toml::de::Error| ConfigError::Syntax { file: origin.to_string(), reason: e.to_string() })?;
        merge(&mut self.table, over, "", origin, &mut self.origins)
    }

    /// Sets one dotted key (for command-line flags such as `--ipc-prefix`).
    pub fn set(&mut self, dotted: &str, value: Value, origin: &str) -> Result<(), ConfigError> {
        let mut over = Table::new();
        let mut parts: Vec<&str> = dotted.split('.').collect();
        let last = parts.pop().unwrap_or_default();
        let mut leaf = Table::new();
        leaf.insert(last.to_string(), value);
        let mut cur = leaf;
        while let Some(p) = parts.pop() {
            let mut t = Table::new();
            t.insert(p.to_string(), Value::Table(cur));
            cur = t;
        }
        over.extend(cur);
        merge(&mut self.table, over, "", origin, &mut self.origins)
    }

    /// Deserializes section `name` (a dotted path such as `sim` or `sim.tire`) into `T`.
    pub fn section<T: DeserializeOwned>(&self, name: &str) -> Result<T, ConfigError> {
        let mut value = Value::Table(self.table.clone());
        for part in name.split('.') {
            value = match value {
                Value::Table(mut t) => t.remove(part).ok_or_else(|| ConfigError::MissingSection {
                    file: self.base_origin.clone(),
                    section: name.to_string(),
                })?,
                _ => {
                    return Err(ConfigError::MissingSection {
                        file: self.base_origin.clone(),
                        section: name.to_string(),
                    })
                }
            };
        }
        let mut track = serde_path_to_error::Track::new();
        let de = serde_path_to_error::Deserializer::new(value, &mut track);
        T::deserialize(de).map_err(|e: toml::de::Error| {
            let inner = track.path().to_string();
            let mut key = if inner.is_empty() || inner == "?" || inner == "." {
                name.to_string()
            } else {
                format!("{name}.{inner}")
            };
            let msg = e.message().to_string();
            // serde reports a missing field at its parent: name the field itself.
            if let Some(field) = msg.strip_prefix("missing field `").and_then(|r| r.strip_suffix('`')) {
                key = format!("{key}.{field}");
            }
            let file = self.origin_of(&key);
            ConfigError::Invalid { file, key, reason: msg }
        })
    }

    /// The error for a value of `key` (dotted) that deserialized but is out of range, naming the file
    /// that set it.
    pub fn invalid(&self, key: &str, reason: impl Into<String>) -> ConfigError {
        ConfigError::Invalid { file: self.origin_of(key), key: key.to_string(), reason: reason.into() }
    }

    /// The file that set `key` (or the nearest table above it), else the base file.
    fn origin_of(&self, key: &str) -> String {
        let mut k = key;
        loop {
            if let Some(o) = self.origins.get(k) {
                return o.clone();
            }
            match k.rfind('.') {
                Some(i) => k = &k[..i],
                None => return self.base_origin.clone(),
            }
        }
    }

    /// `(section, key)` of every value (not table) of the merged configuration, sections dotted
    /// (`("sim.vehicle", "mu")`), in file order within each table.
    pub fn leaves(&self) -> Vec<(String, String)> {
        fn walk(prefix: &str, t: &Table, out: &mut Vec<(String, String)>) {
            for (k, v) in t {
                match v {
                    Value::Table(inner) => {
                        let p = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                        walk(&p, inner, out);
                    }
                    _ => out.push((prefix.to_string(), k.clone())),
                }
            }
        }
        let mut out = Vec::new();
        walk("", &self.table, &mut out);
        out
    }

    /// The merged configuration as TOML (recorded in log headers).
    pub fn to_toml(&self) -> String {
        toml::to_string(&self.table).unwrap_or_default()
    }
}

fn merge(
    base: &mut Table,
    over: Table,
    prefix: &str,
    origin: &str,
    origins: &mut BTreeMap<String, String>,
) -> Result<(), ConfigError> {
    for (k, v) in over {
        let dotted = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        let Some(slot) = base.get_mut(&k) else {
            let known: Vec<&str> = base.keys().map(|s| s.as_str()).collect();
            return Err(ConfigError::UnknownKey { file: origin.to_string(), key: dotted, known: known.join(", ") });
        };
        match (slot, v) {
            (Value::Table(bt), Value::Table(ot)) => merge(bt, ot, &dotted, origin, origins)?,
            (Value::Table(_), other) => {
                return Err(ConfigError::NotATable {
                    file: origin.to_string(),
                    key: dotted,
                    found: other.type_str().into(),
                })
            }
            (slot, v) => {
                *slot = v;
                origins.insert(dotted, origin.to_string());
            }
        }
    }
    Ok(())
}

/// `[ipc]`: shared-memory settings common to every process.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IpcConfig {
    /// Prefix of every service name (`<prefix>/state`, ...).
    pub prefix: String,
}

/// `[calibration]`: how commands map to the car's actuators (the executor's, teleop's and IKD's view of the
/// car; the simulator's true plant has its own values under `[sim]`).
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// Wheelbase L [m]: steering angle = atan(L * curvature).
    pub wheelbase_m: f64,
    /// ERPM = erpm_per_mps * v + erpm_offset.
    pub erpm_per_mps: f64,
    pub erpm_offset: f64,
    /// Servo position = servo_per_rad * steer + servo_offset, clipped to [servo_min, servo_max].
    pub servo_per_rad: f64,
    pub servo_offset: f64,
    pub servo_min: f64,
    pub servo_max: f64,
}

/// A `[calibration]` value that cannot describe a car (the maps would divide by zero, the steering limits
/// would be an empty or NaN range).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("calibration parameter `{key}` = {value}: expected {expected}")]
pub struct CalibrationError {
    pub key: &'static str,
    pub value: f64,
    pub expected: &'static str,
}

impl Calibration {
    /// Checks that every value is finite and the maps are invertible, with a servo range inside [0, 1].
    pub fn validate(&self) -> Result<(), CalibrationError> {
        let check = |key, value: f64, ok: bool, expected| {
            if value.is_finite() && ok {
                Ok(())
            } else {
                Err(CalibrationError { key, value, expected })
            }
        };
        check("calibration.wheelbase_m", self.wheelbase_m, self.wheelbase_m > 0.0, "a positive finite length")?;
        check("calibration.erpm_per_mps", self.erpm_per_mps, self.erpm_per_mps != 0.0, "a finite number, not 0")?;
        check("calibration.erpm_offset", self.erpm_offset, true, "a finite number")?;
        check("calibration.servo_per_rad", self.servo_per_rad, self.servo_per_rad != 0.0, "a finite number, not 0")?;
        check("calibration.servo_offset", self.servo_offset, true, "a finite number")?;
        check("calibration.servo_min", self.servo_min, (0.0..1.0).contains(&self.servo_min), "a number in [0, 1)")?;
        check(
            "calibration.servo_max",
            self.servo_max,
            self.servo_max > self.servo_min && self.servo_max <= 1.0,
            "a number above calibration.servo_min, at most 1",
        )?;
        check(
            "calibration.servo_offset",
            self.servo_offset,
            (self.servo_min..=self.servo_max).contains(&self.servo_offset),
            "a servo position in [servo_min, servo_max] (straight ahead must be reachable)",
        )?;
        // Found by fkd-fuzz: a servo range that steers past pi/2 made tan(max_steer) negative, and the random
        // teleop policy's clamp(-k, k) panicked.
        let max = self.max_steer();
        check(
            "calibration.servo_per_rad",
            self.servo_per_rad,
            max > 0.0 && max < std::f64::consts::FRAC_PI_2,
            "a servo map under which [servo_min, servo_max] steers less than pi/2 either way",
        )?;
        Ok(())
    }

    /// The steering angle [rad] that `servo` positions reach (inverse of the servo map).
    pub fn steer_for_servo(&self, servo: f64) -> f64 {
        (servo - self.servo_offset) / self.servo_per_rad
    }
    /// The servo position for steering angle `steer` (not clipped).
    pub fn servo_for_steer(&self, steer: f64) -> f64 {
        self.servo_per_rad * steer + self.servo_offset
    }
    /// The largest steering magnitude the servo range allows on both sides [rad].
    pub fn max_steer(&self) -> f64 {
        self.steer_for_servo(self.servo_min).abs().min(self.steer_for_servo(self.servo_max).abs())
    }
    pub fn erpm_for_speed(&self, v: f64) -> f64 {
        self.erpm_per_mps * v + self.erpm_offset
    }
    pub fn speed_for_erpm(&self, erpm: f64) -> f64 {
        (erpm - self.erpm_offset) / self.erpm_per_mps
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Demo {
        rate_hz: f64,
        name: String,
    }

    const BASE: &str = "[demo]\nrate_hz = 20.0\nname = \"a\"\n[other]\nx = 1\n";

    #[test]
    fn leaves_name_every_value_by_its_section() {
        let l = ConfigFile::builtin().leaves();
        assert!(l.contains(&("sim.vehicle".into(), "mu".into())) && l.contains(&("ipc".into(), "prefix".into())));
        assert!(l.iter().all(|(s, k)| !s.is_empty() && !k.is_empty()), "no top-level values");
        assert!(!l.iter().any(|(s, k)| s == "sim" && k == "vehicle"), "tables are walked, not listed");
    }

    #[test]
    fn default_config_parses_and_has_the_shared_sections() {
        let c = ConfigFile::builtin();
        let ipc: IpcConfig = c.section("ipc").unwrap();
        assert_eq!(ipc.prefix, "fkd");
        let cal: Calibration = c.section("calibration").unwrap();
        assert_eq!(cal.erpm_per_mps, 5356.0);
        assert!((cal.max_steer() - 0.45 / 0.9015).abs() < 1e-9);
        assert!((cal.steer_for_servo(cal.servo_for_steer(0.2)) - 0.2).abs() < 1e-12);
        cal.validate().unwrap();
        let bad = Calibration { wheelbase_m: -0.3, ..cal };
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("`calibration.wheelbase_m` = -0.3") && e.contains("positive"), "{e}");
        let bad = Calibration { servo_max: f64::NAN, ..cal };
        assert!(bad.validate().unwrap_err().to_string().contains("`calibration.servo_max` = NaN"));
    }

    #[test]
    fn override_changes_one_key_and_keeps_the_rest() {
        let mut c = ConfigFile::parse(BASE, "base.toml").unwrap();
        c.apply_str("[demo]\nrate_hz = 50.0\n", "over.toml").unwrap();
        let d: Demo = c.section("demo").unwrap();
        assert_eq!((d.rate_hz, d.name.as_str()), (50.0, "a"));
        c.set("demo.name", Value::String("b".into()), "--name").unwrap();
        assert_eq!(c.section::<Demo>("demo").unwrap().name, "b");
    }

    #[test]
    fn unknown_override_key_names_key_file_and_known_keys() {
        let mut c = ConfigFile::parse(BASE, "base.toml").unwrap();
        let e = c.apply_str("[demo]\nrate = 50.0\n", "over.toml").unwrap_err().to_string();
        assert!(e.contains("over.toml") && e.contains("`demo.rate`") && e.contains("rate_hz"), "{e}");
    }

    #[test]
    fn wrong_type_names_key_file_and_expectation() {
        let mut c = ConfigFile::parse(BASE, "base.toml").unwrap();
        c.apply_str("[demo]\nrate_hz = \"fast\"\n", "over.toml").unwrap();
        let e = c.section::<Demo>("demo").unwrap_err().to_string();
        assert!(e.contains("over.toml") && e.contains("`demo.rate_hz`") && e.contains("f64"), "{e}");
    }

    #[test]
    fn missing_key_names_key_and_file() {
        let c = ConfigFile::parse("[demo]\nrate_hz = 1.0\n", "partial.toml").unwrap();
        let e = c.section::<Demo>("demo").unwrap_err().to_string();
        assert!(e.contains("partial.toml") && e.contains("`demo.name`") && e.contains("missing"), "{e}");
        let e = c.section::<Demo>("nope").unwrap_err().to_string();
        assert!(e.contains("[nope]"), "{e}");
    }

    #[test]
    fn unknown_key_in_base_is_rejected_by_the_section() {
        let c = ConfigFile::parse("[demo]\nrate_hz = 1.0\nname = \"x\"\nextra = 2\n", "full.toml").unwrap();
        let e = c.section::<Demo>("demo").unwrap_err().to_string();
        assert!(e.contains("full.toml") && e.contains("extra"), "{e}");
    }

    #[test]
    fn syntax_error_and_missing_file_are_named() {
        let e = ConfigFile::parse("[demo\n", "bad.toml").unwrap_err().to_string();
        assert!(e.contains("bad.toml") && e.contains("not valid TOML"), "{e}");
        let e = ConfigFile::load(&[PathBuf::from("/nonexistent/x.toml")]).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/x.toml"), "{e}");
    }

    #[test]
    fn a_value_where_a_table_belongs_is_rejected() {
        let mut c = ConfigFile::parse(BASE, "base.toml").unwrap();
        let e = c.apply_str("demo = 3\n", "over.toml").unwrap_err().to_string();
        assert!(e.contains("`demo`") && e.contains("table"), "{e}");
    }
}
