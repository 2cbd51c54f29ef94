//! The tension-redundant catenary: a constrained weighted least-squares estimate over all
//! four tether measurements `(βo, βd, L, T)` instead of the paper's three. Pure math: no
//! I/O, no clock.
//!
//! # Why it is over-determined
//!
//! A hanging chain has a constant horizontal tension `H = T cos βo`, and its parameter is
//! `a = H/(μ g)` (paper section III-A, `tan βd − tan βo = L/a`). Written without `tan`, the
//! tension vector at the drone is the base's plus the free tether's weight `w = μ g L`, so
//! the tension predicts the drone-side angle
//!
//! ```text
//! βd_T(βo, T, L) = atan2(T sin βo + μ g L, T cos βo)
//! ```
//!
//! and four measurements of three unknowns satisfy one constraint
//! `c(βo, βd, L, T) = βd − βd_T(βo, T, L) = 0`.
//!
//! # The estimate
//!
//! The measured `y = (βo, βd, L, T)` with the diagonal covariance
//! `Σ = diag(σβo², σβd², σL², (σT,rel·T)²)` is moved to the nearest point (in `Σ⁻¹`) on the
//! constraint: Gauss–Newton on the constrained least-squares problem
//! `min (y − x)ᵀ Σ⁻¹ (y − x)` s.t. `c(x) = 0`, iterated from `x₀ = y`:
//!
//! ```text
//! G = ∂c/∂x (xₖ),  s = G Σ Gᵀ,  xₖ₊₁ = y − Σ Gᵀ (c(xₖ) + G (y − xₖ)) / s
//! ```
//!
//! (the iterated Kalman update with a perfect measurement of `c`). Its covariance from the
//! same linearisation is `P = Σ − Σ Gᵀ G Σ / s`, which is then propagated through the
//! closed form's Jacobian at the fused angles, `J P Jᵀ`, with the closed form's across-track
//! term and its cap at `L²`. The position itself is the closed form
//! ([`catenary::position`]) at the fused `(βo, βd, L)`: one formula for both estimators.
//!
//! # Uncertain tether weight (a consider parameter)
//!
//! The constraint holds `μ g` fixed at the configured value, but a user rarely knows the
//! tether's weight exactly (the paper's 22 g/m is a nominal value; water, tape and
//! connectors add to it). With a relative std-dev `σμ` of `μ` the fused point moves, to
//! first order, by what the constraint's shift `c_μ δμ` moves it (the same Kalman update
//! with the constraint offset): `δx = −Σ Gᵀ c_μ δμ / s`, and `∂c/∂μ · μ = −(∂βd_T/∂w) w`
//! with `w = μ g L`. Its outer product is added to `P` (a "consider" column of the
//! linearisation: the estimate and `χ` are unchanged):
//!
//! ```text
//! P += k² (Σ Gᵀ)(Σ Gᵀ)ᵀ,   k = (∂βd_T/∂w) · w · σμ / s
//! ```
//!
//! It is large exactly where the position depends on the weight: long, shallow tethers
//! whose sag the tension path fixes; near vertical, or where the tension carries little
//! weight in the fit, it vanishes.
//!
//! # The health signal
//!
//! `χ = c(y)/√s` is the normalised residual of the over-determined fit, distributed like a
//! unit Gaussian when the measurements agree within their noise (the consistency monitor's
//! tension check gates the same quantity). When `|χ|` exceeds the gate the measurements
//! disagree beyond noise (stuck gimbal, snag, tension-sensor friction), the fusion would
//! average a wrong reading into the estimate, and the closed form is used instead: the
//! monitor's tension check then grows its covariance to cover the tension's estimate too.
//!
//! # When the closed form is used instead
//!
//! [`solve`] falls back to [`catenary::solve`] (and says why, [`Outcome`]) when there is no
//! tension reading, the residual is beyond the gate, the fused angles are no possible
//! chain, or the iteration does not settle. Near vertical, where the closed form needs a
//! second-order covariance, the fused estimate stays first order: its drone-side angle is
//! several times more precise than the measured one, and over that spread the position is
//! nearly linear (checked by Monte-Carlo down to a few degrees from vertical). A slack tether never gets here: the pipeline rejects it first
//! (`[estimator] min_tension_n`).

use crate::estimator::catenary::{
    self, cap_variances, nearest_possible, CatenaryError, SensorSigmas, Solution, SolveOptions,
    SolveStatus, TetherMeasurement,
};
use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

/// Which estimator turns a measurement into a position (`[estimator] solver`). A GP model
/// records the one whose residuals it learnt (`base_estimator` in the model file, the
/// same names).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Solver {
    /// The paper's closed form from `(βo, βd, L)` ([`catenary::solve`]).
    ClosedForm,
    /// The tension-redundant estimate over `(βo, βd, L, T)` ([`solve`]), falling back to
    /// the closed form where it does not apply. The default: 28 % lower RMSE on the
    /// simulated training flights, 15–20 % on held-out ones
    /// (`docs/results/fused-estimator.md`).
    #[default]
    Fused,
}

impl Solver {
    /// Its configuration name (`closed_form`, `fused`).
    pub fn as_str(&self) -> &'static str {
        match self {
            Solver::ClosedForm => "closed_form",
            Solver::Fused => "fused",
        }
    }

    /// Parses a configuration name.
    pub fn parse(name: &str) -> Option<Solver> {
        match name {
            "closed_form" => Some(Solver::ClosedForm),
            "fused" => Some(Solver::Fused),
            _ => None,
        }
    }
}

