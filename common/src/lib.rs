//! Optim-FKD shared crate: the message types every process exchanges, service names, configuration, the
//! clock, the VESC protocol codec.

pub mod cli;
pub mod clock;
pub mod config;
pub mod geometry;
pub mod ipc;
pub mod messages;
pub mod producer;
pub mod record;
pub mod vesc;

pub use messages::*;
