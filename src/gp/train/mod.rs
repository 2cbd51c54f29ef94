//! Sparse-GP training (paper section III-C): k-means++ initialisation, then Adam on the
//! collapsed variational bound (Titsias 2009), then the closed-form optimal `q(u)` on all
//! data, stored whitened in the [`crate::gp`] model format. Pure: time is data (the date
//! is passed in), progress is a callback, randomness comes from the seed.
//!
//! Why the collapsed bound rather than mini-batch SVGP: for Gaussian noise the optimal
//! `q(u)` is analytic, so the bound depends only on the kernel hyper-parameters, the noise
//! and the inducing inputs (8 + 7m numbers instead of also the m + m(m+1)/2 variational
//! ones). Its value and exact gradient are functions of `P = K_uf K_fu` and `b = K_uf y`,
//! so one step costs two `m × m × n` matrix products, has no gradient noise, and the
//! final `q(u)` is the exact optimum of the SVGP ELBO for those hyper-parameters (the
//! collapsed bound *is* the SVGP ELBO at that `q(u)`). The hyper-parameters and inducing
//! inputs are fitted on a seeded subsample of `batch` points (each Adam step = one pass
//! over it, counted as an epoch); `q(u)` and the reported ELBO use every sample.
//!
//! Bound, with `K = K_uu + jitter·I = L Lᵀ`, `A = L⁻¹ P L⁻ᵀ`, `B = I + βA` (β = 1/σ²),
//! `c = L⁻¹ b`: `F = −n/2 ln 2π + n/2 ln β − ½ ln|B| − β/2 yᵀy + β²/2 cᵀB⁻¹c −
//! β/2 (n s² − tr A)`. Its gradients with respect to `K`, `P`, `b` and β are written in
//! whitened form (`L⁻ᵀ(·)L⁻¹` of small matrices) and chained through the kernel.

// Index loops mirror the formulas (sums over d, j, k); iterator chains would hide them.
#![allow(clippy::needless_range_loop)]

use crate::estimator::catenary::TetherMeasurement;
use crate::estimator::pipeline::Pipeline;
use crate::flightlog::LogRow;
use crate::gp::{
    CalibrationFile, CoverageFile, CvFlight, Gate, GateFile, GpModel, KernelKind, ModelFile,
    OutputFile, TrainingMeta, EARTH_GRAVITY_MPS2, FORMAT, INPUT_DIM, INPUT_NAMES, OUTPUT_DIM,
    VERSION,
};
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const D: usize = INPUT_DIM;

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
        source: crate::gp::GpError,
    },
    /// Fewer samples than inducing points (or none).
    #[error("{samples} training samples with ground truth, need at least {needed}")]
    TooFewSamples {
        /// Samples available.
        samples: usize,
        /// Samples needed.
        needed: usize,
    },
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
        }
    }
}

/// Training inputs and targets (raw units).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrainData {
    /// Inputs `[x, y, z, alpha_o, beta_o, beta_d, L]`.
    pub x: Vec<[f64; D]>,
    /// Residuals `gt − catenary` (m).
    pub y: Vec<[f64; OUTPUT_DIM]>,
    /// Index of the first sample of each flight, ascending (the calibration holds out one
    /// flight at a time).
    pub flight_starts: Vec<usize>,
    /// Name of each flight (its log's file name), parallel to `flight_starts`.
    pub flight_names: Vec<String>,
}

impl TrainData {
    /// Appends the residual samples of a log: every row with ground truth whose catenary
    /// estimate succeeded (the pipeline must have no corrector).
    pub fn extend_from_log(&mut self, name: &str, rows: &[LogRow], pipe: &Pipeline) {
        self.start_flight(name);
        for row in rows {
            let (Some(gt), Some(s)) = (row.gt_m, row.sample()) else {
                continue;
            };
            let Ok(e) = pipe.estimate(&s) else { continue };
            let m = TetherMeasurement {
                alpha_o_rad: s.alpha_o_rad,
                beta_o_rad: s.beta_o_rad,
                beta_d_rad: e.beta_d_rad,
                length_m: s.length_m,
            };
            let p = e.catenary_m;
            let x = crate::gp::input_vector(&p, &m);
            let y = [gt[0] - p.x, gt[1] - p.y, gt[2] - p.z];
            if x.iter().chain(&y).all(|v| v.is_finite()) {
                self.x.push(x);
                self.y.push(y);
            }
        }
    }

    /// Marks the start of a new flight: the samples pushed from now on belong to it.
    pub fn start_flight(&mut self, name: &str) {
        self.flight_starts.push(self.x.len());
        self.flight_names.push(name.to_string());
    }

    /// Names and sample ranges of the flights that have samples (samples pushed before
    /// the first [`TrainData::start_flight`] form a flight of their own).
    pub fn flights(&self) -> Vec<(String, std::ops::Range<usize>)> {
        let mut starts: Vec<(String, usize)> = self
            .flight_names
            .iter()
            .cloned()
            .zip(self.flight_starts.iter().copied())
            .collect();
        if starts.first().map(|s| s.1) != Some(0) {
            starts.insert(0, ("(unnamed)".into(), 0));
        }
        let ends: Vec<usize> = starts
            .iter()
            .skip(1)
            .map(|s| s.1)
            .chain([self.x.len()])
            .collect();
        starts
            .into_iter()
            .zip(ends)
            .filter(|((_, a), b)| b > a)
            .map(|((name, a), b)| (name, a..b))
            .collect()
    }

