//! The subcommands: one file each. The only modules that use clap and anyhow.

pub mod bench;
pub mod offline;
pub mod run;
pub mod sim;
pub mod sitl;
pub mod train;
