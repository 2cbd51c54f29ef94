//! Leave-one-flight-out calibration of the correction (`gp` module docs, "Calibration"):
//! every training flight is predicted by a model whose `q(u)`, coverage map and residual
//! bound were built without it ([`calibrate`]). From those held-out predictions:
//!
//! * the shrinkage per coverage region ([`regional_shrinkage`]): the correction's
//!   fraction `κ_r` in each band of the coverage distance `ρ` ([`COVERAGE_EDGES`]),
//!   non-increasing with `ρ`, chosen to minimise the pooled held-out squared error subject
//!   to *every* held-out flight being no worse than the catenary. A flight at the edge of
//!   the training set is extrapolation for the model without it: its samples fall in the
//!   high-`ρ` regions, whose `κ` it pulls down, while the well-covered regions keep theirs
//!   (before, one global `κ` = the smallest flight optimum switched the correction off
//!   everywhere);
//! * the correction's residual error ([`fit_correction_error`] of the corrected held-out
//!   samples: what the GP leaves beyond its latent variance and the withheld part), per
//!   axis of the tether's plane by tether length and as a share of the applied
//!   correction;
//! * and, from all training residuals, the catenary's model-error term
//!   ([`fit_model_error`]).
//!
//! Both error terms are sized so 95 % of each axis's errors fall inside ±1.96σ
//! ([`fit_plane_error`]). Version-5 models also had a scale of the correction's
//! covariance for a held-out mean NEES of 3; it over-covered the typical samples to
//! reach the heavy tail and is no longer fitted (old files keep theirs).

use crate::estimator::pipeline::{plane_axes, ModelError, PlaneModelError};
use crate::gp::model::{
    CalibrationFile, CoverageFile, CvFlight, GateFile, LengthErrorFile, ModelErrorFile, ModelFile,
    PlaneErrorFile, INPUT_DIM as D, LENGTH_INPUT, OUTPUT_DIM,
};
use crate::gp::predict::{CorrectionError, Gate, GpModel};
use crate::gp::train::data::{max_abs_residual, TrainData};
use crate::gp::train::kmeans::coverage_map;
use crate::gp::train::options::TrainError;
use crate::gp::train::progress::{Event, Phase};
use nalgebra::{Matrix3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The thresholds of a gate as stored in a calibration.
fn gate_file(g: &Gate) -> GateFile {
    GateFile {
        s_min_m: g.s_min_m,
        s_max_m: g.s_max_m,
        coverage_margin: g.coverage_margin,
    }
}

/// One output's whitened `q(u)` without one flight: mean and the rows of `chol(S)`.
pub(super) type FoldQ = (Vec<f64>, Vec<Vec<f64>>);

/// What the calibration needs from training: the normalised inputs, the hyper-parameter
/// subsample, the flights and, per output and flight, `q(u)` without that flight.
pub struct Folds<'a> {
    /// Normalised inputs of all samples.
    pub xn: &'a [[f64; D]],
    /// Indices of the subsample the coverage centres are drawn from.
    pub sub: &'a [usize],
    /// Flight names and sample ranges.
    pub flights: &'a [(String, std::ops::Range<usize>)],
    /// `q[output][flight]`: the optimal `q(u)` on all other flights.
    pub q: &'a [Vec<FoldQ>],
    /// Coverage centres (as for the final model).
    pub coverage_k: usize,
    /// Seed (each fold's coverage map uses `seed + 1 + flight`).
    pub seed: u64,
}

/// Upper edges of the coverage-distance bands the shrinkage is calibrated per: `ρ ≤ 0.6`,
/// `(0.6, 0.8]`, `(0.8, 1.0]`, `(1.0, 1.2]`, `> 1.2` (`ρ ≤ 1` is inside the training
/// cloud; the coverage gate reaches 0 at `1 + coverage_margin`).
pub const COVERAGE_EDGES: [f64; 4] = [0.6, 0.8, 1.0, 1.2];
/// Number of coverage regions.
pub const REGIONS: usize = COVERAGE_EDGES.len() + 1;
/// Steps of the shrinkage grid per region (`κ ∈ {0, 0.05, …, 1}`).
const LEVELS: usize = 20;
/// The 95 % quantile of χ² with 3 degrees of freedom: the 95 % ellipsoid's NEES bound.
pub const CHI2_3_95: f64 = 7.814_727_903_251_178;

/// The coverage region of a coverage distance `ρ` (the rule of
/// [`GpModel::shrinkage_at`]).
pub fn region_of(rho: f64) -> usize {
    COVERAGE_EDGES.iter().take_while(|e| rho > **e).count()
}

/// Per-flight (or per-region) sums of the calibration, for a gate without shrinkage:
/// `a = Σ λ eᵀμ`, `b = Σ λ²|μ|²`, `c = Σ |e|²` (e the residual, μ the clamped predicted
/// residual, λ the gate), `lambda = Σ λ`, over `n` samples.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CvSums {
    /// `Σ λ eᵀμ` (m²).
    pub a: f64,
    /// `Σ λ²|μ|²` (m²).
    pub b: f64,
    /// `Σ |e|²` (m²).
    pub c: f64,
    /// `Σ λ`.
    pub lambda: f64,
    /// Samples.
    pub n: usize,
}