    /// FNV-1a 64 hash of all inputs and targets (bit patterns), hex.
    pub fn hash(&self) -> String {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for (x, y) in self.x.iter().zip(&self.y) {
            for v in x.iter().chain(y) {
                for byte in v.to_bits().to_le_bytes() {
                    h ^= u64::from(byte);
                    h = h.wrapping_mul(0x0000_0100_0000_01b3);
                }
            }
        }
        format!("{h:016x}")
    }
}

/// Mean and standard deviation (floored) of columns.
fn moments<const N: usize>(rows: &[[f64; N]], floor: f64) -> ([f64; N], [f64; N]) {
    let n = rows.len().max(1) as f64;
    let mut mean = [0.0; N];
    for r in rows {
        for d in 0..N {
            mean[d] += r[d] / n;
        }
    }
    let mut sd = [0.0; N];
    for r in rows {
        for d in 0..N {
            sd[d] += (r[d] - mean[d]).powi(2) / n;
        }
    }
    (mean, sd.map(|v| v.sqrt().max(floor)))
}

/// k-means++ seeding followed by Lloyd iterations; returns `k` centres (row-major).
pub fn kmeans(x: &[[f64; D]], k: usize, iters: usize, rng: &mut ChaCha8Rng) -> Vec<[f64; D]> {
    let d2 = |a: &[f64; D], b: &[f64; D]| -> f64 { (0..D).map(|i| (a[i] - b[i]).powi(2)).sum() };
    let mut centres = vec![x[rng.random_range(0..x.len())]];
    let mut best: Vec<f64> = x.iter().map(|p| d2(p, &centres[0])).collect();
    while centres.len() < k {
        let total: f64 = best.iter().sum();
        let next = if total > 0.0 {
            let mut t = rng.random::<f64>() * total;
            let mut idx = x.len() - 1;
            for (i, b) in best.iter().enumerate() {
                t -= b;
                if t <= 0.0 {
                    idx = i;
                    break;
                }
            }
            idx
        } else {
            rng.random_range(0..x.len())
        };
        let c = x[next];
        for (b, p) in best.iter_mut().zip(x) {
            *b = b.min(d2(p, &c));
        }
        centres.push(c);
    }
    for _ in 0..iters {
        let mut sum = vec![[0.0; D]; k];
        let mut cnt = vec![0usize; k];
        for p in x {
            let j = nearest(&centres, p).0;
            cnt[j] += 1;
            for d in 0..D {
                sum[j][d] += p[d];
            }
        }
        for j in 0..k {
            if cnt[j] > 0 {
                centres[j] = sum[j].map(|s| s / cnt[j] as f64);
            }
        }
    }
    centres
}

/// Quantile of the distances to its centre that defines a coverage cluster's radius: a
/// maximum would let a few transit samples (take-off, landing) inflate a cluster over
/// space the training never flew.
pub const COVERAGE_QUANTILE: f64 = 0.9;
/// Largest coverage radius, in medians of all radii.
pub const COVERAGE_RADIUS_CAP: f64 = 2.0;

/// Coverage map (`gp` module docs): `k` k-means centres of the subsample `xs`, and for
/// each the [`COVERAGE_QUANTILE`] of the distances of all inputs `x` assigned to it.
pub fn coverage_map(
    xs: &[[f64; D]],
    x: &[[f64; D]],
    k: usize,
    rng: &mut ChaCha8Rng,
) -> (Vec<[f64; D]>, Vec<f64>) {
    let centres = kmeans(xs, k.min(xs.len()), 20, rng);
    let mut dist: Vec<Vec<f64>> = vec![Vec::new(); centres.len()];
    for p in x {
        let (j, d2) = nearest(&centres, p);
        dist[j].push(d2.sqrt());
    }
    let mut keep_c = Vec::new();
    let mut radii = Vec::new();
    for (c, mut d) in centres.into_iter().zip(dist) {
        if d.len() < 5 {
            continue; // an outlier's own cluster covers nothing
        }
        d.sort_by(f64::total_cmp);
        let r = d[((COVERAGE_QUANTILE * (d.len() - 1) as f64).round()) as usize];
        keep_c.push(c);
        radii.push(r.max(1e-3));
    }
    // A sparse cluster (transits, the azimuth wrap) can still have a huge radius, and one
    // such cluster would cover everything: cap the radii at COVERAGE_RADIUS_CAP medians.
    let mut sorted = radii.clone();
    sorted.sort_by(f64::total_cmp);
    let cap = COVERAGE_RADIUS_CAP * sorted.get(sorted.len() / 2).copied().unwrap_or(1.0);
    let radii = radii.into_iter().map(|r| r.min(cap)).collect();
    (keep_c, radii)
}

/// Index and squared distance of the nearest centre.
fn nearest(centres: &[[f64; D]], p: &[f64; D]) -> (usize, f64) {
    let mut best = (0, f64::INFINITY);
    for (j, c) in centres.iter().enumerate() {
        let mut s = 0.0;
        for d in 0..D {
            s += (p[d] - c[d]).powi(2);
        }
        if s < best.1 {
            best = (j, s);
        }
    }
    best
}

