//! Optim-FKD tools: teleoperation (`fkd-teleop`), recording (`fkd-record`), the latency monitor
//! (`fkd-monitor`), the live view for Foxglove (`fkd-viz`) and faster-than-real-time data collection
//! (`fkd-collect-fast`).

pub mod bench;
pub mod calibrate;
pub mod closed_loop;
pub mod eval;
pub mod export;
pub mod fuzz;
pub mod lockstep;
pub mod mcap_export;
pub mod metrics;
pub mod monitor;
pub mod taps;
pub mod teleop;
pub mod viz;