impl CvSums {
    /// The squared-error sum with shrinkage `κ`: `Σ|e − κλμ|² = c − 2κa + κ²b`.
    pub fn sse(&self, kappa: f64) -> f64 {
        (self.c - 2.0 * kappa * self.a + kappa * kappa * self.b).max(0.0)
    }

    /// The change of the squared-error sum under shrinkage `κ`: `κ²b − 2κa`.
    pub fn gain(&self, kappa: f64) -> f64 {
        kappa * kappa * self.b - 2.0 * kappa * self.a
    }

    /// The flight's own best shrinkage `a/b` (`None` when nothing was applied).
    pub fn best_shrinkage(&self) -> Option<f64> {
        (self.b > 0.0).then(|| self.a / self.b)
    }

    fn add(&mut self, o: &CvSums) {
        self.a += o.a;
        self.b += o.b;
        self.c += o.c;
        self.lambda += o.lambda;
        self.n += o.n;
    }
}

/// One sample of a held-out flight, predicted by the model that never saw the flight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeldOutSample {
    /// True residual `gt − catenary` (m).
    pub e: Vector3<f64>,
    /// Predicted residual, clamped to the residual bound (m); 0 when not finite.
    pub mu: Vector3<f64>,
    /// Gate without shrinkage `λ_σ·λ_cov`.
    pub lambda: f64,
    /// Coverage region ([`region_of`]).
    pub region: usize,
    /// The GP's latent variance `v` (m²).
    pub latent_var_m2: Vector3<f64>,
    /// The GP noise beyond the sensor noise, `n = max(σ_n² − (JΣJᵀ)_jj, 0)` (m²).
    pub excess_var_m2: Vector3<f64>,
    /// Sensor-noise covariance `J Σ Jᵀ` (m²).
    pub sensor_m2: Matrix3<f64>,
    /// Tether length (m).
    pub length_m: f64,
    /// The catenary position (m, base frame), for the direction of the tether's plane.
    pub position_m: Vector3<f64>,
}

impl HeldOutSample {
    /// The corrected error and covariance under shrinkage `kappa`, covariance scale
    /// `scale` and, if given, the learnt residual error of the correction `gp_error` (in
    /// place of the GP noise), or `None` when no correction is applied (`λ = 0`:
    /// catenary-only).
    pub fn corrected(
        &self,
        kappa: f64,
        scale: f64,
        gp_error: Option<&CorrectionError>,
    ) -> Option<(Vector3<f64>, Matrix3<f64>)> {
        let l = kappa * self.lambda;
        (l > 0.0).then(|| {
            let w = 1.0 - l;
            let n = match gp_error {
                Some(ce) => {
                    ce.residual.covariance_m2(&self.position_m, self.length_m)
                        + ce.of_correction_m2(&(self.mu * l))
                }
                None => Matrix3::from_diagonal(&self.excess_var_m2),
            };
            let added = Matrix3::from_diagonal(&self.latent_var_m2)
                + n
                + self.mu * self.mu.transpose() * (w * w);
            (self.e - self.mu * l, self.sensor_m2 + added * scale)
        })
    }
}

/// Normalised estimation error squared `eᵀ P⁻¹ e` (`None` for a singular `P`).
pub fn nees(e: &Vector3<f64>, p: &Matrix3<f64>) -> Option<f64> {
    p.cholesky().map(|c| e.dot(&c.solve(e)))
}

/// The held-out samples of one flight under a model that never saw it, gated by `gate`
/// (its shrinkage is ignored: the calibration finds it).
pub fn held_out(
    model: &GpModel,
    gate: &Gate,
    x: &[[f64; D]],
    y: &[[f64; OUTPUT_DIM]],
    sensor_m2: impl Fn(usize) -> Matrix3<f64>,
) -> Vec<HeldOutSample> {
    let gate = Gate {
        shrinkage: 1.0,
        ..*gate
    };
    let bound = model.max_abs_residual_m();
    let noise = model.noise_var_m2();
    x.iter()
        .zip(y)
        .enumerate()
        .map(|(i, (xi, yi))| {
            let e = Vector3::from(*yi);
            let sensor = sensor_m2(i);
            let p = model.predict(xi);
            let finite = p
                .mean_m
                .iter()
                .chain(p.var_m2.iter())
                .all(|v| v.is_finite());
            let excess = Vector3::from_fn(|j, _| (noise[j] - sensor[(j, j)]).max(0.0));
            HeldOutSample {
                e,
                mu: if finite {
                    p.mean_m.zip_map(&bound, |m, b| m.clamp(-b, b))
                } else {
                    Vector3::zeros()
                },
                lambda: if finite { gate.lambda(&p) } else { 0.0 },
                region: if finite {
                    region_of(p.coverage)
                } else {
                    REGIONS - 1
                },
                latent_var_m2: if finite { p.var_m2 } else { Vector3::zeros() },
                excess_var_m2: excess,
                sensor_m2: sensor,
                length_m: xi[LENGTH_INPUT],
                position_m: Vector3::new(xi[0], xi[1], xi[2]),
            }
        })
        .collect()
}