/// Hyper-parameters of one output (normalised units).
#[derive(Debug, Clone, PartialEq)]
pub struct Hyper {
    /// `ln s²`.
    pub log_var: f64,
    /// `ln ℓ_d`.
    pub log_ls: [f64; D],
    /// `ln σ²` (noise).
    pub log_noise: f64,
    /// Inducing inputs, `m` rows.
    pub z: Vec<[f64; D]>,
}

impl Hyper {
    fn to_vec(&self) -> Vec<f64> {
        let mut v = vec![self.log_var];
        v.extend_from_slice(&self.log_ls);
        v.push(self.log_noise);
        for r in &self.z {
            v.extend_from_slice(r);
        }
        v
    }
    fn from_vec(v: &[f64]) -> Hyper {
        Hyper {
            log_var: v[0],
            log_ls: std::array::from_fn(|d| v[1 + d]),
            log_noise: v[1 + D],
            z: v[2 + D..]
                .chunks_exact(D)
                .map(|r| std::array::from_fn(|d| r[d]))
                .collect(),
        }
    }
}

/// Sufficient statistics of the data for one output: `P = K_uf K_fu`, `b = K_uf y`.
struct Stats {
    kuu: DMatrix<f64>,
    p: DMatrix<f64>,
    b: DVector<f64>,
    yy: f64,
    n: f64,
}

/// `K_uf` for inputs `x` (m × n).
fn kuf(h: &Hyper, kind: KernelKind, x: &[[f64; D]]) -> DMatrix<f64> {
    let s2 = h.log_var.exp();
    let inv_ls: [f64; D] = h.log_ls.map(|l| (-l).exp());
    let zs: Vec<[f64; D]> =
        h.z.iter()
            .map(|r| std::array::from_fn(|d| r[d] * inv_ls[d]))
            .collect();
    let m = zs.len();
    let mut k = DMatrix::zeros(m, x.len());
    for (i, p) in x.iter().enumerate() {
        let ps: [f64; D] = std::array::from_fn(|d| p[d] * inv_ls[d]);
        let col = k.column_mut(i);
        for (kj, z) in col.into_iter().zip(&zs) {
            let mut u = 0.0;
            for d in 0..D {
                u += (z[d] - ps[d]).powi(2);
            }
            *kj = s2 * kind.f(u);
        }
    }
    k
}

fn kuu(h: &Hyper, kind: KernelKind, jitter: f64) -> DMatrix<f64> {
    let mut k = kuf(h, kind, &h.z);
    for i in 0..k.nrows() {
        k[(i, i)] += jitter;
    }
    // Exact symmetry (the kernel is symmetric up to rounding).
    (&k + k.transpose()) * 0.5
}

/// The data part of [`Stats`] for one block of samples (one flight); additive over
/// blocks, so the statistics without a flight are the total minus the flight's.
#[derive(Clone)]
struct DataStats {
    p: DMatrix<f64>,
    b: DVector<f64>,
    yy: f64,
    n: f64,
}

impl DataStats {
    fn of(h: &Hyper, kind: KernelKind, x: &[[f64; D]], y: &[f64]) -> DataStats {
        let m = h.z.len();
        let mut p = DMatrix::zeros(m, m);
        let mut b = DVector::zeros(m);
        for (xc, yc) in x.chunks(8192).zip(y.chunks(8192)) {
            let k = kuf(h, kind, xc);
            p += &k * k.transpose();
            b += &k * DVector::from_column_slice(yc);
        }
        DataStats {
            p: (&p + p.transpose()) * 0.5,
            b,
            yy: y.iter().map(|v| v * v).sum(),
            n: x.len() as f64,
        }
    }

    /// `self + sign·other`.
    fn add(&self, other: &DataStats, sign: f64) -> DataStats {
        DataStats {
            p: &self.p + &other.p * sign,
            b: &self.b + &other.b * sign,
            yy: self.yy + sign * other.yy,
            n: self.n + sign * other.n,
        }
    }

    fn with_kuu(self, h: &Hyper, kind: KernelKind, jitter: f64) -> Stats {
        Stats {
            kuu: kuu(h, kind, jitter),
            p: self.p,
            b: self.b,
            yy: self.yy,
            n: self.n,
        }
    }
}

/// The pieces of the bound shared by its value, its gradient and `q(u)`.
struct Solved {
    l: DMatrix<f64>,
    a: DMatrix<f64>,
    b_mat: DMatrix<f64>,
    lb: nalgebra::Cholesky<f64, nalgebra::Dyn>,
    c: DVector<f64>,
    w: DVector<f64>,
    elbo: f64,
}

fn solve(h: &Hyper, s: &Stats) -> Option<Solved> {
    let beta = (-h.log_noise).exp();
    let s2 = h.log_var.exp();
    let m = s.kuu.nrows();
    let l = s.kuu.clone().cholesky()?.l();
    let x = l.solve_lower_triangular(&s.p)?;
    let a = l.solve_lower_triangular(&x.transpose())?;
    let a = (&a + a.transpose()) * 0.5;
    let b_mat = DMatrix::identity(m, m) + &a * beta;
    let lb = b_mat.clone().cholesky()?;
    let c = l.solve_lower_triangular(&s.b)?;
    let w = lb.solve(&c);
    let logdet_b: f64 = 2.0 * lb.l_dirty().diagonal().iter().map(|v| v.ln()).sum::<f64>();
    let n = s.n;
    let elbo = -0.5 * n * (2.0 * std::f64::consts::PI).ln() + 0.5 * n * beta.ln()
        - 0.5 * logdet_b
        - 0.5 * beta * s.yy
        + 0.5 * beta * beta * c.dot(&w)
        - 0.5 * beta * (n * s2 - a.trace());
    Some(Solved {
        l,
        a,
        b_mat,
        lb,
        c,
        w,
        elbo,
    })
}