/// The pipeline's choice of estimator (`[estimator] solver`, `fused_tension_sigma_rel`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fusion {
    /// Which estimator the pipeline runs.
    pub solver: Solver,
    /// Relative std-dev of the tension in the fusion ([`FusedParams::tension_sigma_rel`]).
    pub tension_sigma_rel: f64,
    /// Relative std-dev of the tether's mass per length, a consider parameter of the
    /// fused estimate's covariance ([`FusedParams::linear_density_rel_sigma`]), and the
    /// prior of the learnt weight.
    pub linear_density_rel_sigma: f64,
    /// Whether the tether's weight is learnt in flight from the fit's residuals
    /// (`[estimator] learn_tether_weight`, `estimator::weight`).
    pub learn_weight: bool,
}

impl Default for Fusion {
    fn default() -> Self {
        let p = FusedParams::default();
        Self {
            solver: Solver::default(),
            tension_sigma_rel: p.tension_sigma_rel,
            linear_density_rel_sigma: p.linear_density_rel_sigma,
            learn_weight: true,
        }
    }
}

/// Parameters of one fused solve (the pipeline builds them from [`Fusion`] and the
/// monitor's `μ`, `g` and gate, so that both use the same values).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedParams {
    /// Tether mass per length μ (kg/m), `[estimator] tether_linear_density_kg_m`.
    pub linear_density_kg_m: f64,
    /// Gravity where the drone flies (m/s²): `[gp] gravity_mps2` or `--gravity`.
    pub gravity_mps2: f64,
    /// Relative std-dev of the tension as the free span's tension at the base
    /// (`[estimator] fused_tension_sigma_rel`).
    pub tension_sigma_rel: f64,
    /// Normalised residual `|χ|` beyond which the measurements disagree and the closed
    /// form is used (`[estimator] tension_gate_sigma`).
    pub gate_sigma: f64,
    /// Relative std-dev of `μ` (`[estimator] tether_linear_density_rel_sigma`): how well
    /// the configured mass per length is known (a wet tether, connectors, a nominal value
    /// never weighed). A consider parameter: it does not change the estimate or its
    /// residual, it adds what an error of `μ` of this size moves the fused estimate by to
    /// its covariance (module docs, "Uncertain tether weight"). 0: `μ` exact.
    pub linear_density_rel_sigma: f64,
}

impl Default for FusedParams {
    fn default() -> Self {
        Self {
            linear_density_kg_m: 0.022,
            gravity_mps2: 9.81,
            tension_sigma_rel: 0.05,
            gate_sigma: 4.0,
            linear_density_rel_sigma: 0.2,
        }
    }
}

/// How [`solve`] produced its solution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Outcome {
    /// All four measurements were fused; `residual_sigma` is the normalised residual `χ`.
    Fused {
        /// `c(y)/√(G Σ Gᵀ)` at the measurement.
        residual_sigma: f64,
    },
    /// No tension reading (or not a positive one): the closed form.
    NoTension,
    /// The measurements disagree by `|χ| > gate`: the closed form.
    Inconsistent {
        /// The normalised residual.
        residual_sigma: f64,
    },
    /// The fused angles are no possible chain, or the iteration did not settle: the
    /// closed form.
    NotApplicable,
}

impl Outcome {
    /// Short form for the dry-run line's `fit=` column: the normalised residual (`+1.3`),
    /// with `!` when beyond the gate (closed form used), `-` without a tension, `n/a`.
    pub fn short(&self) -> String {
        match self {
            Outcome::Fused { residual_sigma } => format!("{residual_sigma:+.1}"),
            Outcome::Inconsistent { residual_sigma } => format!("{residual_sigma:+.1}!"),
            Outcome::NoTension => "-".to_string(),
            Outcome::NotApplicable => "n/a".to_string(),
        }
    }

    /// Its snake_case name (`fused`, `inconsistent`, `no_tension`, `not_applicable`).
    pub fn as_str(&self) -> &'static str {
        match self {
            Outcome::Fused { .. } => "fused",
            Outcome::Inconsistent { .. } => "inconsistent",
            Outcome::NoTension => "no_tension",
            Outcome::NotApplicable => "not_applicable",
        }
    }

    /// The normalised residual, when the tension was there to compute it.
    pub fn residual_sigma(&self) -> Option<f64> {
        match self {
            Outcome::Fused { residual_sigma } | Outcome::Inconsistent { residual_sigma } => {
                Some(*residual_sigma)
            }
            _ => None,
        }
    }
}

/// Result of [`solve`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedSolution {
    /// The estimate (fused, or the closed form's).
    pub solution: Solution,
    /// How it was made.
    pub outcome: Outcome,
    /// What the sample says of the tether's weight, when fused: the normalised residual
    /// `χ` at the measurement and its sensitivity `h = ∂χ/∂ln μ` (a tether heavier than
    /// configured by a factor `e^δ` shifts `χ` by about `h δ`). `estimator::weight` learns
    /// the weight from them.
    pub weight_observation: Option<WeightObservation>,
}

/// One fused sample's evidence on the tether's mass per length ([`FusedSolution`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WeightObservation {
    /// Normalised residual `χ = c(y)/√s` at the measurement, with the `μ` used.
    pub residual_sigma: f64,
    /// `h = ∂χ/∂ln μ = −(∂c/∂L) L / √s`: `χ`'s change per unit relative error of `μ`.
    pub sensitivity: f64,
}

/// The drone-side elevation the tension predicts and its derivatives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TensionAngle {
    /// `βd_T = atan2(T sin βo + w, T cos βo)` (rad), wrapped to `[−π/2, 3π/2)`.
    pub beta_d_rad: f64,
    /// `∂βd_T/∂βo`.
    pub d_beta_o: f64,
    /// `∂βd_T/∂T` (rad/N).
    pub d_tension: f64,
    /// `∂βd_T/∂w` (rad/N), `w` the free tether's weight.
    pub d_weight: f64,
}

/// The drone-side elevation a tension `tension_n` at the base (elevation `beta_o_rad`)
/// predicts for a free tether of weight `weight_n` (module docs), with its derivatives.
pub fn tension_angle(beta_o_rad: f64, tension_n: f64, weight_n: f64) -> TensionAngle {
    Anchor::at(beta_o_rad, tension_n, weight_n).angle
}