/// The calibration sums of held-out samples, per coverage region.
pub fn region_sums(samples: &[HeldOutSample]) -> [CvSums; REGIONS] {
    let mut s = [CvSums::default(); REGIONS];
    for h in samples {
        let r = &mut s[h.region];
        r.c += h.e.norm_squared();
        r.n += 1;
        r.a += h.lambda * h.e.dot(&h.mu);
        r.b += h.lambda * h.lambda * h.mu.norm_squared();
        r.lambda += h.lambda;
    }
    s
}

/// The sums of a flight over all regions.
pub fn total(s: &[CvSums; REGIONS]) -> CvSums {
    let mut t = CvSums::default();
    for r in s {
        t.add(r);
    }
    t
}

/// The version-2 rule, kept for comparison: the smallest of the flights' best
/// shrinkages, within `[0, 1]` (one flight anti-correlated anywhere switches the
/// correction off everywhere).
pub fn shrinkage(sums: &[CvSums]) -> f64 {
    sums.iter()
        .filter_map(CvSums::best_shrinkage)
        .fold(1.0f64, f64::min)
        .clamp(0.0, 1.0)
}

/// The shrinkage per coverage region: `κ_r ∈ {0, 0.05, …, 1}`, non-increasing with the
/// region (less trust further from the data), minimising the pooled squared error of the
/// held-out flights `Σ_f Σ_r (c − 2κ_r a + κ_r² b)_{f,r}` subject to every flight being
/// no worse than the catenary, `Σ_r (κ_r² b − 2κ_r a)_{f,r} ≤ 0` for each `f`. All zero
/// is always feasible; every non-increasing grid vector is tried (53 130 for 5 regions).
/// A region no held-out sample was corrected in gets the smallest value the others allow.
pub fn regional_shrinkage(flights: &[[CvSums; REGIONS]]) -> [f64; REGIONS] {
    let kappa = |l: usize| l as f64 / LEVELS as f64;
    // gain[f][r][l]: the change of flight f's squared error from region r at level l.
    let gain: Vec<[[f64; LEVELS + 1]; REGIONS]> = flights
        .iter()
        .map(|s| std::array::from_fn(|r| std::array::from_fn(|l| s[r].gain(kappa(l)))))
        .collect();
    let empty: [bool; REGIONS] = std::array::from_fn(|r| flights.iter().all(|s| s[r].b <= 0.0));
    struct Search<'a> {
        gain: &'a [[[f64; LEVELS + 1]; REGIONS]],
        empty: [bool; REGIONS],
        cur: [usize; REGIONS],
        best: [usize; REGIONS],
        best_obj: f64,
    }
    impl Search<'_> {
        fn leaf(&mut self) {
            let mut obj = 0.0;
            for g in self.gain {
                let d: f64 = (0..REGIONS).map(|r| g[r][self.cur[r]]).sum();
                if d > 0.0 {
                    return;
                }
                obj += d;
            }
            // Ties (regions without data) go to the smaller shrinkage.
            obj += 1e-15
                * (0..REGIONS)
                    .filter(|r| self.empty[*r])
                    .map(|r| self.cur[r] as f64)
                    .sum::<f64>();
            if obj < self.best_obj {
                self.best_obj = obj;
                self.best = self.cur;
            }
        }
        fn go(&mut self, r: usize, max_level: usize) {
            if r == REGIONS {
                self.leaf();
                return;
            }
            for l in 0..=max_level {
                self.cur[r] = l;
                self.go(r + 1, l);
            }
        }
    }
    let mut s = Search {
        gain: &gain,
        empty,
        cur: [0; REGIONS],
        best: [0; REGIONS],
        best_obj: 0.0,
    };
    s.go(0, LEVELS);
    s.best.map(kappa)
}

/// The `x ∈ [lo, hi]` at which the falling `f(x)` is `target` (bisection on `ln x`; an
/// end of the range when `f` is beyond `target` over all of it).
fn bisect_log_to(f: impl Fn(f64) -> f64, target: f64, lo: f64, hi: f64) -> f64 {
    let (mut a, mut b) = (lo.ln(), hi.ln());
    if f(lo) <= target {
        return lo;
    }
    if f(hi) >= target {
        return hi;
    }
    for _ in 0..50 {
        let m = 0.5 * (a + b);
        if f(m.exp()) > target {
            a = m;
        } else {
            b = m;
        }
    }
    (0.5 * (a + b)).exp()
}

/// Fraction of NEES values inside the 95 % ellipsoid, and their mean.
fn consistency(nees: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut inside, mut sum, mut n) = (0usize, 0.0, 0usize);
    for v in nees {
        inside += usize::from(v <= CHI2_3_95);
        sum += v;
        n += 1;
    }
    let n = n.max(1) as f64;
    (inside as f64 / n, sum / n)
}

/// Share of the training residuals each axis's model-error term puts inside its ±1.96σ
/// ([`fit_model_error`]).
const AXIS_COVERAGE: f64 = 0.95;
/// The two-sided 95 % point of the standard normal.
const Z_95: f64 = 1.959_964;

/// The catenary's model-error term learnt from training residuals, per axis of the
/// tether's plane ([`fit_plane_error`] with the sensor noise as the known part). Per
/// axis rather than one `s` for all: the residual is not isotropic (on the simulator's
/// training flights one term for all three left the lateral axis at a mean squared
/// normalised error of 1.4 and the vertical at 0.6), and EKF2 weighs each axis by its
/// own variance. `None` without samples.
pub fn fit_model_error(data: &TrainData) -> Option<PlaneModelError> {
    let samples: Vec<PlaneSample> = (0..data.x.len())
        .map(|i| {
            let x = &data.x[i];
            (
                Vector3::from(data.y[i]),
                data.sensor_cov(i),
                x[LENGTH_INPUT],
                Vector3::new(x[0], x[1], x[2]),
            )
        })
        .collect();
    fit_plane_error(&samples)
}

