//! The collapsed variational bound of one output (Titsias 2009; formulas in the `train`
//! module docs), its analytic gradient ([`bound`]), the Adam ascent on it
//! ([`fit_output`]) and the optimal whitened `q(u)` ([`optimal_q`]). The data enter
//! through additive statistics (`P = K_uf K_fu`, `b = K_uf y`), so those of all flights
//! but one are a subtraction.

use crate::gp::model::{KernelKind, INPUT_DIM as D};
use crate::gp::simd::exp_in_place;
use crate::gp::train::options::TrainOptions;
use nalgebra::{DMatrix, DVector, Dyn};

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
pub(super) struct Stats {
    kuu: DMatrix<f64>,
    p: DMatrix<f64>,
    b: DVector<f64>,
    yy: f64,
    n: f64,
}

/// A transposed view of a column-major `DMatrix` (no copy: the strides are swapped), so
/// that `gemm` (matrixmultiply, which takes any strides) multiplies by `Mᵀ` directly.
fn transposed(mm: &DMatrix<f64>) -> nalgebra::MatrixView<'_, f64, Dyn, Dyn, Dyn, Dyn> {
    let (r, c) = mm.shape();
    strided(mm.as_slice(), c, r, r)
}

/// An `nrows × ncols` view of `data` with row stride `rstride` and column stride 1.
fn strided(
    data: &[f64],
    nrows: usize,
    ncols: usize,
    rstride: usize,
) -> nalgebra::MatrixView<'_, f64, Dyn, Dyn, Dyn, Dyn> {
    nalgebra::MatrixView::from_slice_with_strides_generic(
        data,
        Dyn(nrows),
        Dyn(ncols),
        Dyn(rstride),
        Dyn(1),
    )
}

/// `a · b` by `gemm`, where `b` may be a view.
fn mul<S: nalgebra::Storage<f64, Dyn, Dyn>>(
    a: &DMatrix<f64>,
    b: &nalgebra::Matrix<f64, Dyn, Dyn, S>,
) -> DMatrix<f64> {
    let mut out = DMatrix::zeros(a.nrows(), b.ncols());
    out.gemm(1.0, a, b, 0.0);
    out
}

/// The kernel between the inducing inputs and `x`, `K_uf` (m × n), and with `want_d`
/// the kernel's derivative `s² f'(u)` at each entry (`u` the squared scaled distance),
/// from one `exp` per entry. Column by column: the squared distances of one sample to
/// all inducing points from their column-major scaled copy (contiguous, vectorised),
/// then [`exp_in_place`] four lanes at a time. The distances are summed in the order of
/// the per-entry formula; the values differ from the scalar `exp`'s by ≤ 2 ulp.
fn kernel_matrices(
    h: &Hyper,
    kind: KernelKind,
    x: &[[f64; D]],
    want_d: bool,
) -> (DMatrix<f64>, Option<DMatrix<f64>>) {
    let mut k = DMatrix::zeros(0, 0);
    let mut dk = want_d.then(|| DMatrix::zeros(0, 0));
    kernel_matrices_into(h, kind, x, &mut k, dk.as_mut());
    (k, dk)
}

/// [`kernel_matrices`] into given matrices (resized when their shape differs), so that an
/// Adam step reuses the previous step's memory.
fn kernel_matrices_into(
    h: &Hyper,
    kind: KernelKind,
    x: &[[f64; D]],
    k: &mut DMatrix<f64>,
    mut dk: Option<&mut DMatrix<f64>>,
) {
    let s2 = h.log_var.exp();
    let inv_ls: [f64; D] = h.log_ls.map(|l| (-l).exp());
    let m = h.z.len();
    let mut zt = vec![0.0; D * m];
    for (j, z) in h.z.iter().enumerate() {
        for d in 0..D {
            zt[d * m + j] = z[d] * inv_ls[d];
        }
    }
    reshape(k, m, x.len());
    k.fill(0.0);
    if let Some(dk) = dk.as_deref_mut() {
        reshape(dk, m, x.len());
    }
    let (mut r, mut e) = (vec![0.0; m], vec![0.0; m]);
    for (i, p) in x.iter().enumerate() {
        let kc = &mut k.as_mut_slice()[i * m..(i + 1) * m];
        for d in 0..D {
            let pd = p[d] * inv_ls[d];
            for (u, z) in kc.iter_mut().zip(&zt[d * m..(d + 1) * m]) {
                let t = z - pd;
                *u += t * t;
            }
        }
        let dc = dk
            .as_deref_mut()
            .map(|dk| &mut dk.as_mut_slice()[i * m..(i + 1) * m]);
        match kind {
            KernelKind::Se => {
                for (ej, u) in e.iter_mut().zip(kc.iter()) {
                    *ej = -0.5 * u;
                }
                exp_in_place(&mut e);
                if let Some(dc) = dc {
                    for (dj, ej) in dc.iter_mut().zip(&e) {
                        *dj = s2 * (-0.5 * ej);
                    }
                }
                for (kj, ej) in kc.iter_mut().zip(&e) {
                    *kj = s2 * ej;
                }
            }
            KernelKind::Matern52 => {
                for ((rj, ej), u) in r.iter_mut().zip(e.iter_mut()).zip(kc.iter()) {
                    *rj = (5.0 * u).sqrt();
                    *ej = -*rj;
                }
                exp_in_place(&mut e);
                if let Some(dc) = dc {
                    for ((dj, rj), ej) in dc.iter_mut().zip(&r).zip(&e) {
                        *dj = s2 * (-5.0 / 6.0 * (1.0 + rj) * ej);
                    }
                }
                for ((kj, rj), ej) in kc.iter_mut().zip(&r).zip(&e) {
                    *kj = s2 * ((1.0 + rj + rj * rj / 3.0) * ej);
                }
            }
        }
    }
}

