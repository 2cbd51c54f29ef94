//! The GP as the pipeline's residual corrector: [`GpCorrector`] predicts the residual of
//! a catenary estimate ([`gp_input`]), gates it and hands the pipeline the correction and
//! the covariance that replaces the catenary's model-error term (`gp` module docs). It
//! declines (catenary-only) when the gate withholds everything or a value is not finite.
//! Loading one from a file, [`GpCorrector::load`], is in `load` with the other file reads.

use crate::estimator::pipeline::{Correction, CorrectionInput, ResidualCorrector};
use crate::gp::model::{input_vector, INPUT_DIM};
use crate::gp::predict::{Gate, GpModel};
use nalgebra::{Matrix3, Vector3};

/// The GP input vector of a catenary estimate: the paper's seven and the tether's rates
/// at the sample (a paper model ignores the rates).
pub fn gp_input(input: &CorrectionInput) -> [f64; INPUT_DIM] {
    input_vector(&input.position_m, &input.measurement, &input.rates)
}

/// The GP as the pipeline's [`ResidualCorrector`].
#[derive(Debug, Clone)]
pub struct GpCorrector {
    /// The loaded model.
    pub model: GpModel,
    /// The gate.
    pub gate: Gate,
    /// Use the model's calibration: the shrinkage of each input's coverage region and
    /// the covariance scale. `false`: `gate.shrinkage` everywhere and scale 1 (the
    /// uncalibrated GP, for comparisons).
    pub calibrated: bool,
}

impl GpCorrector {
    /// Wraps `model` with the thresholds of `gate` and the model's calibrated shrinkage
    /// (that of its best-covered region; [`ResidualCorrector::correct`] uses the region of
    /// each input).
    pub fn new(model: GpModel, gate: Gate) -> GpCorrector {
        let gate = Gate {
            shrinkage: model.shrinkage(),
            ..gate
        };
        GpCorrector {
            model,
            gate,
            calibrated: true,
        }
    }
}

impl ResidualCorrector for GpCorrector {
    fn rate_time_constant_s(&self) -> Option<f64> {
        Some(self.model.rate_time_constant_s())
    }

    fn correct(&self, input: &CorrectionInput) -> Option<Correction> {
        let x = gp_input(input);
        if x.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let p = self.model.predict(&x);
        if !(p.mean_m.iter().all(|v| v.is_finite()) && p.var_m2.iter().all(|v| v.is_finite())) {
            return None;
        }
        // The GP's noise variance is all the scatter of the training residuals it does not
        // explain, sensor noise included; the pipeline adds the sensor part itself.
        let noise = self.model.noise_var_m2();
        let learnt = self.model.gp_error().filter(|_| self.calibrated);
        let excess = match &learnt {
            // Calibrated: what the correction leaves, learnt per axis of the tether's
            // plane by tether length.
            Some(ce) => ce
                .residual
                .covariance_m2(&input.position_m, input.measurement.length_m),
            None => Matrix3::from_diagonal(&Vector3::from_fn(|j, _| {
                (noise[j] - input.sensor_cov_m2[(j, j)]).max(0.0)
            })),
        };
        // The shrinkage of the coverage region the input falls in (calibrated per region).
        let (gate, scale) = if self.calibrated {
            let gate = Gate {
                shrinkage: self.model.shrinkage_at(p.coverage),
                ..self.gate
            };
            (gate, self.model.covariance_scale())
        } else {
            (self.gate, 1.0)
        };
        let mut c = gate.apply_scaled(&p, &self.model.max_abs_residual_m(), &excess, scale);
        // And the applied correction's own error, a learnt share of it.
        if let Some(ce) = &learnt {
            c.added_cov_m2 += ce.of_correction_m2(&c.delta_m) * scale;
        }
        // Fully withheld: the catenary-only estimate with its own covariance (sensor noise
        // plus the model-error term) is the honest answer.
        (c.lambda > 0.0).then_some(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::model::{synthetic_model, GpError, KernelKind};
    use crate::gp::predict::Prediction;

    #[test]
    fn gravity_mismatch_refuses_and_shrinkage_scales_the_gate() {
        let mut f = synthetic_model(5, 3, KernelKind::Se);
        f.calibration.as_mut().unwrap().shrinkage = 0.5;
        let m = GpModel::from_file(f, "m.json").unwrap();
        assert!(m.check_gravity(9.81, "m.json").is_ok());
        assert!(m.check_gravity(9.78, "m.json").is_ok()); // equator
        let e = m.check_gravity(3.71, "m.json").unwrap_err();
        assert!(matches!(e, GpError::Gravity { .. }));
        let e = e.to_string();
        assert!(
            e.contains("trained at gravity 9.81") && e.contains("3.71") && e.contains("--gravity"),
            "{e}"
        );
        let c = GpCorrector::new(m, Gate::default());
        assert_eq!(c.gate.shrinkage, 0.5);
        let p = Prediction {
            mean_m: Vector3::new(0.1, 0.0, 0.0),
            var_m2: Vector3::zeros(),
            coverage: 0.0,
        };
        assert_eq!(c.gate.lambda(&p), 0.5);
    }
}