/// A sample of a per-axis fit: error, the covariance already known for it, tether
/// length, position (base frame, m).
type PlaneSample = (Vector3<f64>, Matrix3<f64>, f64, Vector3<f64>);

/// The std per axis of the tether's plane ([`plane_axes`]) by tether length, `s_a(L)`
/// ([`fit_line`]), that puts 95 % of the samples' errors on each axis inside ±1.96 of
/// their std, `e_a² ≤ 1.96² ((R P Rᵀ)_aa + s_a²)` with `P` the known covariance. A share
/// rather than a mean square: the errors are heavy-tailed (a whipping tether, a clamped
/// sample, a held-out flight the GP mispredicts), and a mean square sized on them
/// over-covers the rest (mean NEES 3 put 97–98 % of the catenary's residuals inside the
/// 95 % ellipsoid). `None` without samples.
fn fit_plane_error(samples: &[PlaneSample]) -> Option<PlaneModelError> {
    let rotated: Vec<(Vector3<f64>, Matrix3<f64>, f64)> = samples
        .iter()
        .map(|(e, p, l, pos)| {
            let r = plane_axes(pos);
            (r * e, r * p * r.transpose(), *l)
        })
        .collect();
    let axis = |a: usize| {
        let mut samples: Vec<(f64, f64, f64)> = rotated
            .iter()
            .map(|(e, p, l)| (e[a] * e[a], p[(a, a)], *l))
            .collect();
        fit_line(&mut samples, 1.0 - AXIS_COVERAGE, &|set, s_of| {
            let (mut outside, mut k) = (0usize, 0usize);
            for (e2, v, l) in set {
                let s = s_of(*l);
                let q = e2 / (v + s * s);
                if q.is_finite() {
                    outside += usize::from(q > Z_95 * Z_95);
                    k += 1;
                }
            }
            outside as f64 / k.max(1) as f64
        })
    };
    Some(PlaneModelError {
        lateral: axis(0)?,
        radial: axis(1)?,
        vertical: axis(2)?,
    })
}

/// The shares of the applied correction tried for its own error
/// ([`fit_correction_error`]): 0, 0.1, …, 1.5.
const CORRECTION_SHARES: usize = 16;

/// What the correction leaves unexplained, learnt on the corrected held-out samples
/// (shrinkage `kappa` per region, no covariance scale): for each share `a` of the applied
/// correction `δ = κλμ` in 0, 0.1, …, 1.5, the per-axis plane term ([`fit_plane_error`])
/// on top of the sensor noise, the GP's latent variance, the withheld part and
/// `(aδ)(aδ)ᵀ`; of these the one with the smallest mean Gaussian negative
/// log-likelihood of the held-out errors. The share is the correction's own error: a
/// model that never saw a flight can correct it confidently in the wrong direction (on
/// the simulator's clockwise flights held out), and a term by tether length alone would
/// have to grow everywhere to cover that. `None` when no held-out sample was corrected.
pub fn fit_correction_error(
    samples: &[HeldOutSample],
    kappa: &[f64; REGIONS],
) -> Option<CorrectionError> {
    let none = ModelError {
        floor_m: 0.0,
        per_length: 0.0,
    };
    let mut best: Option<(f64, CorrectionError)> = None;
    for k in 0..CORRECTION_SHARES {
        let known = CorrectionError {
            residual: PlaneModelError::isotropic(none),
            share_of_correction: k as f64 / 10.0,
        };
        let set: Vec<PlaneSample> = samples
            .iter()
            .filter_map(|h| {
                let (e, p) = h.corrected(kappa[h.region], 1.0, Some(&known))?;
                Some((e, p, h.length_m, h.position_m))
            })
            .collect();
        // (None only without corrected samples, the same for every share.)
        let Some(residual) = fit_plane_error(&set) else {
            continue;
        };
        let ce = CorrectionError { residual, ..known };
        let (mut nll, mut n) = (0.0, 0usize);
        for (e, p, l, pos) in &set {
            let c = (p + ce.residual.covariance_m2(pos, *l)).cholesky();
            if let Some(c) = c {
                let log_det: f64 = c.l_dirty().diagonal().iter().map(|d| 2.0 * d.ln()).sum();
                nll += 0.5 * (log_det + e.dot(&c.solve(e)));
                n += 1;
            }
        }
        let nll = nll / n.max(1) as f64;
        if best.as_ref().is_none_or(|(b, _)| nll < *b) {
            best = Some((nll, ce));
        }
    }
    best.map(|(_, ce)| ce)
}

/// The isotropic model-error term of the same residuals ([`fit_length_error`], mean NEES
/// 3): what a model file also records for comparison with the per-axis term.
pub fn fit_isotropic_model_error(data: &TrainData) -> Option<ModelError> {
    let samples: Vec<(Vector3<f64>, Matrix3<f64>, f64)> = (0..data.x.len())
        .map(|i| {
            (
                Vector3::from(data.y[i]),
                data.sensor_cov(i),
                data.x[i][LENGTH_INPUT],
            )
        })
        .collect();
    fit_length_error(samples)
}