/// `L⁻ᵀ M L⁻¹` for symmetric `M`.
fn unwhiten(l: &DMatrix<f64>, mm: &DMatrix<f64>) -> DMatrix<f64> {
    let y = l.tr_solve_lower_triangular(mm).expect("factor is regular");
    let g = l
        .tr_solve_lower_triangular(&y.transpose())
        .expect("factor is regular");
    (&g + g.transpose()) * 0.5
}

/// The collapsed bound of one output on `(x, y)` (normalised), and optionally its gradient
/// in the layout of [`Hyper`]'s parameter vector.
pub fn bound(
    h: &Hyper,
    kind: KernelKind,
    jitter: f64,
    x: &[[f64; D]],
    y: &[f64],
    want_grad: bool,
) -> Option<(f64, Option<Vec<f64>>)> {
    let kuf_m = kuf(h, kind, x);
    let m = h.z.len();
    let p = &kuf_m * kuf_m.transpose();
    let st = Stats {
        kuu: kuu(h, kind, jitter),
        p: (&p + p.transpose()) * 0.5,
        b: &kuf_m * DVector::from_column_slice(y),
        yy: y.iter().map(|v| v * v).sum(),
        n: x.len() as f64,
    };
    let sv = solve(h, &st)?;
    if !want_grad {
        return Some((sv.elbo, None));
    }
    let beta = (-h.log_noise).exp();
    let s2 = h.log_var.exp();
    let n = st.n;
    let eye = DMatrix::<f64>::identity(m, m);
    let binv = sv.lb.inverse();
    let wwt = &sv.w * sv.w.transpose();
    let mk = (&eye * 2.0 - &binv - &sv.b_mat) * 0.5 - &wwt * (0.5 * beta * beta);
    let mp = (&eye - &binv) * (0.5 * beta) - &wwt * (0.5 * beta * beta * beta);
    let gk = unwhiten(&sv.l, &mk);
    let gp = unwhiten(&sv.l, &mp);
    let v = sv.l.tr_solve_lower_triangular(&sv.w)?;
    let dbeta = n / (2.0 * beta) - 0.5 * (&binv * &sv.a).trace() - 0.5 * st.yy
        + beta * sv.c.dot(&sv.w)
        - 0.5 * beta * beta * sv.w.dot(&(&sv.a * &sv.w))
        - 0.5 * n * s2
        + 0.5 * sv.a.trace();
    // dF/dK_uf = 2 G_P K_uf + β² v yᵀ.
    let mut wk = (&gp * &kuf_m) * 2.0;
    for (i, yi) in y.iter().enumerate() {
        let mut col = wk.column_mut(i);
        col.axpy(beta * beta * yi, &v, 1.0);
    }
    let inv_ls2: [f64; D] = h.log_ls.map(|l| (-2.0 * l).exp());
    let mut g = vec![0.0; 2 + D + m * D];
    // Signal variance: every kernel entry is proportional to s².
    let kuu_nj = &st.kuu - &eye * jitter;
    g[0] = gk.component_mul(&kuu_nj).sum() + wk.component_mul(&kuf_m).sum() - 0.5 * beta * n * s2;
    g[1 + D] = -beta * dbeta;
    // E = dF/dK ⊙ s² f'(u), for K_uf and K_uu.
    let inv_ls: [f64; D] = h.log_ls.map(|l| (-l).exp());
    let zs: Vec<[f64; D]> =
        h.z.iter()
            .map(|r| std::array::from_fn(|d| r[d] * inv_ls[d]))
            .collect();
    let mut e = wk;
    for (i, p) in x.iter().enumerate() {
        let ps: [f64; D] = std::array::from_fn(|d| p[d] * inv_ls[d]);
        for (j, z) in zs.iter().enumerate() {
            let u: f64 = (0..D).map(|d| (z[d] - ps[d]).powi(2)).sum();
            e[(j, i)] *= s2 * kind.df(u);
        }
    }
    let xm = DMatrix::from_fn(x.len(), D, |i, d| x[i][d]);
    let x2 = xm.map(|v| v * v);
    let ex = &e * &xm;
    let ex2 = &e * &x2;
    let erow: Vec<f64> = (0..m).map(|j| e.row(j).sum()).collect();
    let mut ek = gk;
    for j in 0..m {
        for k in 0..m {
            let u: f64 = (0..D).map(|d| (zs[j][d] - zs[k][d]).powi(2)).sum();
            ek[(j, k)] *= s2 * kind.df(u);
        }
    }
    let zm = DMatrix::from_fn(m, D, |j, d| h.z[j][d]);
    let ekz = &ek * &zm;
    let ekrow: Vec<f64> = (0..m).map(|j| ek.row(j).sum()).collect();
    for d in 0..D {
        let mut gl = 0.0;
        for j in 0..m {
            let z = h.z[j][d];
            // Through K_uf.
            gl += -2.0 * inv_ls2[d] * (z * z * erow[j] - 2.0 * z * ex[(j, d)] + ex2[(j, d)]);
            g[2 + D + j * D + d] = 2.0 * inv_ls2[d] * (z * erow[j] - ex[(j, d)])
                + 4.0 * inv_ls2[d] * (z * ekrow[j] - ekz[(j, d)]);
            // Through K_uu: Σ_k E_K[j,k] (z_jd − z_kd)².
            for k in 0..m {
                gl += -2.0 * inv_ls2[d] * ek[(j, k)] * (z - h.z[k][d]).powi(2);
            }
        }
        g[1 + d] = gl;
    }
    Some((sv.elbo, Some(g)))
}

