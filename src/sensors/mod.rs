//! The raw inputs and their calibration: pure decoders of bytes and words, no I/O.
//! The tasks that read the devices live in `daemon::sources`.

pub mod adc;
pub mod calib;
pub mod fit;
pub mod mocap;
pub mod tms;