/// Gives `mm` the shape `r × c` (new memory only when the shape differs).
fn reshape(mm: &mut DMatrix<f64>, r: usize, c: usize) {
    if mm.shape() != (r, c) {
        *mm = DMatrix::zeros(r, c);
    }
}

/// `K_uu + jitter·I` (exactly symmetric: `(a − b)² = (b − a)²`).
fn kuu(h: &Hyper, kind: KernelKind, jitter: f64) -> DMatrix<f64> {
    let (mut k, _) = kernel_matrices(h, kind, &h.z, false);
    for i in 0..k.nrows() {
        k[(i, i)] += jitter;
    }
    k
}

/// `K Kᵀ` of an `m × n` matrix, by blocks of 64 rows: only the blocks on and above the
/// diagonal are multiplied (`gemm`), the others are mirrored (60 % of the products for
/// m = 300).
fn gram(k: &DMatrix<f64>) -> DMatrix<f64> {
    const BLOCK: usize = 64;
    let (m, n) = k.shape();
    let mut p = DMatrix::zeros(m, m);
    for r0 in (0..m).step_by(BLOCK) {
        let rl = BLOCK.min(m - r0);
        let a = k.rows(r0, rl);
        for c0 in (r0..m).step_by(BLOCK) {
            let cl = BLOCK.min(m - c0);
            // Rows c0.. of K, transposed: an n × cl view with row stride m.
            let bt = strided(&k.as_slice()[c0..], n, cl, m);
            p.view_mut((r0, c0), (rl, cl)).gemm(1.0, &a, &bt, 0.0);
        }
    }
    for j in 0..m {
        for i in j + 1..m {
            p[(i, j)] = p[(j, i)];
        }
    }
    p
}

/// `L⁻¹` of a lower-triangular `L` with a positive diagonal (column `k` solves
/// `L x = e_k` from row `k` on: `m³/6` multiply-adds), `None` for a zero or non-finite
/// pivot.
fn lower_inverse(l: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let m = l.nrows();
    let ls = l.as_slice();
    let mut x = DMatrix::zeros(m, m);
    for (k, col) in x.as_mut_slice().chunks_exact_mut(m).enumerate() {
        col[k] = 1.0;
        for j in k..m {
            let d = ls[j * m + j];
            if !(d.is_finite() && d != 0.0) {
                return None;
            }
            let xj = col[j] / d;
            col[j] = xj;
            if xj != 0.0 {
                for (ci, li) in col[j + 1..].iter_mut().zip(&ls[j * m + j + 1..(j + 1) * m]) {
                    *ci -= xj * li;
                }
            }
        }
    }
    Some(x)
}

/// `(M + Mᵀ)/2`.
fn symmetrise(mm: DMatrix<f64>) -> DMatrix<f64> {
    (&mm + mm.transpose()) * 0.5
}

/// The data part of [`Stats`] for one block of samples (one flight); additive over
/// blocks, so the statistics without a flight are the total minus the flight's.
#[derive(Clone)]
pub(super) struct DataStats {
    p: DMatrix<f64>,
    b: DVector<f64>,
    yy: f64,
    n: f64,
}

