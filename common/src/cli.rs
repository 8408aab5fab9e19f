//! What every binary of the system shares on its command line: configuration override files and the
//! service-name prefix, and the SIGINT/SIGTERM flag its loop watches.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use crate::config::{ConfigError, ConfigFile, IpcConfig};

/// `--config FILE...` and `--ipc-prefix PREFIX`, flattened into each binary's arguments.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct SystemArgs {
    /// Configuration override file (only the keys you change); may be given several times.
    #[arg(long = "config", value_name = "FILE")]
    pub configs: Vec<PathBuf>,
    /// Service-name prefix (overrides [ipc].prefix).
    #[arg(long, value_name = "PREFIX")]
    pub ipc_prefix: Option<String>,
}

impl SystemArgs {
    /// The merged configuration (built-in default + override files + `--ipc-prefix`) and the prefix.
    pub fn load(&self) -> Result<(ConfigFile, String), ConfigError> {
        let mut cfg = ConfigFile::load(&self.configs)?;
        if let Some(p) = &self.ipc_prefix {
            cfg.set("ipc.prefix", toml::Value::String(p.clone()), "--ipc-prefix")?;
        }
        let ipc: IpcConfig = cfg.section("ipc")?;
        Ok((cfg, ipc.prefix))
    }
}

/// A flag set by SIGINT or SIGTERM: the process's loop stops (the executor brakes first) and exits 0.
pub fn shutdown_flag() -> std::io::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop))?;
    }
    Ok(stop)
}

/// A pose on the command line: `X,Y,THETA` (metres, metres, radians), three finite numbers. The error names
/// the text and what was expected (the caller or clap adds the flag).
pub fn parse_pose(s: &str) -> Result<(f64, f64, f64), String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("`{s}`: expected X,Y,THETA (three numbers, metres and radians): {e}"))?;
    match v[..] {
        [x, y, t] if v.iter().all(|a| a.is_finite()) => Ok((x, y, t)),
        _ => Err(format!("`{s}`: expected X,Y,THETA (three finite numbers), got {} value(s)", v.len())),
    }
}

/// The end of every binary's `main`: an error is printed as `PROGRAM: error: ...` and the process exits 1.
pub fn exit_on_error(program: &str, result: Result<(), Box<dyn std::error::Error>>) {
    if let Err(e) = result {
        eprintln!("{program}: error: {e}");
        std::process::exit(1);
    }
}

#[cfg(test)]
mod tests {
    use super::parse_pose;

    #[test]
    fn poses_parse_and_bad_ones_name_the_text() {
        assert_eq!(parse_pose("-5, 0,4.5").unwrap(), (-5.0, 0.0, 4.5));
        let e = parse_pose("1,2").unwrap_err();
        assert!(e.contains("`1,2`") && e.contains("X,Y,THETA") && e.contains("got 2"), "{e}");
        assert!(parse_pose("1,x,2").unwrap_err().contains("three numbers"));
        assert!(parse_pose("1,inf,2").unwrap_err().contains("finite"));
    }
}
