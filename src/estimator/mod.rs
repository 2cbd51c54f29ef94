//! The pure estimation pipeline (no I/O, no clock: time is data): a [`pipeline::Sample`]
//! from the sensors, the closed-form catenary and its covariance ([`catenary`]), the
//! frames ([`frames`]), the daemon's assembly of asynchronous readings into samples
//! ([`assembly`]), and the [`pipeline::Pipeline`] that ties them together.

pub mod assembly;
pub mod catenary;
pub mod frames;
pub mod pipeline;
