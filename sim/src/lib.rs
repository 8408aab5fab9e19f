//! Optim-FKD simulated car.
//!
//! - [`plant`]: the car's dynamics, stepped in simulated time (no IO, no clock);
//! - [`vesc_emu`]: the VESC firmware's side of the UART protocol, driving the plant;
//! - [`sensor`]: pose and twist measurements with latency and noise, as a tracking camera delivers them;
//! - [`report`]: steady-circle physics figures.
//!
//! The binary `fkd-sim` runs these in real time on a pseudo-terminal and iceoryx2; later crates step the
//! same cores in lockstep.

pub mod params;
pub mod plant;
pub mod report;

pub use params::SimParams;
pub use plant::Car;
pub mod pty;
pub mod sensor;
pub mod vesc_emu;
pub mod world;
