//! One output's GP made ready to predict: [`OutputModel::new`] checks the output's fields
//! and computes, once at load, `L = chol(K_uu + jitter·I)`, `L⁻ᵀ m` and the packed
//! `Q = L⁻ᵀ (I − S) L⁻¹` (`gp` module docs), so that a prediction is one kernel vector, one
//! dot product and one quadratic form ([`OutputModel::predict`]). The load-time products
//! are blocked ([`FACTOR_BLOCK`]) and skip the zeros of the triangular factors.

// Index loops mirror the formulas (sums over d, j, k); iterator chains would hide them.
#![allow(clippy::needless_range_loop)]

use crate::gp::model::{Check, GpError, OutputFile, INPUT_DIM};
use crate::gp::simd::{self, dot, pack_upper, packed_quad, AlignedF64, KernelPoints, PredictPath};
use nalgebra::{DMatrix, DVector, Dyn, MatrixView};

/// One output, ready to predict.
#[derive(Debug, Clone)]
pub(super) struct OutputModel {
    /// The kernel and the scaled inducing points.
    pub(super) points: KernelPoints,
    /// `L⁻ᵀ m`, zero-padded to `m_pad`, a multiple of 4.
    pub(super) alpha: Vec<f64>,
    /// Upper triangle of `Q`, diagonal halved, in 4 × 4 tiles (`pack_upper`), so that
    /// `kᵀQk = 2 Σ_{i ≤ j} q'_ij k_i k_j`.
    pub(super) q_packed: AlignedF64,
    /// `k(x, x) + predictive_jitter`.
    pub(super) prior_var: f64,
    pub(super) mean_constant: f64,
    pub(super) output_mean: f64,
    pub(super) output_scale: f64,
    pub(super) noise_variance: f64,
    pub(super) max_abs_residual_m: Option<f64>,
    /// For the naive path: `L`, `m`, `L_S`.
    pub(super) chol_kuu: DMatrix<f64>,
    pub(super) q_mean: DVector<f64>,
    pub(super) q_chol: DMatrix<f64>,
}

/// Rows and columns of the tiles the load-time products work on (`variance_form`):
/// large enough for the GEMM kernel to run near its peak, small enough that the
/// triangular shapes of `L⁻ᵀ` and `L_S` let most products skip zero tiles.
const FACTOR_BLOCK: usize = 64;