/// Adam state.
struct Adam {
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
    lr: f64,
}

impl Adam {
    fn step(&mut self, theta: &mut [f64], grad: &[f64]) {
        let (b1, b2, eps): (f64, f64, f64) = (0.9, 0.999, 1e-8);
        self.t += 1;
        let c1 = 1.0 - b1.powi(self.t);
        let c2 = 1.0 - b2.powi(self.t);
        for i in 0..theta.len() {
            // Ascent on the bound.
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * grad[i];
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * grad[i] * grad[i];
            theta[i] += self.lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + eps);
        }
    }
}

/// Fits one output's hyper-parameters and inducing inputs; returns them and the last bound.
pub fn fit_output(
    init: Hyper,
    kind: KernelKind,
    opts: &TrainOptions,
    x: &[[f64; D]],
    y: &[f64],
    progress: &(dyn Fn(usize, f64) + Sync),
) -> Result<(Hyper, f64), &'static str> {
    let mut theta = init.to_vec();
    let mut adam = Adam {
        m: vec![0.0; theta.len()],
        v: vec![0.0; theta.len()],
        t: 0,
        lr: opts.learning_rate,
    };
    let n = x.len() as f64;
    let mut best = (init.clone(), f64::NEG_INFINITY);
    for step in 0..opts.epochs {
        let h = Hyper::from_vec(&theta);
        let Some((f, Some(g))) = bound(&h, kind, opts.jitter, x, y, true) else {
            // Numerical failure: keep the best parameters so far.
            break;
        };
        if !(f.is_finite() && g.iter().all(|v| v.is_finite())) {
            break;
        }
        if f > best.1 {
            best = (h, f);
        }
        progress(step, f / n);
        let g: Vec<f64> = g.iter().map(|v| v / n).collect();
        adam.step(&mut theta, &g);
        // Keep the noise above a floor (normalised units) and length-scales sane.
        theta[1 + D] = theta[1 + D].max((1e-6f64).ln());
        for d in 0..D {
            theta[1 + d] = theta[1 + d].clamp((1e-3f64).ln(), (1e3f64).ln());
        }
        theta[0] = theta[0].clamp((1e-4f64).ln(), (1e4f64).ln());
    }
    if best.1 == f64::NEG_INFINITY {
        return Err("bound");
    }
    Ok(best)
}

/// Optimal whitened `q(u)` for all data, and the bound there: `S_w = B⁻¹`,
/// `m_w = β B⁻¹ L⁻¹ b`.
pub fn optimal_q(
    h: &Hyper,
    kind: KernelKind,
    jitter: f64,
    x: &[[f64; D]],
    y: &[f64],
) -> Option<(DVector<f64>, DMatrix<f64>, f64)> {
    q_from_stats(h, &DataStats::of(h, kind, x, y).with_kuu(h, kind, jitter))
}

/// Optimal whitened `q(u)` and the bound for given statistics.
fn q_from_stats(h: &Hyper, st: &Stats) -> Option<(DVector<f64>, DMatrix<f64>, f64)> {
    let sv = solve(h, st)?;
    let beta = (-h.log_noise).exp();
    let q_mean = &sv.w * beta;
    let sw = sv.lb.inverse();
    let ls = ((&sw + sw.transpose()) * 0.5).cholesky()?.l();
    Some((q_mean, ls, sv.elbo))
}