/// The per-axis std `s(L) = floor + per_length·L` that, added as `s²I` to each sample's
/// known covariance, makes the mean NEES 3 ([`fit_line`]). Samples are `(error, known
/// covariance, tether length)`; `None` without samples.
pub fn fit_length_error(mut samples: Vec<(Vector3<f64>, Matrix3<f64>, f64)>) -> Option<ModelError> {
    fit_line(&mut samples, 3.0, &|set, s_of| {
        let (mut sum, mut k) = (0.0, 0usize);
        for (e, p, l) in set {
            let s = s_of(*l);
            if let Some(v) = nees(e, &(p + Matrix3::identity() * (s * s))) {
                sum += v;
                k += 1;
            }
        }
        sum / k.max(1) as f64
    })
}

/// A statistic of a set of samples under a std `s(L)` ([`fit_line`]).
type LineStat<S> = dyn Fn(&[S], &dyn Fn(f64) -> f64) -> f64;

/// A std `s(L) = floor + per_length·L` (both ≥ 0) that brings a mean statistic of the
/// samples to `target`: per band of tether length (8 quantile bands) the `s` at which
/// `stat(band, s)` is `target`, a weighted least-squares line through the bands, scaled
/// so the pooled statistic is `target`. `stat(set, s_of)` must fall as `s` grows; each
/// sample's last field is its tether length. `None` without samples.
fn fit_line<A, B>(
    samples: &mut [(A, B, f64)],
    target: f64,
    stat: &LineStat<(A, B, f64)>,
) -> Option<ModelError> {
    let n = samples.len();
    if n == 0 {
        return None;
    }
    samples.sort_by(|a, b| a.2.total_cmp(&b.2));
    let bands = 8.min(n);
    let mut pts = Vec::with_capacity(bands);
    for b in 0..bands {
        let set = &samples[b * n / bands..(b + 1) * n / bands];
        if set.is_empty() {
            continue;
        }
        let l_mean = set.iter().map(|s| s.2).sum::<f64>() / set.len() as f64;
        let s = bisect_log_to(|s| stat(set, &|_| s), target, 1e-4, 1.0);
        pts.push((l_mean, s, set.len() as f64));
    }
    let w: f64 = pts.iter().map(|p| p.2).sum();
    let ml = pts.iter().map(|p| p.0 * p.2).sum::<f64>() / w;
    let ms = pts.iter().map(|p| p.1 * p.2).sum::<f64>() / w;
    let sll: f64 = pts.iter().map(|p| p.2 * (p.0 - ml).powi(2)).sum();
    let sls: f64 = pts.iter().map(|p| p.2 * (p.0 - ml) * (p.1 - ms)).sum();
    let (mut floor_m, mut per_length) = if sll > 0.0 {
        let p = sls / sll;
        (ms - p * ml, p)
    } else {
        (ms, 0.0)
    };
    if per_length < 0.0 {
        (floor_m, per_length) = (ms, 0.0);
    } else if floor_m < 0.0 {
        let slw: f64 = pts.iter().map(|p| p.2 * p.0 * p.1).sum();
        let sl2: f64 = pts.iter().map(|p| p.2 * p.0 * p.0).sum();
        (floor_m, per_length) = (0.0, slw / sl2.max(1e-12));
    }
    if floor_m + per_length <= 0.0 {
        return None;
    }
    let scale = bisect_log_to(
        |m| stat(samples, &|l| m * (floor_m + per_length * l)),
        target,
        1e-2,
        1e2,
    );
    Some(ModelError {
        floor_m: scale * floor_m,
        per_length: scale * per_length,
    })
}

/// A per-axis term as stored, with the isotropic fit of the same errors beside it.
fn plane_error_file(plane: &PlaneModelError, iso: &ModelError) -> ModelErrorFile {
    let line = |e: ModelError| LengthErrorFile {
        floor_m: e.floor_m,
        per_length: e.per_length,
    };
    ModelErrorFile {
        floor_m: iso.floor_m,
        per_length: iso.per_length,
        plane: Some(PlaneErrorFile {
            lateral: line(plane.lateral),
            radial: line(plane.radial),
            vertical: line(plane.vertical),
        }),
    }
}