impl OutputModel {
    /// Checks output `at` (`outputs[1]`) of a file and computes its factors; `c` names the
    /// file in messages.
    /// One output of a model taking its first `dim` inputs (its inducing inputs padded
    /// with zeros and unit length-scales to [`INPUT_DIM`]: those terms are exact zeros).
    pub(super) fn new(
        o: &OutputFile,
        dim: usize,
        at: &str,
        c: &Check,
    ) -> Result<OutputModel, GpError> {
        let f = |s: &str| format!("{at}.{s}");
        c.finite(&f("output_mean"), o.output_mean)?;
        c.positive(&f("output_scale"), o.output_scale)?;
        c.positive(&f("variance"), o.variance)?;
        c.vector(&f("lengthscales"), &o.lengthscales, dim)?;
        let mut inv_ls = [1.0; INPUT_DIM];
        for d in 0..dim {
            inv_ls[d] = 1.0 / c.positive(&f(&format!("lengthscales[{d}]")), o.lengthscales[d])?;
        }
        c.finite(&f("mean_constant"), o.mean_constant)?;
        c.nonneg(&f("noise_variance"), o.noise_variance)?;
        c.nonneg(&f("jitter"), o.jitter)?;
        c.nonneg(&f("predictive_jitter"), o.predictive_jitter)?;
        if let Some(r) = o.max_abs_residual_m {
            c.positive(&f("max_abs_residual_m"), r)?;
        }
        let m = o.inducing.len();
        if m == 0 {
            return Err(c.invalid(f("inducing"), "no inducing points"));
        }
        let z = c.rows_padded(&f("inducing"), &o.inducing, dim, INPUT_DIM)?;
        c.vector(&f("q_mean"), &o.q_mean, m)?;
        if o.q_chol.len() != m {
            return Err(c.invalid(
                f("q_chol"),
                format!(
                    "has {} rows, expected {m} (one per inducing point)",
                    o.q_chol.len()
                ),
            ));
        }
        let mut q_chol = DMatrix::zeros(m, m);
        for (i, row) in o.q_chol.iter().enumerate() {
            if !Check::is_finite_vector(row, i + 1) {
                c.vector(&f(&format!("q_chol[{i}]")), row, i + 1)?;
            }
            if row[i] <= 0.0 {
                return Err(GpError::NotPositiveDefinite {
                    name: c.name.to_string(),
                    what: format!(
                        "{at}: variational covariance (q_chol[{i}][{i}] = {} ≤ 0)",
                        row[i]
                    ),
                });
            }
            for (jj, v) in row.iter().enumerate() {
                q_chol[(i, jj)] = *v;
            }
        }
        let points = KernelPoints::new(o.kernel, o.variance, inv_ls, &z, dim);
        let z_scaled = &points.z_scaled;
        let kind = o.kernel;
        // K_uu is symmetric, and (z_a − z_b)² = (z_b − z_a)² exactly: one evaluation per pair.
        let mut kuu = DMatrix::<f64>::zeros(m, m);
        for b in 0..m {
            let zb = &z_scaled[b * INPUT_DIM..(b + 1) * INPUT_DIM];
            for a in b..m {
                let za = &z_scaled[a * INPUT_DIM..(a + 1) * INPUT_DIM];
                let u: f64 = (0..INPUT_DIM).map(|d| (za[d] - zb[d]).powi(2)).sum();
                let v = o.variance * kind.f(u);
                kuu[(a, b)] = v;
                kuu[(b, a)] = v;
            }
            kuu[(b, b)] += o.jitter;
        }
        let chol = kuu.cholesky().ok_or_else(|| GpError::NotPositiveDefinite {
            name: c.name.to_string(),
            what: format!("{at}: K_uu + jitter·I (duplicate inducing points or too little jitter)"),
        })?;
        let l = chol.unpack();
        // A pivot this small is a numerically singular K_uu: the factor would amplify
        // rounding into the prediction by ~1/pivot.
        let min_pivot2 = (0..m)
            .map(|i| l[(i, i)] * l[(i, i)])
            .fold(f64::INFINITY, f64::min);
        if min_pivot2 < 1e-12 * (o.variance + o.jitter) {
            return Err(GpError::NotPositiveDefinite {
                name: c.name.to_string(),
                what: format!(
                    "{at}: K_uu + jitter·I (numerically singular: smallest pivot² {min_pivot2:.1e}; duplicate inducing points or too little jitter)"
                ),
            });
        }
        // X = L⁻¹ row by row (zeros above the diagonal skipped); column-major storage of
        // X by rows is Xᵀ.
        let xt = DMatrix::from_vec(m, m, lower_inverse_rows(l.as_slice(), m));
        let q_mean = DVector::from_column_slice(&o.q_mean);
        let alpha = &xt * &q_mean;
        let q = variance_form(&xt, &q_chol);
        let q_packed = pack_upper(&q, m);
        let mut alpha = alpha.as_slice().to_vec();
        alpha.resize(points.m_pad(), 0.0);
        Ok(OutputModel {
            points,
            alpha,
            q_packed,
            prior_var: o.variance + o.predictive_jitter,
            mean_constant: o.mean_constant,
            output_mean: o.output_mean,
            output_scale: o.output_scale,
            noise_variance: o.noise_variance,
            max_abs_residual_m: o.max_abs_residual_m,
            chol_kuu: l,
            q_mean,
            q_chol,
        })
    }

    /// `k(Z, x)` into `k` on `path`: `m` kernel values, then zeros up to the padded length.
    pub(super) fn kernel_vector(
        &self,
        xn: &[f64; INPUT_DIM],
        k: &mut AlignedF64,
        path: PredictPath,
    ) {
        let xs: [f64; INPUT_DIM] = std::array::from_fn(|d| xn[d] * self.points.inv_ls[d]);
        k.reset(self.alpha.len());
        match path {
            PredictPath::Native => simd::kernel_vector(&self.points, &xs, k),
            PredictPath::Portable => simd::kernel_vector_portable(&self.points, &xs, k),
        }
    }

    /// The portable path before it was vectorised (scalar `exp`, one add chain per row of
    /// the quadratic form): `bench gp`'s baseline for the portable path.
    pub(super) fn predict_scalar(&self, xn: &[f64; INPUT_DIM], k: &mut AlignedF64) -> (f64, f64) {
        self.predict_with(xn, k, simd::kernel_vector_generic, simd::packed_quad_scalar)
    }

    /// The portable path's previous version (the kernel vector four inducing points at a
    /// time, the same quadratic form): `bench gp`'s baseline for the portable path.
    pub(super) fn predict_portable_by4(
        &self,
        xn: &[f64; INPUT_DIM],
        k: &mut AlignedF64,
    ) -> (f64, f64) {
        self.predict_with(
            xn,
            k,
            simd::kernel_vector_portable_by4,
            simd::packed_quad_portable,
        )
    }

