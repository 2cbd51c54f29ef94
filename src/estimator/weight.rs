//! The tether's weight learnt in flight. Pure; time is data.
//!
//! The fused estimate ([`crate::estimator::fused`]) holds the tether's mass per length `μ`
//! at the configured value, and a wrong `μ` biases every fused estimate: a user who never
//! weighed the tether (or whose tether took on water), or a tension sensor whose scale is
//! off, which the constraint cannot tell from a weight error (`w = μ g L` against `T`).
//! The redundancy that makes the fused estimate over-determined also says how wrong `μ`
//! is: a tether heavier than configured by a factor `e^δ` shifts the fit's normalised
//! residual by about `h δ` ([`WeightObservation`]), in the same direction on every sample,
//! while the sensor noise averages out.
//!
//! [`TetherWeight`] is a scalar Kalman filter on `x = ln(μ_true / μ_configured)`:
//!
//! * prior `x = 0` with std-dev `tether_linear_density_rel_sigma` (the consider
//!   parameter's σμ);
//! * a random walk of `DRIFT_PER_SQRT_S` per √s (a tether that takes on water);
//! * per fused sample the measurement `χ = h (x_true − x) + n` with `var n = R`,
//!   `R = max(1, CORRELATION_S / Δt)`: the samples' errors are correlated over seconds
//!   (the tether's swing, the gimbal's friction), so `CORRELATION_S` of samples count as
//!   one independent residual, whatever the rate;
//! * `x` bounded to `±ln 2` (a factor of two either way).
//!
//! The pipeline then solves with `μ e^x` and the filter's std-dev `√P` as the consider
//! parameter: the covariance holds what is still unknown of `μ`. Samples are used only
//! when fused (`|χ|` within the gate) and with the tension inside the winch's regulated
//! band (`low_tension_n ..= max_tension_n`): a winch that has lost the tether, or a drone
//! pulling against it, is not a weight. A time that goes backwards (a new flight) starts
//! from the prior again.

use crate::estimator::fused::{FusedParams, WeightObservation};

/// Correlation time of the fit residual's errors (s): five seconds of samples are one
/// independent observation of the weight. Chosen on the simulated training flights (5 s
/// the best of 1, 2 and 5 s there; docs/results/fused-estimator.md).
pub const CORRELATION_S: f64 = 5.0;
/// Random walk of `ln μ` (per √s): 0.005, i.e. 4 % in a minute.
pub const DRIFT_PER_SQRT_S: f64 = 0.005;
/// Bound of `|ln(μ / μ_configured)|`: a factor of two.
pub const MAX_LOG_SCALE: f64 = std::f64::consts::LN_2;
/// Longest interval between samples counted (s): a longer gap (no samples for a while)
/// adds this much drift and gives the next sample this much weight, no more.
const MAX_GAP_S: f64 = 1.0;

/// The filter's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TetherWeight {
    /// Whether it learns (`[estimator] learn_tether_weight`); off, it is the prior forever.
    enabled: bool,
    /// Prior std-dev of `ln μ` (σμ).
    prior_rel_sigma: f64,
    /// Estimate of `ln(μ_true / μ_configured)`.
    log_scale: f64,
    /// Its variance.
    var: f64,
    /// Time of the last sample seen (s).
    last_t_s: Option<f64>,
}

impl TetherWeight {
    /// The prior: the configured `μ`, known to `prior_rel_sigma`. A prior of 0 (the
    /// weight declared exact) is not learnt.
    pub fn new(enabled: bool, prior_rel_sigma: f64) -> Self {
        let prior_rel_sigma = prior_rel_sigma.max(0.0);
        Self {
            enabled: enabled && prior_rel_sigma > 0.0,
            prior_rel_sigma,
            log_scale: 0.0,
            var: prior_rel_sigma * prior_rel_sigma,
            last_t_s: None,
        }
    }

    /// Whether it learns (on, with a prior above 0).
    pub fn learns(&self) -> bool {
        self.enabled
    }

    /// `μ_estimated / μ_configured`.
    pub fn scale(&self) -> f64 {
        self.log_scale.exp()
    }

    /// Std-dev of `ln μ` now.
    pub fn rel_sigma(&self) -> f64 {
        self.var.sqrt()
    }

    /// The fused solve's parameters with the learnt `μ` and what is still unknown of it.
    pub fn fused_params(&self, configured: &FusedParams) -> FusedParams {
        if !self.enabled {
            return *configured;
        }
        FusedParams {
            linear_density_kg_m: configured.linear_density_kg_m * self.scale(),
            linear_density_rel_sigma: self.rel_sigma(),
            ..*configured
        }
    }