/// Leave-one-flight-out calibration: each training flight is predicted by a model with
/// the final hyper-parameters and inducing inputs but `q(u)`, coverage map and residual
/// bound built without it, gated by `gate` (shrinkage 1). From the held-out samples: the
/// shrinkage per coverage region ([`regional_shrinkage`]) and the correction's residual
/// error ([`fit_correction_error`]); from all training residuals the catenary model error
/// ([`fit_model_error`]). `progress` gets a [`Phase::HeldOut`] unit per finished flight,
/// then the begin of [`Phase::Covariance`].
pub fn calibrate(
    file: &ModelFile,
    data: &TrainData,
    folds: &Folds,
    gate: &Gate,
    progress: &(dyn Fn(Event) + Sync),
) -> Result<CalibrationFile, TrainError> {
    let gate = Gate {
        shrinkage: 1.0,
        ..*gate
    };
    let nf = folds.flights.len();
    // The inputs the file stores (the rest are zero in `folds.xn`).
    let dim = file.input_kind().map_or(D, |k| k.dim());
    let workers = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .clamp(1, nf);
    let fold = |f: usize| -> Result<Vec<HeldOutSample>, TrainError> {
        let r = folds.flights[f].1.clone();
        let outside = |i: &usize| !r.contains(i);
        let xs: Vec<[f64; D]> = folds
            .sub
            .iter()
            .filter(|i| outside(i))
            .map(|&i| folds.xn[i])
            .collect();
        let x_rest: Vec<[f64; D]> = folds.xn[..r.start]
            .iter()
            .chain(&folds.xn[r.end..])
            .copied()
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(folds.seed.wrapping_add(1 + f as u64));
        let (centres, radii) = coverage_map(&xs, &x_rest, folds.coverage_k, &mut rng);
        let mut ff = file.clone();
        // The fold's own gate is passed to `held_out`; this only satisfies the format.
        ff.calibration = Some(CalibrationFile {
            method: "calibration fold".into(),
            gate: gate_file(&gate),
            shrinkage: 1.0,
            coverage_edges: Vec::new(),
            region_shrinkage: Vec::new(),
            covariance_scale: None,
            model_error: None,
            gp_error: None,
            gp_error_share_of_correction: None,
            flights: Vec::new(),
        });
        ff.coverage = Some(CoverageFile {
            centres: centres.iter().map(|c| c[..dim].to_vec()).collect(),
            radii,
        });
        for (j, o) in ff.outputs.iter_mut().enumerate() {
            (o.q_mean, o.q_chol) = folds.q[j][f].clone();
            let rest = data.y[..r.start].iter().chain(&data.y[r.end..]);
            o.max_abs_residual_m = Some(max_abs_residual(rest, j));
        }
        let model =
            GpModel::from_file(ff, "calibration fold").map_err(|source| TrainError::Fold {
                flight: folds.flights[f].0.clone(),
                source,
            })?;
        let start = r.start;
        let out = held_out(&model, &gate, &data.x[r.clone()], &data.y[r], |i| {
            data.sensor_cov(start + i)
        });
        progress(Event::Unit(Phase::HeldOut));
        Ok(out)
    };
    let held: Vec<Vec<HeldOutSample>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers)
            .map(|w| {
                let fold = &fold;
                scope.spawn(move || {
                    (w..nf)
                        .step_by(workers)
                        .map(|f| (f, fold(f)))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        let mut all: Vec<(usize, Result<Vec<HeldOutSample>, TrainError>)> = handles
            .into_iter()
            .flat_map(|h| h.join().expect("calibration thread panicked"))
            .collect();
        all.sort_by_key(|(f, _)| *f);
        all.into_iter()
            .map(|(_, s)| s)
            .collect::<Result<Vec<_>, _>>()
    })?;
    progress(Event::Begin(Phase::Covariance));
    let sums: Vec<[CvSums; REGIONS]> = held.iter().map(|h| region_sums(h)).collect();
    let kappa = regional_shrinkage(&sums);
    let all: Vec<HeldOutSample> = held.iter().flatten().copied().collect();
    let model_error = fit_model_error(data);
    // What the correction leaves, beyond the sensor noise, the GP's latent variance and
    // the withheld part: fitted on the corrected held-out samples.
    let gp_error = fit_correction_error(&all, &kappa);
    // The version-5 rule, recorded for comparison: one term for all axes by tether
    // length, mean NEES 3, no share of the correction.
    let gp_error_isotropic = fit_length_error(
        all.iter()
            .filter_map(|h| {
                let (e, p) = h.corrected(kappa[h.region], 1.0, None)?;
                let n = Matrix3::from_diagonal(&h.excess_var_m2);
                Some((e, p - n, h.length_m))
            })
            .collect(),
    );
    let rmse = |sse: f64, n: usize| (sse / n.max(1) as f64).sqrt();
    let flights = folds
        .flights
        .iter()
        .zip(&sums)
        .zip(&held)
        .map(|(((name, _), s), h)| {
            let t = total(s);
            let sse = t.c + (0..REGIONS).map(|r| s[r].gain(kappa[r])).sum::<f64>();
            let lambda: f64 = (0..REGIONS).map(|r| kappa[r] * s[r].lambda).sum();
            let cat_cov = |x: &HeldOutSample| {
                let me = model_error.unwrap_or_default();
                x.sensor_m2 + me.covariance_m2(&x.position_m, x.length_m)
            };
            let (cat_in95, cat_nees) =
                consistency(h.iter().filter_map(|x| nees(&x.e, &cat_cov(x))));
            let (gp_in95, gp_nees) = consistency(h.iter().filter_map(|x| {
                match x.corrected(kappa[x.region], 1.0, gp_error.as_ref()) {
                    Some((e, p)) => nees(&e, &p),
                    None => nees(&x.e, &cat_cov(x)),
                }
            }));
            CvFlight {
                source: name.clone(),
                samples: t.n,
                catenary_rmse_m: rmse(t.c, t.n),
                gp_rmse_m: rmse(sse.max(0.0), t.n),
                best_shrinkage: t.best_shrinkage(),
                lambda_mean: lambda / t.n.max(1) as f64,
                catenary_in95: Some(cat_in95),
                catenary_nees: Some(cat_nees),
                gp_in95: Some(gp_in95),
                gp_nees: Some(gp_nees),
            }
        })
        .collect();
    Ok(CalibrationFile {
        method: "leave-one-flight-out: final hyper-parameters and inducing inputs; q(u), coverage map and residual bound without the flight; shrinkage per coverage region (non-increasing, pooled held-out error minimised with every held-out flight no worse); the correction's residual error per axis of the tether's plane by tether length (95 % of each axis's held-out corrected errors inside ±1.96σ) and as a share of the applied correction (held-out likelihood), no covariance scale; catenary model error per axis of the tether's plane from the training residuals (95 % of each axis inside ±1.96σ)".into(),
        gate: gate_file(&gate),
        shrinkage: kappa[0],
        coverage_edges: COVERAGE_EDGES.to_vec(),
        region_shrinkage: kappa.to_vec(),
        covariance_scale: None,
        model_error: model_error
            .zip(fit_isotropic_model_error(data))
            .map(|(m, iso)| plane_error_file(&m, &iso)),
        gp_error: gp_error
            .zip(gp_error_isotropic)
            .map(|(ce, iso)| plane_error_file(&ce.residual, &iso)),
        gp_error_share_of_correction: gp_error.map(|ce| ce.share_of_correction),
        flights,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f(a: f64, b: f64) -> CvSums {
        CvSums {
            a,
            b,
            c: 1.0,
            lambda: 0.0,
            n: 10,
        }
    }

    #[test]
    fn global_shrinkage_is_the_smallest_flight_optimum_within_0_1() {
        assert_eq!(shrinkage(&[f(0.9, 1.0), f(0.6, 1.0)]), 0.6);
        assert_eq!(shrinkage(&[f(2.0, 1.0)]), 1.0);
        assert_eq!(shrinkage(&[f(-0.1, 1.0), f(0.5, 1.0)]), 0.0);
        // A flight the gate withheld everything on does not constrain it.
        assert_eq!(shrinkage(&[f(0.0, 0.0), f(0.8, 1.0)]), 0.8);
        // At its own optimum a/b a flight gains a²/b; at 2a/b it is back to c.
        let s = f(0.3, 0.5);
        assert!((s.sse(0.6) - (1.0 - 0.09 / 0.5)).abs() < 1e-12);
        assert!((s.sse(1.2) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn an_edge_flight_lowers_the_shrinkage_of_its_region_only() {
        let z = CvSums::default();
        // Three typical flights, helped everywhere they were corrected (regions 0 and 3).
        let typical = [f(0.9, 1.0), z, z, f(0.2, 0.2), z];
        // The edge flight: helped a little where covered, made worse far out (region 3).
        let edge = [f(0.05, 0.1), z, z, f(-0.3, 0.6), z];
        let k = regional_shrinkage(&[typical, typical, typical, edge]);
        // The global rule switches everything off ...
        let totals: Vec<CvSums> = [typical, typical, typical, edge]
            .iter()
            .map(total)
            .collect();
        assert_eq!(shrinkage(&totals), 0.0);
        // ... the regional one keeps the covered region and cuts the far one.
        assert!(k[0] >= 0.85, "{k:?}");
        assert_eq!(k[3], 0.0, "{k:?}");
        assert!(k.windows(2).all(|w| w[0] >= w[1]), "non-increasing {k:?}");
        for s in [typical, edge] {
            let d: f64 = (0..REGIONS).map(|r| s[r].gain(k[r])).sum();
            assert!(d <= 0.0, "a flight got worse: {d}");
        }
        // A flight anti-correlated where it is covered forces the correction off there.
        let bad = [f(-0.1, 1.0), z, z, z, z];
        assert_eq!(regional_shrinkage(&[typical, bad]), [0.0; REGIONS]);
        assert_eq!(region_of(0.5), 0);
        assert_eq!(region_of(0.6), 0);
        assert_eq!(region_of(0.9), 2);
        assert_eq!(region_of(7.0), REGIONS - 1);
    }

    fn sample(e: [f64; 3], mu: [f64; 3], lambda: f64, var: f64) -> HeldOutSample {
        HeldOutSample {
            e: Vector3::from(e),
            mu: Vector3::from(mu),
            lambda,
            region: 0,
            latent_var_m2: Vector3::repeat(var),
            excess_var_m2: Vector3::zeros(),
            sensor_m2: Matrix3::identity() * 1e-6,
            length_m: 3.0,
            position_m: Vector3::new(2.0, 0.0, 2.0),
        }
    }

    #[test]
    fn the_corrections_own_error_is_learnt_as_a_share_of_it() {
        use rand::Rng;
        use rand_distr::StandardNormal;
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut z = || rng.sample::<f64, _>(StandardNormal);
        // Corrections of 0–10 cm, applied fully, wrong by half of themselves along their
        // direction, plus 1 cm per axis that has nothing to do with them.
        let samples: Vec<HeldOutSample> = (0..40_000)
            .map(|_| {
                let size = 0.1 * z().abs().min(3.0) / 3.0;
                let mu = Vector3::new(z(), z(), z()).normalize() * size;
                let left = mu * (0.5 * z()) + Vector3::new(z(), z(), z()) * 0.01;
                sample((mu + left).into(), mu.into(), 1.0, 1e-10)
            })
            .collect();
        let ce = fit_correction_error(&samples, &[1.0; REGIONS]).unwrap();
        assert!((ce.share_of_correction - 0.5).abs() <= 0.1, "{ce:?}");
        for a in ce.residual.axes() {
            assert!((a.floor_m / 0.01 - 1.0).abs() < 0.15, "{ce:?}");
        }
        // The corrected samples' errors, with it: about 95 % inside the 95 % ellipsoid;
        // with the plane term alone (no share) the large corrections fall outside.
        let share = |ce: &CorrectionError| {
            let inside = samples
                .iter()
                .filter(|h| {
                    let (e, p) = h.corrected(1.0, 1.0, Some(ce)).unwrap();
                    nees(&e, &p).unwrap() <= CHI2_3_95
                })
                .count();
            inside as f64 / samples.len() as f64
        };
        let with = share(&ce);
        assert!((0.93..0.975).contains(&with), "{with}");
        let without = share(&CorrectionError {
            share_of_correction: 0.0,
            ..ce
        });
        assert!(without < with - 0.03, "{without} vs {with}");
        // Nothing corrected: nothing learnt.
        let none: Vec<HeldOutSample> = samples
            .iter()
            .map(|s| HeldOutSample { lambda: 0.0, ..*s })
            .collect();
        assert_eq!(fit_correction_error(&none, &[1.0; REGIONS]), None);
    }

    #[test]
    fn model_error_is_recovered_per_axis_of_the_tethers_plane() {
        use rand::Rng;
        use rand_distr::StandardNormal;
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut d = TrainData::default();
        d.start_flight("a");
        // Residuals drawn per axis of the plane through the drone, the drone all around
        // the base: lateral 0.008 L, radial 0.010 + 0.002 L, vertical 0.006 + 0.004 L.
        let truth = [(0.0, 0.008), (0.010, 0.002), (0.006, 0.004)];
        for _ in 0..60_000 {
            let l: f64 = rng.random_range(1.5..5.0);
            let az: f64 = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            let p = Vector3::new(0.7 * l * az.cos(), 0.7 * l * az.sin(), 0.7 * l);
            let mut x = [0.0; D];
            x[..3].copy_from_slice(p.as_slice());
            x[LENGTH_INPUT] = l;
            let e_plane = Vector3::from_fn(|a, _| {
                (truth[a].0 + truth[a].1 * l) * rng.sample::<f64, _>(StandardNormal)
            });
            let e = plane_axes(&p).transpose() * e_plane;
            d.x.push(x);
            d.y.push([e.x, e.y, e.z]);
            d.sensor_cov_m2.push([1e-8, 0.0, 0.0, 1e-8, 0.0, 1e-8]);
        }
        let m = fit_model_error(&d).unwrap();
        for (got, want) in m.axes().iter().zip(truth) {
            let at = |e: (f64, f64), l: f64| e.0 + e.1 * l;
            for l in [2.0, 4.5] {
                let (g, w) = (at((got.floor_m, got.per_length), l), at(want, l));
                assert!((g / w - 1.0).abs() < 0.05, "{m:?} at L = {l}: {g} for {w}");
            }
        }
        assert!(!m.is_isotropic());
        // The isotropic fit of the same residuals: one term, the three axes' RMS.
        let iso = fit_isotropic_model_error(&d).unwrap();
        let s3 = iso.floor_m + iso.per_length * 3.0;
        assert!(s3 > 0.018 && s3 < 0.0215, "{iso:?}"); // the RMS of the three: 0.0196
        assert_eq!(fit_model_error(&TrainData::default()), None);
        assert_eq!(fit_isotropic_model_error(&TrainData::default()), None);
    }

    #[test]
    fn the_planes_axes_turn_with_the_drone_and_an_isotropic_term_does_not() {
        let r = plane_axes(&Vector3::new(0.0, 2.0, 1.0));
        // Drone on +y: across the plane is −x, along it +y.
        assert!((r.row(0) - Vector3::new(-1.0, 0.0, 0.0).transpose()).norm() < 1e-12);
        assert!((r.row(1) - Vector3::new(0.0, 1.0, 0.0).transpose()).norm() < 1e-12);
        assert_eq!(
            plane_axes(&Vector3::new(0.0, 0.0, 3.0)),
            plane_axes(&Vector3::new(1.0, 0.0, 0.0))
        );
        let line = |floor_m, per_length| ModelError {
            floor_m,
            per_length,
        };
        let me = PlaneModelError {
            lateral: line(0.01, 0.0),
            radial: line(0.02, 0.0),
            vertical: line(0.03, 0.0),
        };
        let c = me.covariance_m2(&Vector3::new(0.0, 2.0, 1.0), 3.0);
        assert!((c[(0, 0)] - 1e-4).abs() < 1e-12 && (c[(1, 1)] - 4e-4).abs() < 1e-12);
        assert!((c[(2, 2)] - 9e-4).abs() < 1e-12 && c[(0, 1)].abs() < 1e-12);
        let iso = PlaneModelError::isotropic(line(0.005, 0.01));
        assert_eq!(
            iso.covariance_m2(&Vector3::new(1.0, 1.0, 1.0), 3.0),
            Matrix3::identity() * iso.lateral.variance_m2(3.0)
        );
    }
}
