//! stabilizer: learn a stabilizing feedback for an unknown, unstable
//! stochastic linear plant with the randomized SF and SP algorithms, offline
//! (Monte Carlo sweep) or live (a three-process iceoryx2 control loop).
//!
//! See ARCHITECTURE.md for the module map and its invariants.

pub mod algorithm;
pub mod bridge;
pub mod child;
pub mod cli;
pub mod clock;
pub mod config;
pub mod fallback;
pub mod family;
pub mod files;
pub mod latency;
pub mod launch;
pub mod learn;
pub mod math;
pub mod monitor;
pub mod outcome;
pub mod placement;
pub mod plant_api;
pub mod plots;
pub mod probe;
pub mod protocol;
pub mod remote;
pub mod replay;
pub mod report;
pub mod roles;
pub mod run_report;
pub mod settle;
pub mod sim;
pub mod sweep;
pub mod system;
pub mod transport;
pub mod wait;