    /// Advances the clock to `t_s` (the drift); a time before the last one starts a new
    /// flight from the prior.
    pub fn advance(&mut self, t_s: f64) -> f64 {
        let dt = match self.last_t_s {
            Some(t0) if t_s < t0 => {
                *self = Self::new(self.enabled, self.prior_rel_sigma);
                0.0
            }
            Some(t0) => (t_s - t0).min(MAX_GAP_S),
            None => 0.0,
        };
        self.last_t_s = Some(t_s);
        if self.enabled && dt > 0.0 {
            self.var += DRIFT_PER_SQRT_S * DRIFT_PER_SQRT_S * dt;
        }
        dt
    }

    /// One fused sample at `t_s` (after [`Self::advance`] to it, which gave `dt_s`).
    pub fn observe(&mut self, dt_s: f64, o: &WeightObservation) {
        let (chi, h) = (o.residual_sigma, o.sensitivity);
        if !(self.enabled && chi.is_finite() && h.is_finite() && h != 0.0 && self.var > 0.0) {
            return;
        }
        // The first sample of a flight has no interval: as one at 50 Hz.
        let dt = if dt_s > 0.0 { dt_s } else { 0.02 };
        let r = (CORRELATION_S / dt).max(1.0);
        let s = h * h * self.var + r;
        let k = self.var * h / s;
        self.log_scale = (self.log_scale + k * chi).clamp(-MAX_LOG_SCALE, MAX_LOG_SCALE);
        self.var *= 1.0 - k * h;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(chi: f64, h: f64) -> WeightObservation {
        WeightObservation {
            residual_sigma: chi,
            sensitivity: h,
        }
    }

    #[test]
    fn a_consistent_bias_of_the_residual_is_learnt_as_the_weight_and_noise_is_not() {
        use rand::{Rng, SeedableRng};
        use rand_distr::StandardNormal;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        // A tether 30 % heavier than configured, h = 2, unit noise, 50 Hz for 300 s.
        let (truth, h) = (1.3f64.ln(), 2.0);
        let mut w = TetherWeight::new(true, 0.2);
        let mut exact = TetherWeight::new(true, 0.2);
        for k in 0..15_000 {
            let t = k as f64 * 0.02;
            let n: f64 = rng.sample(StandardNormal);
            let dt = w.advance(t);
            w.observe(dt, &obs(h * (truth - w.log_scale) + n, h));
            let dt = exact.advance(t);
            exact.observe(dt, &obs(h * (0.0 - exact.log_scale) + n, h));
        }
        // Within its own 2σ, which has come down from the prior's 0.2 to the drift's
        // equilibrium (√(q/I) with I = h²/CORRELATION_S per second: 0.075).
        let sd = w.rel_sigma();
        assert!(sd < 0.09, "{sd}");
        assert!(
            (w.scale().ln() - truth).abs() < 2.0 * sd,
            "{} ± {sd}",
            w.scale()
        );
        // Where the configured weight is right, noise moves it by its 2σ at most.
        assert!(
            exact.scale().ln().abs() < 2.0 * exact.rel_sigma(),
            "{}",
            exact.scale()
        );
        // Its parameters carry the learnt μ and what is left unknown of it.
        let base = FusedParams::default();
        let p = w.fused_params(&base);
        assert!((p.linear_density_kg_m / base.linear_density_kg_m - w.scale()).abs() < 1e-12);
        assert_eq!(p.linear_density_rel_sigma, w.rel_sigma());
    }

    #[test]
    fn off_it_is_the_configuration_and_a_new_flight_starts_from_the_prior() {
        let base = FusedParams::default();
        let mut off = TetherWeight::new(false, 0.2);
        for k in 0..100 {
            let dt = off.advance(k as f64 * 0.02);
            off.observe(dt, &obs(3.0, 2.0));
        }
        assert_eq!(off.fused_params(&base), base);
        // A weight declared exact (σμ = 0) is not learnt either.
        let mut exact = TetherWeight::new(true, 0.0);
        for k in 0..100 {
            let dt = exact.advance(k as f64 * 0.02);
            exact.observe(dt, &obs(3.0, 2.0));
        }
        assert_eq!(exact.fused_params(&base), base);
        let mut on = TetherWeight::new(true, 0.2);
        for k in 0..3000 {
            let dt = on.advance(k as f64 * 0.02);
            on.observe(dt, &obs(3.0, 2.0)); // far beyond any weight: bounded
        }
        assert!((on.scale() - 2.0).abs() < 1e-9, "{}", on.scale());
        on.advance(1.0); // time went back: a new flight
        assert_eq!(on.scale(), 1.0);
        assert_eq!(on.rel_sigma(), 0.2);
        // No information (h = 0, or a non-finite residual): unchanged.
        let before = on;
        on.observe(0.02, &obs(1.0, 0.0));
        on.observe(0.02, &obs(f64::NAN, 1.0));
        assert_eq!(on, before);
    }
}