/// Largest angle [`small_sin_cos`] and [`small_atan`] take (rad); their series are then
/// within 1e-20 relative.
const SMALL_ANGLE: f64 = 1.0 / 16.0;

/// `(sin d, cos d)` for `|d| ≤ SMALL_ANGLE`, by their Taylor series to `d⁹` and `d¹⁰`
/// (the first omitted terms, `d¹¹/11!` and `d¹²/12!`, are below 1e-20 relative there), in
/// Horner form with the coefficients as constants (a division per term would cost more
/// than the library call it replaces).
#[inline]
fn small_sin_cos(d: f64) -> (f64, f64) {
    const SIN: [f64; 4] = [-1.0 / 6.0, 1.0 / 120.0, -1.0 / 5_040.0, 1.0 / 362_880.0];
    const COS: [f64; 5] = [
        -1.0 / 2.0,
        1.0 / 24.0,
        -1.0 / 720.0,
        1.0 / 40_320.0,
        -1.0 / 3_628_800.0,
    ];
    let d2 = d * d;
    let ps = SIN[0] + d2 * (SIN[1] + d2 * (SIN[2] + d2 * SIN[3]));
    let pc = COS[0] + d2 * (COS[1] + d2 * (COS[2] + d2 * (COS[3] + d2 * COS[4])));
    (d + d * d2 * ps, 1.0 + d2 * pc)
}

/// `atan u` for `|u| ≤ SMALL_ANGLE`, by its series to `u¹³` (the first omitted term,
/// `u¹⁵/15`, is below 1e-19 relative there), in Horner form.
#[inline]
fn small_atan(u: f64) -> f64 {
    const C: [f64; 6] = [
        -1.0 / 3.0,
        1.0 / 5.0,
        -1.0 / 7.0,
        1.0 / 9.0,
        -1.0 / 11.0,
        1.0 / 13.0,
    ];
    let u2 = u * u;
    let p = C[0] + u2 * (C[1] + u2 * (C[2] + u2 * (C[3] + u2 * (C[4] + u2 * C[5]))));
    u + u * u2 * p
}

/// [`tension_angle`] at one point with the intermediate values a nearby evaluation starts
/// from ([`Anchor::near`]): the Gauss–Newton iterates move `βo` and the predicted angle
/// by a few σ, so their `sin`, `cos` and `atan2` follow from the anchor's by
/// angle-addition and short series instead of three more library calls each.
#[derive(Debug, Clone, Copy)]
struct Anchor {
    /// `βo` (rad) and its sine and cosine.
    beta_o_rad: f64,
    sin_o: f64,
    cos_o: f64,
    /// The tension vector's direction at the drone, `(cos βo, sin βo + w/T)`.
    dir: (f64, f64),
    /// The value there.
    angle: TensionAngle,
}

impl Anchor {
    /// The full evaluation (one `sin_cos`, one `atan2`).
    fn at(beta_o_rad: f64, tension_n: f64, weight_n: f64) -> Anchor {
        let (sin_o, cos_o) = beta_o_rad.sin_cos();
        let inv_t = 1.0 / tension_n;
        let dir = (cos_o, sin_o + weight_n * inv_t);
        let beta = dir.1.atan2(dir.0);
        let beta = if beta < -std::f64::consts::FRAC_PI_2 {
            beta + std::f64::consts::TAU
        } else {
            beta
        };
        Anchor::finish(beta_o_rad, sin_o, cos_o, dir, beta, inv_t, weight_n)
    }

    /// The same evaluation at a point whose `βo` and predicted angle are within
    /// [`SMALL_ANGLE`] of the anchor's, without library calls: `sin`, `cos` of `βo` by
    /// angle addition from the anchor's, the angle as the anchor's plus the (small) angle
    /// between the two directions. Equal to [`Anchor::at`] within a few ulp (a test checks
    /// it); farther away it is [`Anchor::at`].
    fn near(&self, beta_o_rad: f64, tension_n: f64, weight_n: f64) -> Anchor {
        let d = beta_o_rad - self.beta_o_rad;
        if d.abs() > SMALL_ANGLE {
            return Anchor::at(beta_o_rad, tension_n, weight_n);
        }
        let (sd, cd) = small_sin_cos(d);
        let sin_o = self.sin_o * cd + self.cos_o * sd;
        let cos_o = self.cos_o * cd - self.sin_o * sd;
        let inv_t = 1.0 / tension_n;
        let dir = (cos_o, sin_o + weight_n * inv_t);
        let (x0, y0) = self.dir;
        // tan of the angle from the anchor's direction to this one.
        let cross = x0 * dir.1 - y0 * dir.0;
        let dot = x0 * dir.0 + y0 * dir.1;
        let u = cross / dot;
        if !(dot > 0.0 && u.abs() <= SMALL_ANGLE) {
            return Anchor::at(beta_o_rad, tension_n, weight_n);
        }
        let beta = self.angle.beta_d_rad + small_atan(u);
        Anchor::finish(beta_o_rad, sin_o, cos_o, dir, beta, inv_t, weight_n)
    }

    /// The derivatives from the direction (`inv_t = 1/T`). Reciprocals once and products
    /// after them: the iterates are a serial chain, and a division takes as long as
    /// three or four multiplications one after the other.
    fn finish(
        beta_o_rad: f64,
        sin_o: f64,
        cos_o: f64,
        dir: (f64, f64),
        beta: f64,
        inv_t: f64,
        weight_n: f64,
    ) -> Anchor {
        let (x, y) = dir;
        let inv_r2 = 1.0 / (x * x + y * y);
        let d_weight = x * inv_r2 * inv_t;
        Anchor {
            beta_o_rad,
            sin_o,
            cos_o,
            dir,
            angle: TensionAngle {
                beta_d_rad: beta,
                d_beta_o: (cos_o * cos_o + y * sin_o) * inv_r2,
                d_tension: -d_weight * weight_n * inv_t,
                d_weight,
            },
        }
    }
}

