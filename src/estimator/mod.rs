//! The pure estimation pipeline (no I/O, no clock: time is data): a [`pipeline::Sample`]
//! from the sensors, the closed-form catenary and its covariance ([`catenary`]), the
//! frames ([`frames`]), the tension-redundant estimate over all four measurements
//! ([`fused`]), the daemon's assembly of asynchronous readings into samples
//! ([`assembly`]), the [`pipeline::Pipeline`] that ties them together, and the stateful
//! [`consistency::Monitor`] that follows the pipeline in sample order and
//! grows the covariance or holds an estimate back when the measurements say the model
//! is failing ([`checks`] names its checks); before the pipeline it takes the chord's
//! azimuth from both tether ends ([`azimuth`]) and keeps the tether's rates ([`motion`])
//! for a motion-aware GP; after it, the drone's velocity from the estimates' positions
//! ([`velocity`]).

pub mod assembly;
pub mod azimuth;
pub mod catenary;
pub mod checks;
pub mod consistency;
pub mod frames;
pub mod fused;
pub mod mode;
pub mod motion;
pub mod pipeline;
pub mod plausibility;
pub mod scatter;
pub mod velocity;
pub mod weight;