    /// Normalised mean and latent variance with the given kernel vector and quadratic
    /// form (the baselines above).
    fn predict_with(
        &self,
        xn: &[f64; INPUT_DIM],
        k: &mut AlignedF64,
        kernel_vector: fn(&KernelPoints, &[f64; INPUT_DIM], &mut [f64]),
        quad_form: fn(&[f64], &[f64]) -> f64,
    ) -> (f64, f64) {
        let xs: [f64; INPUT_DIM] = std::array::from_fn(|d| xn[d] * self.points.inv_ls[d]);
        k.reset(self.alpha.len());
        kernel_vector(&self.points, &xs, k);
        let mean = self.mean_constant + dot(k, &self.alpha);
        let quad = quad_form(&self.q_packed, k);
        (mean, (self.prior_var - quad).max(0.0))
    }

    /// Normalised mean and latent variance on `path`; `k` is scratch space.
    pub(super) fn predict(
        &self,
        xn: &[f64; INPUT_DIM],
        k: &mut AlignedF64,
        path: PredictPath,
    ) -> (f64, f64) {
        self.kernel_vector(xn, k, path);
        let mean = self.mean_constant + dot(k, &self.alpha);
        let quad = match path {
            PredictPath::Native => packed_quad(&self.q_packed, k),
            PredictPath::Portable => simd::packed_quad_portable(&self.q_packed, k),
        };
        (mean, (self.prior_var - quad).max(0.0))
    }
}

/// Row-major `X = L⁻¹` of a lower-triangular `L` given column-major (`l[k·m + i] = L_ik`,
/// nalgebra's storage; entries above the diagonal are not read). Row `i` is
/// `(e_i − Σ_{k<i} L_ik X_k)/L_ii` with the sum taken in ascending `k`: the same
/// operations, in the same order, as forward substitution on the columns of the identity
/// (nalgebra's `solve_lower_triangular`), so the result is bitwise the same (a test checks
/// it), with `m³/6` multiply-subtracts instead of `m³/2`: rows of `X` are zero past their
/// diagonal and are never touched there.
fn lower_inverse_rows(l: &[f64], m: usize) -> Vec<f64> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports the features the function was compiled for.
        return unsafe { lower_inverse_rows_avx2(l, m) };
    }
    lower_inverse_rows_body(l, m)
}

/// [`lower_inverse_rows_body`] compiled for AVX2 (same operations, wider vectors; no FMA
/// contraction, which Rust never does on its own).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn lower_inverse_rows_avx2(l: &[f64], m: usize) -> Vec<f64> {
    lower_inverse_rows_body(l, m)
}

#[inline(always)]
fn lower_inverse_rows_body(l: &[f64], m: usize) -> Vec<f64> {
    assert_eq!(l.len(), m * m);
    let mut x = vec![0.0; m * m];
    let mut row = vec![0.0; m];
    for i in 0..m {
        let (done, rest) = x.split_at_mut(i * m);
        let acc = &mut rest[..=i];
        acc[i] = 1.0;
        // Row i of L left of the diagonal.
        for (k, v) in row[..i].iter_mut().enumerate() {
            *v = l[k * m + i];
        }
        let li = &row[..i];
        let mut k = 0;
        // Four rows of X per pass over `acc`; each element still subtracts the terms in
        // ascending k (rows are zero past their diagonal, so the short rows add exact
        // zeros).
        while k + 4 <= i {
            let n = k + 4;
            let (l0, l1, l2, l3) = (li[k], li[k + 1], li[k + 2], li[k + 3]);
            let r0 = &done[k * m..k * m + n];
            let r1 = &done[(k + 1) * m..(k + 1) * m + n];
            let r2 = &done[(k + 2) * m..(k + 2) * m + n];
            let r3 = &done[(k + 3) * m..(k + 3) * m + n];
            for ((((a, &v0), &v1), &v2), &v3) in acc[..n].iter_mut().zip(r0).zip(r1).zip(r2).zip(r3)
            {
                *a = (((*a - l0 * v0) - l1 * v1) - l2 * v2) - l3 * v3;
            }
            k = n;
        }
        while k < i {
            let lk = li[k];
            for (a, &v) in acc[..=k].iter_mut().zip(&done[k * m..=k * m + k]) {
                *a -= lk * v;
            }
            k += 1;
        }
        let d = l[i * m + i];
        for a in acc.iter_mut() {
            *a /= d;
        }
    }
    x
}

/// The transpose of a square column-major matrix, as a view (no copy). Only ever the
/// right operand of a product: nalgebra's small-matrix product path (any dimension ≤ 5)
/// walks a left operand's columns as if they were contiguous.
fn transposed(a: &DMatrix<f64>) -> MatrixView<'_, f64, Dyn, Dyn, Dyn, Dyn> {
    let m = a.nrows();
    assert_eq!(a.ncols(), m);
    MatrixView::from_slice_with_strides_generic(a.as_slice(), Dyn(m), Dyn(m), Dyn(m), Dyn(1))
}