/// Wraps an angle difference to `(−π, π]` (a difference already there is returned as it
/// is, without the rounding of `± 2π` or a call to `ceil`, which baseline x86_64 has
/// no instruction for).
#[inline]
fn wrap_pi(d: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    if d > -PI && d <= PI {
        return d;
    }
    d - TAU * ((d + PI) / TAU).ceil() + TAU
}

/// Gauss–Newton iterations; two already settle to ~1e-12 rad on every cruise sample
/// (the constraint is nearly linear over a few σ), the rest is margin.
const ITERATIONS: usize = 4;

/// The fused estimate of one measurement with its tension (module docs), or the closed
/// form when the fusion does not apply. Errors are the closed form's (non-finite input,
/// `L ≤ 0`, impossible angles): the fusion never rejects what the closed form accepts.
pub fn solve(
    m: &TetherMeasurement,
    tension_n: Option<f64>,
    sigmas: &SensorSigmas,
    opts: &SolveOptions,
    p: &FusedParams,
) -> Result<FusedSolution, CatenaryError> {
    let closed = |outcome| {
        catenary::solve(m, sigmas, opts).map(|solution| FusedSolution {
            solution,
            outcome,
            weight_observation: None,
        })
    };
    let Some(t) = tension_n.filter(|t| t.is_finite() && *t > 0.0) else {
        return closed(Outcome::NoTension);
    };
    if !(m.length_m > 0.0 && m.beta_o_rad.is_finite() && m.beta_d_rad.is_finite()) {
        // The closed form names the bad input.
        return closed(Outcome::NotApplicable);
    }
    let mu_g = p.linear_density_kg_m * p.gravity_mps2;
    let y = Vector4::new(m.beta_o_rad, m.beta_d_rad, m.length_m, t);
    let sig = Vector4::new(
        sigmas.beta_o_rad,
        sigmas.beta_d_rad,
        sigmas.length_m,
        p.tension_sigma_rel * t,
    );
    let var = sig.component_mul(&sig);
    // Constraint value and gradient from the tension's angle at x.
    let constraint = |x: &Vector4<f64>, ta: &TensionAngle| {
        let c = wrap_pi(x[1] - ta.beta_d_rad);
        let g = Vector4::new(-ta.d_beta_o, 1.0, -ta.d_weight * mu_g, -ta.d_tension);
        (c, g)
    };
    // The measurement is the anchor every iterate's evaluation starts from.
    let anchor = Anchor::at(y[0], y[3], mu_g * y[2]);
    let (c0, g0) = constraint(&y, &anchor.angle);
    let s0 = g0.dot(&var.component_mul(&g0));
    let residual_sigma = c0 / s0.sqrt();
    if !residual_sigma.is_finite() {
        return closed(Outcome::NotApplicable);
    }
    if residual_sigma.abs() > p.gate_sigma {
        return closed(Outcome::Inconsistent { residual_sigma });
    }
    // c ≈ βd − βd_T: a tether heavier by e^δ raises βd by ∂βd_T/∂w · w · δ, and
    // g0[2] = −∂βd_T/∂w · μ g, so ∂c/∂ln μ = −g0[2] L.
    let weight_observation = WeightObservation {
        residual_sigma,
        sensitivity: -g0[2] * y[2] / s0.sqrt(),
    };
    let (mut x, mut g, mut s) = (y, g0, s0);
    let mut c = c0;
    for _ in 0..ITERATIONS {
        let r = c + g.dot(&(y - x));
        let next = y - var.component_mul(&g) * (r / s);
        let step = (next - x).amax();
        x = next;
        (c, g) = constraint(&x, &anchor.near(x[0], x[3], mu_g * x[2]).angle);
        s = g.dot(&var.component_mul(&g));
        if step < 1e-13 {
            break;
        }
    }
    if c.abs() > 1e-9 || x[2] <= 0.0 || x[3] <= 0.0 {
        return closed(Outcome::NotApplicable);
    }
    let fused = TetherMeasurement {
        alpha_o_rad: m.alpha_o_rad,
        beta_o_rad: x[0],
        beta_d_rad: x[1],
        length_m: x[2],
    };
    // No second-order path near vertical, unlike the closed form: with the tension the
    // fused drone-side angle's std-dev is a fraction of σβd, and the position is close to
    // linear over it (the Monte-Carlo test below covers steep tethers).
    if nearest_possible(fused.beta_o_rad, fused.beta_d_rad, sigmas).1 > 0.0 {
        return closed(Outcome::NotApplicable);
    }
    // P = Σ − Σ Gᵀ G Σ / s over (βo, βd, L, T); the position depends on the first three.
    let sg = var.component_mul(&g);
    let mut pin = Matrix4::zeros();
    pin[(0, 0)] = sigmas.alpha_o_rad * sigmas.alpha_o_rad;
    for i in 0..3 {
        for j in 0..3 {
            let d = if i == j { var[i] } else { 0.0 };
            pin[(i + 1, j + 1)] = d - sg[i] * sg[j] / s;
        }
    }
    if p.linear_density_rel_sigma > 0.0 {
        // The consider column of μ (module docs): `k Σ Gᵀ`, `k = ∂βd_T/∂w · w · σμ / s`,
        // `∂βd_T/∂w` at the fused point (the gradient's L entry is `−∂βd_T/∂w · μ g`).
        let k = -g[2] * x[2] * p.linear_density_rel_sigma / s;
        for i in 0..3 {
            for j in 0..3 {
                pin[(i + 1, j + 1)] += k * k * sg[i] * sg[j];
            }
        }
    }
    let (position_m, jacobian) = catenary::position_and_jacobian(&fused);
    let mut cov = jacobian * pin * jacobian.transpose();
    // The closed form's across-track term (σα² σr²), see `catenary::solve`.
    let (sa, ca) = m.alpha_o_rad.sin_cos();
    let radial = Vector3::new(ca, sa, 0.0);
    let across = Vector3::new(-sa, ca, 0.0);
    let var_r = (radial.transpose() * cov * radial)[0];
    cov += across * across.transpose() * (pin[(0, 0)] * var_r);
    cap_variances(&mut cov, fused.length_m * fused.length_m);
    Ok(FusedSolution {
        solution: Solution {
            position_m,
            covariance_m2: symmetric(cov),
            jacobian,
            used: fused,
            status: SolveStatus::Ok,
        },
        outcome: Outcome::Fused { residual_sigma },
        weight_observation: Some(weight_observation),
    })
}