impl DataStats {
    pub(super) fn of(h: &Hyper, kind: KernelKind, x: &[[f64; D]], y: &[f64]) -> DataStats {
        let m = h.z.len();
        let mut p = DMatrix::zeros(m, m);
        let mut b = DVector::zeros(m);
        for (xc, yc) in x.chunks(8192).zip(y.chunks(8192)) {
            let (k, _) = kernel_matrices(h, kind, xc, false);
            p += gram(&k);
            b.gemv(1.0, &k, &DVector::from_column_slice(yc), 1.0);
        }
        DataStats {
            p,
            b,
            yy: y.iter().map(|v| v * v).sum(),
            n: x.len() as f64,
        }
    }

    /// `self + sign·other`.
    pub(super) fn add(&self, other: &DataStats, sign: f64) -> DataStats {
        DataStats {
            p: &self.p + &other.p * sign,
            b: &self.b + &other.b * sign,
            yy: self.yy + sign * other.yy,
            n: self.n + sign * other.n,
        }
    }

    pub(super) fn with_kuu(self, h: &Hyper, kind: KernelKind, jitter: f64) -> Stats {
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
    /// `L⁻¹`, `K = L Lᵀ`.
    li: DMatrix<f64>,
    /// `A = L⁻¹ P L⁻ᵀ`.
    a: DMatrix<f64>,
    /// `chol(B)`, `B = I + βA`.
    lb: nalgebra::Cholesky<f64, Dyn>,
    /// `c = L⁻¹ b`.
    c: DVector<f64>,
    /// `w = B⁻¹ c`.
    w: DVector<f64>,
    elbo: f64,
}

/// The bound's value and the factors its gradient needs. The triangular solves with `L`
/// are products with `L⁻¹` (one triangular inversion, then `gemm`).
fn solve(h: &Hyper, s: &Stats) -> Option<Solved> {
    let beta = (-h.log_noise).exp();
    let s2 = h.log_var.exp();
    let m = s.kuu.nrows();
    let l = s.kuu.clone().cholesky()?.l();
    let li = lower_inverse(&l)?;
    let a = symmetrise(mul(&mul(&li, &s.p), &transposed(&li)));
    let b_mat = DMatrix::identity(m, m) + &a * beta;
    let lb = b_mat.cholesky()?;
    let c = &li * &s.b;
    let w = lb.solve(&c);
    let logdet_b: f64 = 2.0 * lb.l_dirty().diagonal().iter().map(|v| v.ln()).sum::<f64>();
    let n = s.n;
    let elbo = -0.5 * n * (2.0 * std::f64::consts::PI).ln() + 0.5 * n * beta.ln()
        - 0.5 * logdet_b
        - 0.5 * beta * s.yy
        + 0.5 * beta * beta * c.dot(&w)
        - 0.5 * beta * (n * s2 - a.trace());
    Some(Solved {
        li,
        a,
        lb,
        c,
        w,
        elbo,
    })
}

/// The collapsed bound of one output on `(x, y)` (normalised), and optionally its gradient
/// in the layout of [`Hyper`]'s parameter vector.
///
/// The gradient with respect to `K_uu` and `P` is `G_K = L⁻ᵀ M_K L⁻¹`, `G_P = L⁻ᵀ M_P L⁻¹`
/// with `M_K = (I − B⁻¹ − βA)/2 − β²/2 wwᵀ`, `M_P = β/2 (I − B⁻¹) − β³/2 wwᵀ`; so with
/// `G₁ = L⁻ᵀ(I − B⁻¹)L⁻¹`, `H = L⁻ᵀ A L⁻¹` and `v = L⁻ᵀ w`:
/// `G_K = G₁/2 − β/2 H − β²/2 vvᵀ`, `G_P = β/2 G₁ − β³/2 vvᵀ`. The `m × m × n` products
/// (`P` and `G_P K_uf`) and the `m × m × m` ones are `gemm` calls; the kernel's
/// derivative comes from the same `exp` as its value ([`kernel_matrices`]).
pub fn bound(
    h: &Hyper,
    kind: KernelKind,
    jitter: f64,
    x: &[[f64; D]],
    y: &[f64],
    want_grad: bool,
) -> Option<(f64, Option<Vec<f64>>)> {
    bound_with(&mut Workspace::default(), h, kind, jitter, x, y, want_grad)
}

/// The `m × n` matrices of [`bound`], kept from one Adam step to the next (three of
/// 12 MB each for 300 inducing points and 5000 samples: allocating them anew every step
/// costs page faults).
#[derive(Default)]
pub struct Workspace {
    kuf: DMatrix<f64>,
    duf: DMatrix<f64>,
    wk: DMatrix<f64>,
}

/// [`bound`] with its large matrices in `ws`.
pub fn bound_with(
    ws: &mut Workspace,
    h: &Hyper,
    kind: KernelKind,
    jitter: f64,
    x: &[[f64; D]],
    y: &[f64],
    want_grad: bool,
) -> Option<(f64, Option<Vec<f64>>)> {
    let Workspace { kuf, duf, wk } = ws;
    kernel_matrices_into(h, kind, x, kuf, want_grad.then_some(&mut *duf));
    let kuf_m = &*kuf;
    let m = h.z.len();
    let yv = DVector::from_column_slice(y);
    let (kuu_nj, duu) = kernel_matrices(h, kind, &h.z, want_grad);
    let mut kuu_m = kuu_nj.clone();
    for i in 0..m {
        kuu_m[(i, i)] += jitter;
    }
    let st = Stats {
        kuu: kuu_m,
        p: gram(kuf_m),
        b: kuf_m * &yv,
        yy: y.iter().map(|v| v * v).sum(),
        n: x.len() as f64,
    };
    let sv = solve(h, &st)?;
    let Some(duu) = duu else {
        return Some((sv.elbo, None));
    };
    let beta = (-h.log_noise).exp();
    let s2 = h.log_var.exp();
    let n = st.n;
    let eye = DMatrix::<f64>::identity(m, m);
    let lbi = lower_inverse(&sv.lb.l())?;
    let binv = symmetrise(mul(&transposed(&lbi).clone_owned(), &lbi));
    let lit = transposed(&sv.li).clone_owned();
    let g1 = symmetrise(mul(&mul(&lit, &(&eye - &binv)), &sv.li));
    let hh = symmetrise(mul(&mul(&lit, &sv.a), &sv.li));
    let v = &lit * &sv.w;
    let vvt = &v * v.transpose();
    let gk = &g1 * 0.5 - &hh * (0.5 * beta) - &vvt * (0.5 * beta * beta);
    let gp = &g1 * (0.5 * beta) - &vvt * (0.5 * beta * beta * beta);
    let dbeta = n / (2.0 * beta) - 0.5 * binv.dot(&sv.a) - 0.5 * st.yy + beta * sv.c.dot(&sv.w)
        - 0.5 * beta * beta * sv.w.dot(&(&sv.a * &sv.w))
        - 0.5 * n * s2
        + 0.5 * sv.a.trace();
    // dF/dK_uf = 2 G_P K_uf + β² v yᵀ.
    reshape(wk, m, x.len());
    wk.gemm(2.0, &gp, kuf_m, 0.0);
    wk.ger(beta * beta, &v, &yv, 1.0);
    let inv_ls2: [f64; D] = h.log_ls.map(|l| (-2.0 * l).exp());
    let mut g = vec![0.0; 2 + D + m * D];
    // Signal variance: every kernel entry is proportional to s².
    g[0] = gk.dot(&kuu_nj) + wk.dot(kuf_m) - 0.5 * beta * n * s2;
    g[1 + D] = -beta * dbeta;
    // E = dF/dK ⊙ s² f'(u), for K_uf and K_uu.
    wk.component_mul_assign(duf);
    let e = &*wk;
    // E·[X, X⊙X] in one product (one packing of E): columns d and D + d.
    let xx = DMatrix::from_fn(x.len(), 2 * D, |i, c| {
        if c < D {
            x[i][c]
        } else {
            x[i][c - D] * x[i][c - D]
        }
    });
    let exx = mul(e, &xx);
    let erow = e.column_sum();
    let ek = gk.component_mul(&duu);
    let zm = DMatrix::from_fn(m, D, |j, d| h.z[j][d]);
    let ekz = mul(&ek, &zm);
    let ekrow = ek.column_sum();
    for d in 0..D {
        let mut gl = 0.0;
        for j in 0..m {
            let z = h.z[j][d];
            // Through K_uf.
            gl += -2.0 * inv_ls2[d] * (z * z * erow[j] - 2.0 * z * exx[(j, d)] + exx[(j, D + d)]);
            // Through K_uu: Σ_k E_K[j,k] (z_jd − z_kd)², summed over j with E_K
            // symmetric: 2 Σ_j (z_jd² ΣE_K[j,·] − z_jd (E_K z)_jd).
            gl += -4.0 * inv_ls2[d] * (z * z * ekrow[j] - z * ekz[(j, d)]);
            g[2 + D + j * D + d] = 2.0 * inv_ls2[d] * (z * erow[j] - exx[(j, d)])
                + 4.0 * inv_ls2[d] * (z * ekrow[j] - ekz[(j, d)]);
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
    let mut ws = Workspace::default();
    for step in 0..opts.epochs {
        let h = Hyper::from_vec(&theta);
        let Some((f, Some(g))) = bound_with(&mut ws, &h, kind, opts.jitter, x, y, true) else {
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
pub(super) fn q_from_stats(h: &Hyper, st: &Stats) -> Option<(DVector<f64>, DMatrix<f64>, f64)> {
    let sv = solve(h, st)?;
    let beta = (-h.log_noise).exp();
    let q_mean = &sv.w * beta;
    let sw = sv.lb.inverse();
    let ls = ((&sw + sw.transpose()) * 0.5).cholesky()?.l();
    Some((q_mean, ls, sv.elbo))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The bound and its gradient as computed before the `gemm`/one-`exp` rewrite (per-entry
    /// kernel loops, triangular solves): the reference the fast code is tested against.
    mod reference {
        use super::super::*;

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

        /// The pieces of the bound shared by its value, its gradient and `q(u)`.
        struct OldSolved {
            l: DMatrix<f64>,
            a: DMatrix<f64>,
            b_mat: DMatrix<f64>,
            lb: nalgebra::Cholesky<f64, nalgebra::Dyn>,
            c: DVector<f64>,
            w: DVector<f64>,
            elbo: f64,
        }

        fn solve(h: &Hyper, s: &Stats) -> Option<OldSolved> {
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
            Some(OldSolved {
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
        pub(super) fn bound(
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
            g[0] = gk.component_mul(&kuu_nj).sum() + wk.component_mul(&kuf_m).sum()
                - 0.5 * beta * n * s2;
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
                    gl +=
                        -2.0 * inv_ls2[d] * (z * z * erow[j] - 2.0 * z * ex[(j, d)] + ex2[(j, d)]);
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
    }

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

    fn toy_hyper(m: usize, seed: u64) -> Hyper {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Hyper {
            log_var: 0.2,
            log_ls: std::array::from_fn(|d| 0.1 * d as f64 - 0.2),
            log_noise: -2.0,
            z: (0..m)
                .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
                .collect(),
        }
    }

    #[test]
    fn fast_bound_and_gradient_equal_the_reference_computation() {
        // 700 samples (more than one 64-row block of P and not a multiple of 4 lanes),
        // 70 inducing points (two blocks, the last one short).
        let (x, y) = toy(700, 4);
        for kind in [KernelKind::Se, KernelKind::Matern52] {
            let h = toy_hyper(70, 5);
            let (f, g) = bound(&h, kind, 1e-6, &x, &y, true).unwrap();
            let (f0, g0) = reference::bound(&h, kind, 1e-6, &x, &y, true).unwrap();
            let (g, g0) = (g.unwrap(), g0.unwrap());
            assert!(
                (f - f0).abs() <= 1e-9 * f0.abs(),
                "{kind:?}: bound {f} vs {f0}"
            );
            let scale = g0.iter().fold(0.0f64, |a, v| a.max(v.abs()));
            let worst = g
                .iter()
                .zip(&g0)
                .map(|(a, b)| (a - b).abs() / scale)
                .fold(0.0, f64::max);
            assert!(
                worst <= 1e-8,
                "{kind:?}: gradient differs by {worst:e} of its largest entry"
            );
            let (fv, none) = bound(&h, kind, 1e-6, &x, &y, false).unwrap();
            assert!(none.is_none());
            assert_eq!(
                fv, f,
                "the value does not depend on whether the gradient is asked"
            );
        }
    }

    #[test]
    fn blocked_gram_and_triangular_inverse_match_the_plain_products() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for (m, n) in [(3, 5), (64, 10), (150, 333)] {
            let k = DMatrix::from_fn(m, n, |_, _| rng.random_range(-1.0..1.0));
            let want = &k * k.transpose();
            let got = gram(&k);
            assert!((&got - &want).amax() <= 1e-12 * want.amax(), "gram {m}×{n}");
            assert_eq!(got, got.transpose(), "exactly symmetric");
            let spd = &want + DMatrix::identity(m, m) * (n as f64);
            let l = spd.cholesky().unwrap().l();
            let li = lower_inverse(&l).unwrap();
            let err = (&li * &l - DMatrix::identity(m, m)).amax();
            assert!(err <= 1e-12, "L⁻¹ L − I = {err:e} for m = {m}");
            assert!(
                li.upper_triangle().sum() == li.diagonal().sum(),
                "lower triangular"
            );
        }
        let mut singular = DMatrix::identity(3, 3);
        singular[(1, 1)] = 0.0;
        assert!(lower_inverse(&singular).is_none());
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
}