/// Trains a model on `data`. `date` and `sources` go into the metadata; `progress` is
/// called with `(output, step, bound per sample)` from worker threads. Ends with the
/// leave-one-flight-out calibration of the gate's shrinkage ([`calibrate`]).
pub fn train(
    data: &TrainData,
    opts: &TrainOptions,
    date: &str,
    sources: Vec<String>,
    progress: &(dyn Fn(usize, usize, f64) + Sync),
) -> Result<ModelFile, TrainError> {
    let n = data.x.len();
    let needed = opts.inducing.max(1) * 2;
    if n < needed {
        return Err(TrainError::TooFewSamples { samples: n, needed });
    }
    let flights = data.flights();
    if flights.len() < 2 {
        return Err(TrainError::TooFewFlights {
            flights: flights.len(),
        });
    }
    let (in_mean, in_sd) = moments(&data.x, 1e-9);
    let (out_mean, out_sd) = moments(&data.y, 1e-6);
    let xn: Vec<[f64; D]> = data
        .x
        .iter()
        .map(|r| std::array::from_fn(|d| (r[d] - in_mean[d]) / in_sd[d]))
        .collect();
    let yn: Vec<[f64; OUTPUT_DIM]> = data
        .y
        .iter()
        .map(|r| std::array::from_fn(|j| (r[j] - out_mean[j]) / out_sd[j]))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    // Seeded subsample (partial Fisher–Yates).
    let mut idx: Vec<usize> = (0..n).collect();
    let ns = opts.batch.clamp(needed.min(n), n);
    for i in 0..ns {
        let j = rng.random_range(i..n);
        idx.swap(i, j);
    }
    let sub: Vec<usize> = idx[..ns].to_vec();
    let xs: Vec<[f64; D]> = sub.iter().map(|&i| xn[i]).collect();
    let centres = kmeans(&xs, opts.inducing, 20, &mut rng);
    let (cov_centres, radii) = coverage_map(&xs, &xn, 2 * opts.inducing, &mut rng);
    let init = Hyper {
        log_var: 0.0,
        log_ls: [0.0; D],
        log_noise: (0.1f64).ln(),
        z: centres.clone(),
    };
    let ranges: Vec<std::ops::Range<usize>> = flights.iter().map(|(_, r)| r.clone()).collect();
    type Fitted = (OutputFile, f64, Vec<FoldQ>);
    let results: Vec<Result<Fitted, TrainError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..OUTPUT_DIM)
            .map(|j| {
                let (xs, xn, yn, init, ranges) = (&xs, &xn, &yn, init.clone(), &ranges);
                let ys: Vec<f64> = sub.iter().map(|&i| yn[i][j]).collect();
                scope.spawn(move || -> Result<Fitted, TrainError> {
                    let numerical = |what| TrainError::Numerical { output: j, what };
                    let kind = opts.kernel;
                    let (h, _) = fit_output(init, kind, opts, xs, &ys, &|s, f| progress(j, s, f))
                        .map_err(|_| numerical("K_uu or B"))?;
                    let yall: Vec<f64> = yn.iter().map(|r| r[j]).collect();
                    // One pass over the data, flight by flight: the statistics without a
                    // flight are the total minus that flight's.
                    let per: Vec<DataStats> = ranges
                        .iter()
                        .map(|r| DataStats::of(&h, kind, &xn[r.clone()], &yall[r.clone()]))
                        .collect();
                    let total = per[1..]
                        .iter()
                        .fold(per[0].clone(), |acc, s| acc.add(s, 1.0));
                    let q_of = |st: DataStats| {
                        q_from_stats(&h, &st.with_kuu(&h, kind, opts.jitter))
                            .map(|(qm, ls, elbo)| (qm.as_slice().to_vec(), chol_rows(&ls), elbo))
                    };
                    let (q_mean, q_chol, elbo) =
                        q_of(total.clone()).ok_or(numerical("optimal q(u)"))?;
                    let folds = per
                        .iter()
                        .map(|pf| {
                            q_of(total.add(pf, -1.0))
                                .map(|(qm, qc, _)| (qm, qc))
                                .ok_or(numerical("optimal q(u) without one flight"))
                        })
                        .collect::<Result<Vec<_>, _>>()?;
                    let max_abs = max_abs_residual(data.y.iter(), j);
                    Ok((
                        OutputFile {
                            name: ["x", "y", "z"][j].into(),
                            output_mean: out_mean[j],
                            output_scale: out_sd[j],
                            kernel: kind,
                            variance: h.log_var.exp(),
                            lengthscales: h.log_ls.iter().map(|l| l.exp()).collect(),
                            mean_constant: 0.0,
                            noise_variance: h.log_noise.exp(),
                            jitter: opts.jitter,
                            predictive_jitter: 0.0,
                            inducing: h.z.iter().map(|r| r.to_vec()).collect(),
                            q_mean,
                            q_chol,
                            max_abs_residual_m: Some(max_abs),
                        },
                        elbo,
                        folds,
                    ))
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("training thread panicked"))
            .collect()
    });
    let mut outputs = Vec::with_capacity(OUTPUT_DIM);
    let mut folds = Vec::with_capacity(OUTPUT_DIM);
    let mut final_elbo = 0.0;
    for r in results {
        let (o, e, f) = r?;
        final_elbo += e;
        outputs.push(o);
        folds.push(f);
    }
    let mut file = ModelFile {
        format: FORMAT.into(),
        version: VERSION,
        input_names: INPUT_NAMES.iter().map(|s| s.to_string()).collect(),
        input_mean: in_mean.to_vec(),
        input_scale: in_sd.to_vec(),
        outputs,
        coverage: Some(CoverageFile {
            centres: cov_centres.iter().map(|c| c.to_vec()).collect(),
            radii,
        }),
        gravity_mps2: Some(opts.gravity_mps2),
        calibration: None,
        training: TrainingMeta {
            data_hash: data.hash(),
            samples: n,
            inducing: opts.inducing,
            epochs: opts.epochs,
            batch: ns,
            seed: opts.seed,
            final_elbo,
            date: date.to_string(),
            objective: "collapsed Titsias bound (Adam on hyper-parameters and inducing inputs over a seeded subsample), optimal q(u) on all data".into(),
            sources,
        },
    };
    let folds = Folds {
        xn: &xn,
        sub: &sub,
        flights: &flights,
        q: &folds,
        coverage_k: 2 * opts.inducing,
        seed: opts.seed,
    };
    file.calibration = Some(calibrate(&file, data, &folds, &opts.gate)?);
    Ok(file)
}