/// `Q = XᵀX − TᵀT` with `X = L⁻¹`, `T = L_Sᵀ X` (`gp` module docs: `Q = L⁻ᵀ (I − S) L⁻¹`),
/// from `U = Xᵀ` (upper triangular) and `L_S` (lower): `Q = U Uᵀ − W Wᵀ` with `W = Tᵀ =
/// U L_S`. Block products on [`FACTOR_BLOCK`]² tiles, each one GEMM, skipping the tiles
/// that the triangular shapes make zero, and only the tiles of `Q` on and above the
/// diagonal (the others are left zero): about 1.3 dense `m³` products instead of three.
fn variance_form(u: &DMatrix<f64>, ls: &DMatrix<f64>) -> DMatrix<f64> {
    let m = u.nrows();
    let tiles: Vec<(usize, usize)> = (0..m)
        .step_by(FACTOR_BLOCK)
        .map(|s| (s, (m - s).min(FACTOR_BLOCK)))
        .collect();
    // W[I][J] = Σ_{K ≥ max(I, J)} U[I][K] L_S[K][J].
    let mut w = DMatrix::zeros(m, m);
    for (bi, &(ri, ni)) in tiles.iter().enumerate() {
        for (bj, &(rj, nj)) in tiles.iter().enumerate() {
            let mut wb = w.view_mut((ri, rj), (ni, nj));
            for &(rk, nk) in &tiles[bi.max(bj)..] {
                wb.gemm(
                    1.0,
                    &u.view((ri, rk), (ni, nk)),
                    &ls.view((rk, rj), (nk, nj)),
                    1.0,
                );
            }
        }
    }
    let (u_t, w_t) = (transposed(u), transposed(&w));
    // Q[I][J], I ≤ J: Σ_{K ≥ J} U[I][K] Uᵀ[K][J] − Σ_K W[I][K] Wᵀ[K][J].
    let mut q = DMatrix::zeros(m, m);
    for (bi, &(ri, ni)) in tiles.iter().enumerate() {
        for (bj, &(rj, nj)) in tiles.iter().enumerate().skip(bi) {
            let mut qb = q.view_mut((ri, rj), (ni, nj));
            for &(rk, nk) in &tiles[bj..] {
                qb.gemm(
                    1.0,
                    &u.view((ri, rk), (ni, nk)),
                    &u_t.view((rk, rj), (nk, nj)),
                    1.0,
                );
            }
            for &(rk, nk) in &tiles {
                qb.gemm(
                    -1.0,
                    &w.view((ri, rk), (ni, nk)),
                    &w_t.view((rk, rj), (nk, nj)),
                    1.0,
                );
            }
        }
    }
    q
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::model::{synthetic_model, KernelKind};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn lower_inverse_is_bitwise_forward_substitution() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for m in [1, 2, 3, 4, 5, 8, 17, 64, 65, 150] {
            let b = DMatrix::from_fn(m, m, |_, _| rng.random_range(-1.0..1.0));
            let spd = &b * b.transpose() + DMatrix::identity(m, m) * 0.1;
            let l = spd.cholesky().unwrap().unpack();
            let want = l.solve_lower_triangular(&DMatrix::identity(m, m)).unwrap();
            for x in [
                lower_inverse_rows(l.as_slice(), m),
                lower_inverse_rows_body(l.as_slice(), m),
            ] {
                for i in 0..m {
                    for j in 0..m {
                        assert_eq!(
                            x[i * m + j].to_bits(),
                            want[(i, j)].to_bits(),
                            "m = {m}, ({i}, {j})"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn blocked_variance_form_matches_the_dense_products() {
        for m in [1, 2, 3, 5, 17, 63, 64, 65, 130, 200] {
            let file = synthetic_model(m, 21 + m as u64, KernelKind::Matern52);
            let o =
                OutputModel::new(&file.outputs[0], 7, "outputs[0]", &Check { name: "t" }).unwrap();
            let linv = o
                .chol_kuu
                .solve_lower_triangular(&DMatrix::identity(m, m))
                .unwrap();
            let t = o.q_chol.transpose() * &linv;
            let kinv = linv.transpose() * &linv;
            let dense = &kinv - t.transpose() * &t;
            let xt = DMatrix::from_vec(m, m, lower_inverse_rows(o.chol_kuu.as_slice(), m));
            let q = variance_form(&xt, &o.q_chol);
            let scale = kinv.amax();
            for i in 0..m {
                // The tiles on and above the diagonal are computed.
                for j in (i / FACTOR_BLOCK) * FACTOR_BLOCK..m {
                    let want = dense[(i, j)];
                    assert!(
                        (q[(i, j)] - want).abs() <= 1e-12 * scale,
                        "m = {m}, ({i}, {j}): {} vs {want}",
                        q[(i, j)]
                    );
                }
            }
        }
    }
}
