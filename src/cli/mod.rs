//! The subcommands, one file each: clap arguments and the command's work over the
//! library. The only modules that use clap and anyhow (the binary prints the error once).

pub mod bench;
pub mod calibrate;
pub mod check;
pub mod devices;
pub mod evaluate;
pub mod logging;
pub mod merge_gt;
pub mod progress;
pub mod replay;
pub mod run;
pub mod sim;
pub mod sitl;
pub mod solve;
pub mod train;