/// The thresholds of a gate as stored in a calibration.
fn gate_file(g: &Gate) -> GateFile {
    GateFile {
        s_min_m: g.s_min_m,
        s_max_m: g.s_max_m,
        coverage_margin: g.coverage_margin,
    }
}

/// One output's whitened `q(u)` without one flight: mean and the rows of `chol(S)`.
type FoldQ = (Vec<f64>, Vec<Vec<f64>>);

/// Rows of a lower-triangular factor as stored in the model file.
fn chol_rows(l: &DMatrix<f64>) -> Vec<Vec<f64>> {
    (0..l.nrows())
        .map(|i| (0..=i).map(|k| l[(i, k)]).collect())
        .collect()
}

/// Largest |residual| along axis `j` (m), floored.
fn max_abs_residual<'a>(y: impl Iterator<Item = &'a [f64; OUTPUT_DIM]>, j: usize) -> f64 {
    y.map(|r| r[j].abs()).fold(0.0f64, f64::max).max(1e-6)
}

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

/// Per-flight sums of the calibration, for a gate without shrinkage: `a = Σ λ eᵀμ`,
/// `b = Σ λ²|μ|²`, `c = Σ |e|²` (e the residual, μ the clamped predicted residual, λ the
/// gate), `lambda = Σ λ`, over `n` samples.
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

    /// The flight's own best shrinkage `a/b` (`None` when nothing was applied).
    pub fn best_shrinkage(&self) -> Option<f64> {
        (self.b > 0.0).then(|| self.a / self.b)
    }
}

/// The calibration sums of one held-out flight under a model that never saw it.
pub fn cv_sums(model: &GpModel, gate: &Gate, x: &[[f64; D]], y: &[[f64; OUTPUT_DIM]]) -> CvSums {
    let bound = model.max_abs_residual_m();
    let mut s = CvSums::default();
    for (xi, yi) in x.iter().zip(y) {
        let e = nalgebra::Vector3::from(*yi);
        s.c += e.norm_squared();
        s.n += 1;
        let p = model.predict(xi);
        if !(p.mean_m.iter().all(|v| v.is_finite()) && p.var_m2.iter().all(|v| v.is_finite())) {
            continue;
        }
        let lambda = gate.lambda(&p);
        let mu = p.mean_m.zip_map(&bound, |m, b| m.clamp(-b, b));
        s.a += lambda * e.dot(&mu);
        s.b += lambda * lambda * mu.norm_squared();
        s.lambda += lambda;
    }
    s
}

/// The calibrated shrinkage: the smallest of the flights' best shrinkages, within
/// `[0, 1]`. With it, no held-out flight is past its own optimum, so each one's error is
/// no larger than without the correction, with a factor-2 margin (a flight is harmed
/// only when `κ > 2a/b`).
pub fn shrinkage(sums: &[CvSums]) -> f64 {
    sums.iter()
        .filter_map(CvSums::best_shrinkage)
        .fold(1.0f64, f64::min)
        .clamp(0.0, 1.0)
}

