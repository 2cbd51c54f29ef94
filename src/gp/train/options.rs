//! What training takes ([`TrainOptions`]) and how it fails ([`TrainError`]).

use crate::gp::model::{GpError, InputKind, KernelKind, EARTH_GRAVITY_MPS2};
use crate::gp::predict::Gate;

/// Training failures.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The leave-one-flight-out calibration needs at least two flights.
    #[error("{flights} training flight(s), the leave-one-flight-out calibration needs at least 2")]
    TooFewFlights {
        /// Flights available.
        flights: usize,
    },
    /// The model of a calibration fold was invalid (a bug or a degenerate flight).
    #[error("calibration without flight {flight}: {source}")]
    Fold {
        /// The held-out flight.
        flight: String,
        /// Why its model was refused.
        source: GpError,
    },
    /// Fewer samples than inducing points (or none).
    #[error("{samples} training samples with ground truth, need at least {needed}")]
    TooFewSamples {
        /// Samples available.
        samples: usize,
        /// Samples needed.
        needed: usize,
    },
    /// The samples came from pipelines of different base estimators
    /// ([`crate::gp::train::TrainData::mixed_base_estimators`]).
    #[error("the training samples mix the residuals of two estimators (closed_form and fused): train on one")]
    MixedBaseEstimators,
    /// A factorisation failed even after raising the jitter.
    #[error("output {output}: {what} lost positive definiteness during training")]
    Numerical {
        /// Output axis.
        output: usize,
        /// Which matrix.
        what: &'static str,
    },
}

/// Training settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainOptions {
    /// Inducing points per output.
    pub inducing: usize,
    /// Adam steps.
    pub epochs: usize,
    /// Subsample size for the hyper-parameter fit.
    pub batch: usize,
    /// RNG seed (subsample, k-means++).
    pub seed: u64,
    /// Kernel family.
    pub kernel: KernelKind,
    /// Adam learning rate (log-parameters and normalised inducing inputs).
    pub learning_rate: f64,
    /// Jitter added to `K_uu` (normalised units²).
    pub jitter: f64,
    /// The gate the leave-one-flight-out calibration is computed with (its shrinkage is
    /// ignored: the calibration finds it).
    pub gate: Gate,
    /// Gravity of the training flights (m/s²), stored in the model.
    pub gravity_mps2: f64,
    /// The inputs the model takes (recorded in the file as its `input_names`).
    pub inputs: InputKind,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            inducing: 300,
            epochs: 300,
            batch: 5000,
            seed: 0,
            kernel: KernelKind::Matern52,
            learning_rate: 0.02,
            jitter: 1e-6,
            gate: Gate::default(),
            gravity_mps2: EARTH_GRAVITY_MPS2,
            inputs: InputKind::default(),
        }
    }
}