/// `(A + Aᵀ)/2`: the covariance exactly symmetric after the rank-one update.
fn symmetric(a: Matrix3<f64>) -> Matrix3<f64> {
    (a + a.transpose()) * 0.5
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::catenary::STEEP_COS;
    use proptest::prelude::*;

    const MU_G: f64 = 0.022 * 9.81;

    fn fused_params() -> FusedParams {
        FusedParams::default()
    }

    /// A measurement whose drone-side angle is exactly the one its tension predicts.
    fn consistent(beta_o: f64, length_m: f64, tension_n: f64) -> TetherMeasurement {
        TetherMeasurement {
            alpha_o_rad: 0.4,
            beta_o_rad: beta_o,
            beta_d_rad: tension_angle(beta_o, tension_n, MU_G * length_m).beta_d_rad,
            length_m,
        }
    }

    fn run(m: &TetherMeasurement, t: Option<f64>) -> FusedSolution {
        solve(
            m,
            t,
            &SensorSigmas::TABLE_II,
            &SolveOptions::default(),
            &fused_params(),
        )
        .unwrap()
    }

    #[test]
    fn tension_angle_is_the_catenary_parameter_and_its_derivatives_are_right() {
        let (bo, t, l) = (0.7, 3.5, 3.0);
        let ta = tension_angle(bo, t, MU_G * l);
        let a = t * bo.cos() / MU_G;
        assert!((ta.beta_d_rad.tan() - bo.tan() - l / a).abs() < 1e-12);
        let h = 1e-6;
        let f = |bo: f64, t: f64, w: f64| tension_angle(bo, t, w).beta_d_rad;
        let w = MU_G * l;
        let fd = |a: f64, b: f64| (a - b) / (2.0 * h);
        assert!((ta.d_beta_o - fd(f(bo + h, t, w), f(bo - h, t, w))).abs() < 1e-8);
        assert!((ta.d_tension - fd(f(bo, t + h, w), f(bo, t - h, w))).abs() < 1e-8);
        assert!((ta.d_weight - fd(f(bo, t, w + h), f(bo, t, w - h))).abs() < 1e-8);
    }

    #[test]
    fn consistent_measurements_are_kept_and_the_covariance_shrinks() {
        let m = consistent(0.7, 3.0, 3.5);
        let f = run(&m, Some(3.5));
        let Outcome::Fused { residual_sigma } = f.outcome else {
            panic!("{:?}", f.outcome);
        };
        assert!(residual_sigma.abs() < 1e-9);
        // On the constraint already: the estimate is the closed form's.
        let c = catenary::solve(&m, &SensorSigmas::TABLE_II, &SolveOptions::default()).unwrap();
        assert!((f.solution.position_m - c.position_m).norm() < 1e-9);
        // One more measurement: the covariance is no larger in any direction.
        let diff = c.covariance_m2 - f.solution.covariance_m2;
        let eig = diff.symmetric_eigen().eigenvalues;
        assert!(eig.min() > -1e-12, "{eig:?}");
        assert!(f.solution.covariance_m2.trace() < 0.9 * c.covariance_m2.trace());
    }

    #[test]
    fn an_off_drone_angle_is_pulled_toward_the_tension_within_its_weight() {
        // βd 2σ high: the fused βd lies between the measured and the tension's angle,
        // nearer the more precise one, and the fit's residual says 2σ-ish.
        let good = consistent(0.6, 3.0, 3.5);
        let mut m = good;
        m.beta_d_rad += 0.05;
        let f = run(&m, Some(3.5));
        let Outcome::Fused { residual_sigma } = f.outcome else {
            panic!("{:?}", f.outcome);
        };
        assert!(
            residual_sigma > 1.0 && residual_sigma < 4.0,
            "{residual_sigma}"
        );
        let bd = f.solution.used.beta_d_rad;
        assert!(bd > good.beta_d_rad && bd < m.beta_d_rad, "{bd}");
        // The fused point satisfies the constraint.
        let u = f.solution.used;
        let ta = tension_angle(u.beta_o_rad, 3.5, MU_G * u.length_m);
        // (T moved too; the constraint holds with the fused T, so only approximately here.)
        assert!((ta.beta_d_rad - u.beta_d_rad).abs() < 0.02);
    }

    #[test]
    fn falls_back_to_the_closed_form_with_the_reason() {
        let m = consistent(0.7, 3.0, 3.5);
        let closed =
            catenary::solve(&m, &SensorSigmas::TABLE_II, &SolveOptions::default()).unwrap();
        let f = run(&m, None);
        assert_eq!(f.outcome, Outcome::NoTension);
        assert_eq!(f.solution, closed);
        assert_eq!(run(&m, Some(f64::NAN)).outcome, Outcome::NoTension);
        assert_eq!(run(&m, Some(-1.0)).outcome, Outcome::NoTension);
        // A seized drone angle 0.3 rad off: beyond the gate, closed form.
        let mut bad = m;
        bad.beta_d_rad += 0.3;
        let f = run(&bad, Some(3.5));
        assert!(
            matches!(f.outcome, Outcome::Inconsistent { residual_sigma } if residual_sigma > 4.0),
            "{:?}",
            f.outcome
        );
        let c = catenary::solve(&bad, &SensorSigmas::TABLE_II, &SolveOptions::default()).unwrap();
        assert_eq!(f.solution, c);
        // A steep drone end is fused too (first order, see the Monte-Carlo test).
        let steep = consistent(1.2, 1.0, 0.6);
        assert!(steep.beta_d_rad.cos() < STEEP_COS, "{}", steep.beta_d_rad);
        assert!(matches!(
            run(&steep, Some(0.6)).outcome,
            Outcome::Fused { .. }
        ));
        // Bad input: the closed form's typed error.
        let mut nan = m;
        nan.length_m = 0.0;
        assert!(solve(
            &nan,
            Some(3.5),
            &SensorSigmas::TABLE_II,
            &SolveOptions::default(),
            &fused_params()
        )
        .is_err());
    }

    #[test]
    fn the_short_series_are_within_an_ulp_or_two_of_the_library() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        let (mut worst_sin, mut worst_cos, mut worst_atan) = (0.0f64, 0.0f64, 0.0f64);
        let mut xs: Vec<f64> = vec![0.0, -0.0, 1e-300, 1e-9, SMALL_ANGLE, -SMALL_ANGLE];
        xs.extend((0..200_000).map(|_| rng.random_range(-SMALL_ANGLE..=SMALL_ANGLE)));
        for d in xs {
            let (s, c) = small_sin_cos(d);
            let rel = |a: f64, b: f64| {
                if b == 0.0 {
                    a.abs()
                } else {
                    ((a - b) / b).abs()
                }
            };
            worst_sin = worst_sin.max(rel(s, d.sin()));
            worst_cos = worst_cos.max(rel(c, d.cos()));
            worst_atan = worst_atan.max(rel(small_atan(d), d.atan()));
        }
        println!(
            "max relative error: sin {worst_sin:.1e}, cos {worst_cos:.1e}, atan {worst_atan:.1e}"
        );
        // f64's epsilon is 2.2e-16: within two of them.
        for (name, e) in [("sin", worst_sin), ("cos", worst_cos), ("atan", worst_atan)] {
            assert!(e <= 2.0 * f64::EPSILON, "{name}: {e:e}");
        }
    }

    #[test]
    fn an_evaluation_near_the_anchor_equals_the_full_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(18);
        let mut worst = [0.0f64; 4];
        let mut nearby = 0;
        for _ in 0..20_000 {
            let bo = rng.random_range(0.0..1.55);
            let (t, l) = (rng.random_range(0.3..20.0), rng.random_range(0.5..8.0));
            let a = Anchor::at(bo, t, MU_G * l);
            // Iterates a few σ away, and some beyond the series' range.
            let bo2 = bo + rng.random_range(-0.1..0.1);
            let t2 = t * (1.0 + rng.random_range(-0.3..0.3));
            let l2 = l + rng.random_range(-0.05..0.05);
            let near = a.near(bo2, t2, MU_G * l2).angle;
            let full = tension_angle(bo2, t2, MU_G * l2);
            let d = wrap_pi(near.beta_d_rad - full.beta_d_rad).abs();
            // Each derivative's difference against its natural size: near vertical
            // (cos βo → 0) angle addition has cos βo to an absolute, not relative, ulp, so
            // a plain relative difference of ∂/∂w ∝ cos βo would be meaningless there.
            let (w2, sb) = (MU_G * l2, bo2.sin());
            let r = (bo2.cos().powi(2) + (sb + w2 / t2).powi(2)).sqrt();
            let scaled = |x: f64, y: f64, size: f64| (x - y).abs() / size;
            for (w, e) in worst.iter_mut().zip([
                d,
                scaled(near.d_beta_o, full.d_beta_o, (1.0 + w2 / t2) / (r * r)),
                scaled(near.d_tension, full.d_tension, w2 / (r * t2 * t2)),
                scaled(near.d_weight, full.d_weight, 1.0 / (r * t2)),
            ]) {
                *w = w.max(e);
            }
            nearby += usize::from((bo2 - bo).abs() <= SMALL_ANGLE);
        }
        println!("near vs full: angle {:.1e} rad, derivatives {:.1e} {:.1e} {:.1e} of their size ({nearby} of 20000 by the series)", worst[0], worst[1], worst[2], worst[3]);
        assert!(nearby > 10_000, "{nearby}");
        assert!(worst[0] <= 2e-15, "angle {:e}", worst[0]);
        for e in &worst[1..] {
            assert!(*e <= 1e-14, "derivative {e:e}");
        }
    }

    /// The fused solve as it was before the evaluations near the anchor: every iterate
    /// with the full [`tension_angle`], the same steps and the same stop. Returns the
    /// fused `(βo, βd, L, T)` and the final constraint gradient.
    fn reference_iterates(m: &TetherMeasurement, t: f64) -> (Vector4<f64>, Vector4<f64>) {
        let sig = SensorSigmas::TABLE_II;
        let p = fused_params();
        let mu_g = p.linear_density_kg_m * p.gravity_mps2;
        let y = Vector4::new(m.beta_o_rad, m.beta_d_rad, m.length_m, t);
        let sd = Vector4::new(
            sig.beta_o_rad,
            sig.beta_d_rad,
            sig.length_m,
            p.tension_sigma_rel * t,
        );
        let var = sd.component_mul(&sd);
        let constraint = |x: &Vector4<f64>| {
            let ta = tension_angle(x[0], x[3], mu_g * x[2]);
            let d = x[1] - ta.beta_d_rad;
            let c = d - std::f64::consts::TAU
                * ((d + std::f64::consts::PI) / std::f64::consts::TAU).ceil()
                + std::f64::consts::TAU;
            (
                c,
                Vector4::new(-ta.d_beta_o, 1.0, -ta.d_weight * mu_g, -ta.d_tension),
            )
        };
        let (mut c, mut g) = constraint(&y);
        let mut s = g.dot(&var.component_mul(&g));
        let mut x = y;
        for _ in 0..ITERATIONS {
            let r = c + g.dot(&(y - x));
            let next = y - var.component_mul(&g) * (r / s);
            let step = (next - x).amax();
            x = next;
            (c, g) = constraint(&x);
            s = g.dot(&var.component_mul(&g));
            if step < 1e-13 {
                break;
            }
        }
        (x, g)
    }

    #[test]
    fn noisy_measurements_fuse_as_with_full_evaluations() {
        use rand::{Rng, SeedableRng};
        use rand_distr::StandardNormal;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(19);
        let sig = SensorSigmas::TABLE_II;
        let (mut worst_x, mut worst_pos, mut fused_n) = (0.0f64, 0.0f64, 0);
        for _ in 0..5_000 {
            let truth = consistent(
                rng.random_range(0.05..1.45),
                rng.random_range(0.5..6.0),
                rng.random_range(0.5..8.0),
            );
            let mut g = || rng.sample::<f64, _>(StandardNormal);
            let m = TetherMeasurement {
                alpha_o_rad: truth.alpha_o_rad,
                beta_o_rad: truth.beta_o_rad + sig.beta_o_rad * g(),
                beta_d_rad: truth.beta_d_rad + sig.beta_d_rad * g(),
                length_m: truth.length_m + sig.length_m * g(),
            };
            let t = 3.0 * (1.0 + 0.05 * g());
            let f = run(&m, Some(t));
            if !matches!(f.outcome, Outcome::Fused { .. }) {
                continue;
            }
            fused_n += 1;
            let (x, _) = reference_iterates(&m, t);
            let u = f.solution.used;
            for (a, b) in [
                (u.beta_o_rad, x[0]),
                (u.beta_d_rad, x[1]),
                (u.length_m, x[2]),
            ] {
                worst_x = worst_x.max((a - b).abs());
            }
            let reference = TetherMeasurement {
                alpha_o_rad: m.alpha_o_rad,
                beta_o_rad: x[0],
                beta_d_rad: x[1],
                length_m: x[2],
            };
            worst_pos =
                worst_pos.max((f.solution.position_m - catenary::position(&reference)).amax());
        }
        println!("{fused_n} fused: angles/length within {worst_x:.1e}, positions within {worst_pos:.1e} m");
        assert!(fused_n > 2_000, "{fused_n}");
        assert!(
            worst_x <= 1e-12 && worst_pos <= 1e-11,
            "{worst_x:e} {worst_pos:e}"
        );
    }

    fn with_weight_sigma(rel: f64) -> FusedParams {
        FusedParams {
            linear_density_rel_sigma: rel,
            ..fused_params()
        }
    }

    fn solve_with(m: &TetherMeasurement, t: f64, p: &FusedParams) -> FusedSolution {
        solve(
            m,
            Some(t),
            &SensorSigmas::TABLE_II,
            &SolveOptions::default(),
            p,
        )
        .unwrap()
    }

    #[test]
    fn an_exact_weight_adds_nothing_and_the_weight_term_never_moves_the_estimate() {
        let sig = SensorSigmas::TABLE_II;
        let mut m = consistent(0.5, 4.0, 3.5);
        m.beta_d_rad += 0.02;
        let t = 3.5;
        let exact = solve_with(&m, t, &with_weight_sigma(0.0));
        assert!(matches!(exact.outcome, Outcome::Fused { .. }));
        // σμ = 0 is the fusion's covariance without a consider column: rebuilt here from
        // the reference iterates, P = Σ − ΣGᵀGΣ/s through J, with the across-track term.
        let (x, g) = reference_iterates(&m, t);
        let sd = Vector4::new(
            sig.beta_o_rad,
            sig.beta_d_rad,
            sig.length_m,
            fused_params().tension_sigma_rel * x[3],
        );
        // (Σ of the tension is at the measured T in the solve; x[3] differs by < 1 %.)
        let var = sd.component_mul(&sd);
        let var = Vector4::new(
            var[0],
            var[1],
            var[2],
            (fused_params().tension_sigma_rel * t).powi(2),
        );
        let sg = var.component_mul(&g);
        let s = g.dot(&sg);
        let mut pin = Matrix4::zeros();
        pin[(0, 0)] = sig.alpha_o_rad.powi(2);
        for i in 0..3 {
            for j in 0..3 {
                pin[(i + 1, j + 1)] = if i == j { var[i] } else { 0.0 } - sg[i] * sg[j] / s;
            }
        }
        let fused = TetherMeasurement {
            alpha_o_rad: m.alpha_o_rad,
            beta_o_rad: x[0],
            beta_d_rad: x[1],
            length_m: x[2],
        };
        let (_, jac) = catenary::position_and_jacobian(&fused);
        let mut cov = jac * pin * jac.transpose();
        let (sa, ca) = m.alpha_o_rad.sin_cos();
        let (radial, across) = (Vector3::new(ca, sa, 0.0), Vector3::new(-sa, ca, 0.0));
        let var_r = (radial.transpose() * cov * radial)[0];
        cov += across * across.transpose() * (pin[(0, 0)] * var_r);
        let d = (exact.solution.covariance_m2 - cov).amax();
        assert!(d <= 1e-10 * cov.amax(), "{d:e} of {:e}", cov.amax());
        // Any σμ: the same estimate, residual and fused measurement, bit for bit; the
        // covariance no smaller in any direction.
        for rel in [0.05, 0.2, 0.5] {
            let f = solve_with(&m, t, &with_weight_sigma(rel));
            assert_eq!(f.outcome, exact.outcome);
            assert_eq!(f.solution.position_m, exact.solution.position_m);
            assert_eq!(f.solution.used, exact.solution.used);
            let eig = (f.solution.covariance_m2 - exact.solution.covariance_m2)
                .symmetric_eigen()
                .eigenvalues;
            assert!(eig.min() > -1e-15, "{rel}: {eig:?}");
        }
        // The closed-form fallback does not depend on μ: nothing added there.
        let mut bad = m;
        bad.beta_d_rad += 0.3;
        let a = solve_with(&bad, t, &with_weight_sigma(0.0));
        assert!(matches!(a.outcome, Outcome::Inconsistent { .. }));
        assert_eq!(a, solve_with(&bad, t, &with_weight_sigma(0.3)));
    }

    #[test]
    fn the_weight_term_is_what_an_error_of_the_weight_moves_the_estimate_by() {
        // The consider column against the estimate re-solved with μ (1 ± h): the added
        // covariance is σμ² d dᵀ, d = ∂p/∂ln μ. Exact to first order on the constraint
        // (the Lagrange multiplier 0); with the drone angle 1σ off it the change of the
        // gradient with μ adds a little (second order), within 3 %.
        let rel = 0.2;
        let mut grown = Vec::new();
        for (bo, l, off) in [
            (0.35, 5.0, 0.0),
            (0.35, 5.0, 0.026),
            (1.2, 1.5, 0.0),
            (0.8, 3.0, -0.026),
        ] {
            let mut m = consistent(bo, l, 3.5);
            m.beta_d_rad += off;
            let p0 = solve_with(&m, 3.5, &with_weight_sigma(0.0));
            let p1 = solve_with(&m, 3.5, &with_weight_sigma(rel));
            let h = 1e-6;
            let at = |scale: f64| {
                let p = FusedParams {
                    linear_density_kg_m: fused_params().linear_density_kg_m * scale,
                    ..with_weight_sigma(0.0)
                };
                solve_with(&m, 3.5, &p).solution.position_m
            };
            let d = (at(1.0 + h) - at(1.0 - h)) / (2.0 * h);
            let expected = d * d.transpose() * (rel * rel);
            let added = p1.solution.covariance_m2 - p0.solution.covariance_m2;
            let err = (added - expected).amax() / expected.amax();
            println!(
                "βo {bo}, L {l}, βd off {off}: σ from the weight {:.2} cm, against the derivative {err:.1e}",
                100.0 * added.trace().sqrt()
            );
            let tol = if off == 0.0 { 1e-4 } else { 0.03 };
            assert!(err <= tol, "βo {bo} L {l} off {off}: {err:e}");
            grown.push(added.trace().sqrt());
        }
        // Long and shallow (5 m at 20°) against short and steep (1.5 m at 69°).
        assert!(grown[0] > 5.0 * grown[2], "{grown:?}");
    }

    #[test]
    fn solver_names_round_trip() {
        for s in [Solver::ClosedForm, Solver::Fused] {
            assert_eq!(Solver::parse(s.as_str()), Some(s));
        }
        assert_eq!(Solver::parse("Fused"), None);
    }

    proptest! {
        /// Monte-Carlo check of the linearised covariance: over noisy draws of a cruise
        /// measurement, the fused estimate's error is covered by its covariance (mean NEES
        /// near 3) and, with the weight exactly known, it is smaller than the closed
        /// form's. With `weight_error` each draw's tether is `μ (1 + 0.2 ε)` heavy (ε a
        /// unit Gaussian) while the fusion assumes `μ`, and its covariance has the consider
        /// term of σμ = 0.2; without, the weight is exact and σμ = 0.
        #[test]
        fn covariance_matches_monte_carlo(
            beta_o in 0.3f64..1.4,
            length_m in 1.0f64..5.0,
            tension_n in 2.5f64..4.5,
            seed in 0u64..1000,
            weight_error in proptest::bool::ANY,
        ) {
            use rand::{Rng, SeedableRng};
            use rand_distr::StandardNormal;
            let rel = if weight_error { 0.2 } else { 0.0 };
            let params = with_weight_sigma(rel);
            let sig = SensorSigmas::TABLE_II;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let n = 400;
            let (mut nees, mut se_f, mut se_c) = (0.0, 0.0, 0.0);
            let mut used = 0;
            for _ in 0..n {
                let mut g = || rng.sample::<f64, _>(StandardNormal);
                let mut truth = consistent(beta_o, length_m, tension_n);
                let mu_g_true = MU_G * (1.0 + rel * g());
                truth.beta_d_rad = tension_angle(beta_o, tension_n, mu_g_true * length_m).beta_d_rad;
                let p_true = catenary::position(&truth);
                let m = TetherMeasurement {
                    alpha_o_rad: truth.alpha_o_rad + sig.alpha_o_rad * g(),
                    beta_o_rad: truth.beta_o_rad + sig.beta_o_rad * g(),
                    beta_d_rad: truth.beta_d_rad + sig.beta_d_rad * g(),
                    length_m: truth.length_m + sig.length_m * g(),
                };
                let t = tension_n * (1.0 + fused_params().tension_sigma_rel * g());
                let f = solve_with(&m, t, &params);
                if !matches!(f.outcome, Outcome::Fused { .. }) {
                    continue;
                }
                used += 1;
                let e = f.solution.position_m - p_true;
                let Some(ch) = f.solution.covariance_m2.cholesky() else { continue };
                nees += e.dot(&ch.solve(&e));
                se_f += e.norm_squared();
                let c = catenary::solve(&m, &sig, &SolveOptions::default()).unwrap();
                se_c += (c.position_m - p_true).norm_squared();
            }
            prop_assume!(used > n / 2);
            let nees = nees / used as f64;
            prop_assert!(nees > 2.4 && nees < 3.8, "mean NEES {nees} (weight error {weight_error})");
            if !weight_error {
                prop_assert!(se_f < se_c, "fused {se_f} closed {se_c}");
            }
        }
    }
}