/// Leave-one-flight-out calibration: each training flight is predicted by a model with
/// the final hyper-parameters and inducing inputs but `q(u)`, coverage map and residual
/// bound built without it, gated by `gate` (shrinkage 1); [`shrinkage`] of the
/// per-flight sums is the model's `κ`.
pub fn calibrate(
    file: &ModelFile,
    data: &TrainData,
    folds: &Folds,
    gate: &Gate,
) -> Result<CalibrationFile, TrainError> {
    let gate = Gate {
        shrinkage: 1.0,
        ..*gate
    };
    let nf = folds.flights.len();
    let workers = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .clamp(1, nf);
    let fold = |f: usize| -> Result<CvSums, TrainError> {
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
        // The fold's own gate is passed to `cv_sums`; this only satisfies the format.
        ff.calibration = Some(CalibrationFile {
            method: "calibration fold".into(),
            gate: gate_file(&gate),
            shrinkage: 1.0,
            flights: Vec::new(),
        });
        ff.coverage = Some(CoverageFile {
            centres: centres.iter().map(|c| c.to_vec()).collect(),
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
        Ok(cv_sums(&model, &gate, &data.x[r.clone()], &data.y[r]))
    };
    let sums: Vec<CvSums> = std::thread::scope(|scope| {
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
        let mut all: Vec<(usize, Result<CvSums, TrainError>)> = handles
            .into_iter()
            .flat_map(|h| h.join().expect("calibration thread panicked"))
            .collect();
        all.sort_by_key(|(f, _)| *f);
        all.into_iter()
            .map(|(_, s)| s)
            .collect::<Result<Vec<_>, _>>()
    })?;
    let kappa = shrinkage(&sums);
    let rmse = |sse: f64, n: usize| (sse / n.max(1) as f64).sqrt();
    Ok(CalibrationFile {
        method: "leave-one-flight-out: final hyper-parameters and inducing inputs; q(u), coverage map and residual bound without the flight; shrinkage = min over flights of their best shrinkage, capped at 1".into(),
        gate: gate_file(&gate),
        shrinkage: kappa,
        flights: folds
            .flights
            .iter()
            .zip(&sums)
            .map(|((name, _), s)| CvFlight {
                source: name.clone(),
                samples: s.n,
                catenary_rmse_m: rmse(s.c, s.n),
                gp_rmse_m: rmse(s.sse(kappa), s.n),
                best_shrinkage: s.best_shrinkage(),
                lambda_mean: kappa * s.lambda / s.n.max(1) as f64,
            })
            .collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toy(n: usize, seed: u64) -> (Vec<[f64; D]>, Vec<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x: Vec<[f64; D]> = (0..n)
            .map(|_| std::array::from_fn(|_| rng.random_range(-1.5..1.5)))
            .collect();
        let y = x
            .iter()
            .map(|p| (1.3 * p[0]).sin() + 0.5 * p[1] * p[2] + 0.1 * rng.random_range(-1.0..1.0))
            .collect();
        (x, y)
    }

    #[test]
    fn shrinkage_is_the_smallest_flight_optimum_within_0_1() {
        let f = |a: f64, b: f64| CvSums {
            a,
            b,
            c: 1.0,
            lambda: 0.0,
            n: 10,
        };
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
    fn flights_split_the_samples() {
        let mut d = TrainData::default();
        d.x.push([0.0; D]); // before any flight
        d.y.push([0.0; 3]);
        d.start_flight("a");
        d.start_flight("empty");
        d.start_flight("b");
        for _ in 0..3 {
            d.x.push([0.0; D]);
            d.y.push([0.0; 3]);
        }
        let f = d.flights();
        assert_eq!(
            f,
            vec![("(unnamed)".to_string(), 0..1), ("b".to_string(), 1..4)]
        );
        let opts = TrainOptions {
            inducing: 1,
            ..TrainOptions::default()
        };
        let one = TrainData {
            flight_starts: vec![0],
            flight_names: vec!["only".into()],
            ..d.clone()
        };
        let e = train(&one, &opts, "", vec![], &|_, _, _| {}).unwrap_err();
        assert!(matches!(e, TrainError::TooFewFlights { flights: 1 }), "{e}");
    }

    #[test]
    fn gradient_matches_finite_differences() {
        for kind in [KernelKind::Se, KernelKind::Matern52] {
            let (x, y) = toy(60, 1);
            let mut rng = ChaCha8Rng::seed_from_u64(2);
            let h = Hyper {
                log_var: 0.2,
                log_ls: std::array::from_fn(|d| 0.1 * d as f64 - 0.2),
                log_noise: -2.0,
                z: (0..8)
                    .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
                    .collect(),
            };
            let (_, g) = bound(&h, kind, 1e-6, &x, &y, true).unwrap();
            let g = g.unwrap();
            let theta = h.to_vec();
            for i in 0..theta.len() {
                let eps = 1e-5;
                let mut tp = theta.clone();
                tp[i] += eps;
                let mut tm = theta.clone();
                tm[i] -= eps;
                let fp = bound(&Hyper::from_vec(&tp), kind, 1e-6, &x, &y, false)
                    .unwrap()
                    .0;
                let fm = bound(&Hyper::from_vec(&tm), kind, 1e-6, &x, &y, false)
                    .unwrap()
                    .0;
                let fd = (fp - fm) / (2.0 * eps);
                assert!(
                    (fd - g[i]).abs() <= 1e-4 * (1.0 + fd.abs()),
                    "{kind:?} param {i}: analytic {} vs fd {fd}",
                    g[i]
                );
            }
        }
    }

    #[test]
    fn training_fits_a_smooth_function_and_is_deterministic() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mk = |rng: &mut ChaCha8Rng, n: usize| {
            let mut d = TrainData::default();
            for _ in 0..n {
                let x: [f64; D] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
                let f = [0.05 * (2.0 * x[0]).sin(), 0.03 * x[1] * x[2], 0.02 * x[6]];
                d.x.push(x);
                d.y.push(std::array::from_fn(|j| {
                    f[j] + 0.002 * rng.random_range(-1.0..1.0)
                }));
            }
            d
        };
        // Two "flights" of 300 samples each (the calibration holds each out in turn).
        let mut train_d = mk(&mut rng, 600);
        train_d.flight_starts = vec![0, 300];
        train_d.flight_names = vec!["a".into(), "b".into()];
        let test_d = mk(&mut rng, 200);
        let opts = TrainOptions {
            inducing: 25,
            epochs: 60,
            batch: 600,
            seed: 3,
            learning_rate: 0.05,
            ..TrainOptions::default()
        };
        let f1 = train(
            &train_d,
            &opts,
            "2026-01-01T00:00:00Z",
            vec![],
            &|_, _, _| {},
        )
        .unwrap();
        let f2 = train(
            &train_d,
            &opts,
            "2026-01-01T00:00:00Z",
            vec![],
            &|_, _, _| {},
        )
        .unwrap();
        assert_eq!(f1, f2, "same seed, same model");
        let model = crate::gp::GpModel::from_file(f1, "t").unwrap();
        let (mut se0, mut se1) = (0.0, 0.0);
        for (x, y) in test_d.x.iter().zip(&test_d.y) {
            let p = model.predict(x);
            for j in 0..3 {
                se0 += y[j] * y[j];
                se1 += (y[j] - p.mean_m[j]).powi(2);
            }
        }
        assert!(
            se1 < 0.1 * se0,
            "GP explains < 90 % of the residual: {se1} vs {se0}"
        );
    }
}
