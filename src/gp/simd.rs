//! The prediction's hot loops, hand-vectorised for AVX2/FMA with portable fallbacks: the
//! kernel vector `k(Z, x)` ([`kernel_vector`], with a 4-lane `exp`), and the quadratic
//! form `kᵀ Q k` over `Q`'s upper triangle packed in 4 × 4 tiles ([`pack_upper`],
//! [`packed_quad`]), in cache-line aligned buffers ([`AlignedF64`]). The CPU is asked once
//! (the standard library caches it); the vector paths stay within a few ulp of the scalar
//! ones (the tests print the worst distance).

// Index loops mirror the formulas (sums over d, j, k); iterator chains would hide them.
#![allow(clippy::needless_range_loop)]

use crate::gp::model::{KernelKind, INPUT_DIM};
use nalgebra::DMatrix;

/// One output's kernel and its inducing points divided by the length-scales, in the two
/// layouts the kernel vector reads.
#[derive(Debug, Clone)]
pub(super) struct KernelPoints {
    /// Kernel family.
    pub(super) kind: KernelKind,
    /// Signal variance `s²` (normalised units²).
    pub(super) variance: f64,
    /// `1/ℓ_d`.
    pub(super) inv_ls: [f64; INPUT_DIM],
    /// `Z/ℓ`, row-major `m × 7` (the scalar kernel vector and the naive path).
    pub(super) z_scaled: Vec<f64>,
    /// `Z/ℓ` column-major, `7 × m_pad` (`z_t[d·m_pad + i]`, zero past `m`): four inducing
    /// points per vector load in the SIMD kernel vector.
    pub(super) z_t: AlignedF64,
    /// Inducing points.
    pub(super) m: usize,
    /// The model's inputs (7 or 11, `InputKind::dim`): the kernels sum over these only;
    /// the padding beyond is zero in both `Z/ℓ` and the input, so it adds exact zeros.
    pub(super) dims: usize,
}

impl KernelPoints {
    /// From the inducing inputs `z` (row-major, `m` rows of `INPUT_DIM` normalised inputs,
    /// the first `dims` of them the model's).
    pub(super) fn new(
        kind: KernelKind,
        variance: f64,
        inv_ls: [f64; INPUT_DIM],
        z: &[f64],
        dims: usize,
    ) -> KernelPoints {
        assert!((1..=INPUT_DIM).contains(&dims));
        let m = z.len() / INPUT_DIM;
        let z_scaled: Vec<f64> = z
            .chunks_exact(INPUT_DIM)
            .flat_map(|r| (0..INPUT_DIM).map(move |d| r[d] * inv_ls[d]))
            .collect();
        let m_pad = m.div_ceil(4) * 4;
        let mut z_t = AlignedF64::zeros(INPUT_DIM * m_pad);
        for (i, zi) in z_scaled.chunks_exact(INPUT_DIM).enumerate() {
            for d in 0..INPUT_DIM {
                z_t[d * m_pad + i] = zi[d];
            }
        }
        KernelPoints {
            kind,
            variance,
            inv_ls,
            z_scaled,
            z_t,
            m,
            dims,
        }
    }

    /// `m` padded to a multiple of 4: the length of a kernel vector.
    pub(super) fn m_pad(&self) -> usize {
        self.m.div_ceil(4) * 4
    }
}

/// Which code computes the kernel vectors and quadratic forms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PredictPath {
    /// The fastest the CPU has: AVX2/FMA on an x86_64 CPU that has them (asked once at
    /// run time), else the portable code.
    #[default]
    Native,
    /// The portable code (no intrinsics), whatever the CPU: what an ARM (aarch64)
    /// companion computer runs; forced by `tetherloc bench gp --portable`.
    Portable,
}

impl PredictPath {
    /// The code this path runs on this CPU, for reports: `"AVX2/FMA"` or `"portable"`.
    pub fn name(self) -> &'static str {
        match self {
            #[cfg(target_arch = "x86_64")]
            PredictPath::Native if has_avx2_fma() => "AVX2/FMA",
            _ => "portable",
        }
    }
}

/// `k(Z, x)` into `k` (`k.len()` = `m_pad`) for the scaled input `xs = x_n/ℓ`: `m` kernel
/// values, then zeros; AVX2/FMA when the CPU has it.
pub(super) fn kernel_vector(o: &KernelPoints, xs: &[f64; INPUT_DIM], k: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU supports the features the function was compiled for.
        unsafe { kernel_vector_avx2(o, xs, k) };
        return;
    }
    kernel_vector_portable(o, xs, k);
}

/// Packs the upper triangle of the symmetric `m × m` `q` for [`packed_quad`]: the
/// off-diagonal entries as they are, the diagonal halved, zeros below the diagonal and
/// past `m`, so that `kᵀ q k = 2 Σ_{i ≤ j} q'_ij k_i k_j`. Rows go in blocks of four
/// (rows `4b .. 4b+4`, `m` padded to a multiple of 4); a block holds columns `4b ..
/// m_pad` as 4-column tiles, and a tile is the four rows' four entries, row after row:
/// one sequential stream in the order the quadratic form reads it.
pub(super) fn pack_upper(q: &DMatrix<f64>, m: usize) -> AlignedF64 {
    let nb = m.div_ceil(4);
    let mut packed = AlignedF64::zeros(packed_len(4 * nb));
    let mut at = 0;
    for b in 0..nb {
        for tile in b..nb {
            for i in 4 * b..4 * b + 4 {
                for jj in 4 * tile..4 * tile + 4 {
                    packed[at] = match jj {
                        _ if i >= m || jj >= m || jj < i => 0.0,
                        _ if jj == i => 0.5 * q[(i, i)],
                        _ => q[(i, jj)],
                    };
                    at += 1;
                }
            }
        }
    }
    packed
}

/// One cache line of `f64`: the storage unit of [`AlignedF64`].
#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
struct Line([f64; 8]);

/// A buffer of `f64` that starts on a 64-byte (cache-line) boundary, so that no 4-lane
/// load at a multiple of 4 straddles two lines (a `Vec<f64>` from the allocator is only
/// 16-byte aligned: half such loads would be split, which costs the bandwidth-bound
/// quadratic form about a fifth of its speed).
#[derive(Debug, Clone, Default)]
pub(super) struct AlignedF64 {
    lines: Vec<Line>,
    len: usize,
}

impl AlignedF64 {
    /// `len` zeros.
    pub(super) fn zeros(len: usize) -> AlignedF64 {
        let mut a = AlignedF64::default();
        a.reset(len);
        a
    }

    /// Makes it `len` zeros, keeping the allocation when it is large enough.
    pub(super) fn reset(&mut self, len: usize) {
        self.lines.clear();
        self.lines.resize(len.div_ceil(8), Line([0.0; 8]));
        self.len = len;
    }
}

impl std::ops::Deref for AlignedF64 {
    type Target = [f64];
    fn deref(&self) -> &[f64] {
        // SAFETY: `Line` is `repr(C)` around `[f64; 8]` (size 64, no padding), so the
        // lines are 8·lines.len() ≥ len contiguous, initialised `f64`.
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr().cast::<f64>(), self.len) }
    }
}

impl std::ops::DerefMut for AlignedF64 {
    fn deref_mut(&mut self) -> &mut [f64] {
        // SAFETY: as in `deref`, and the slice borrows `self` mutably.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast::<f64>(), self.len) }
    }
}

/// Whether the AVX2/FMA kernels can run (the result is cached by the standard library).
#[cfg(target_arch = "x86_64")]
fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// `e^x` on `N` lanes in plain `f64` arithmetic (no intrinsics: the compiler turns the
/// lane loops into SSE2 or NEON), for lanes with `|x| ≤ EXP_SIMD_MAX_ABS`: the algorithm
/// of [`exp_avx2`] without fused multiply-adds, so the reduction `r = x − n ln2` takes
/// fdlibm's split of `ln2` whose high part has 21 trailing zero bits (`n·LN2_HI` is exact
/// for `|n| < 2^21`), and the same degree-13 Taylor polynomial evaluated in Estrin's
/// form. Each lane's operations are the same whatever `N`. The tests find it within 2 ulp
/// of the scalar `exp` (`N` = 4 and 8).
#[inline(always)]
fn exp_portable<const N: usize>(x: [f64; N]) -> [f64; N] {
    // fdlibm's ln2_hi and ln2_lo, by their bits.
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
    const ROUND: f64 = 6755399441055744.0;
    let mut y = [0.0; N];
    for l in 0..N {
        let shifted = x[l] * std::f64::consts::LOG2_E + ROUND;
        let n = shifted - ROUND;
        let r = (x[l] - n * LN2_HI) - n * LN2_LO;
        // p(r) = Σ c[i+2] r^i, i = 0..11, in Estrin's form: four dependent levels instead
        // of Horner's eleven, so the lanes' multiplies overlap (Horner is latency-bound).
        let c = &INV_FACTORIAL;
        let r2 = r * r;
        let r4 = r2 * r2;
        let q: [f64; 6] = std::array::from_fn(|j| c[2 + 2 * j] + c[3 + 2 * j] * r);
        let s0 = q[0] + q[1] * r2;
        let s1 = q[2] + q[3] * r2;
        let s2 = q[4] + q[5] * r2;
        let p = (s0 + s1 * r4) + s2 * (r4 * r4);
        let e = (p * r2 + r) + 1.0;
        // 2^n: (n + 1023) in the exponent field, from the integer in `shifted`'s low bits.
        let two_n = f64::from_bits(shifted.to_bits().wrapping_add(1023) << 52);
        y[l] = e * two_n;
    }
    y
}

/// The kernel values of the inducing points `first .. first + k.len()` into `k`
/// (`k.len()` a multiple of `N`), `N` at a time from the column-major `z_t` (`m_pad`
/// columns; the layout of [`kernel_vector_avx2`]) with [`exp_portable`]: lane loops over
/// fixed-size arrays, which the compiler vectorises for SSE2 and NEON alike. A group with
/// an argument out of the vector `exp`'s range is done by the scalar code. Lanes past `m`
/// are not zeroed.
#[inline(always)]
fn kernel_groups_portable<const N: usize>(
    o: &KernelPoints,
    xs: &[f64; INPUT_DIM],
    m_pad: usize,
    first: usize,
    k: &mut [f64],
) {
    for (c, out) in (first..).step_by(N).zip(k.chunks_exact_mut(N)) {
        let mut u = [0.0f64; N];
        for d in 0..o.dims {
            let z = &o.z_t[d * m_pad + c..d * m_pad + c + N];
            for l in 0..N {
                let t = z[l] - xs[d];
                u[l] += t * t;
            }
        }
        let in_range = |x: &[f64; N]| x.iter().all(|v| v.abs() <= EXP_SIMD_MAX_ABS);
        let f = match o.kind {
            KernelKind::Se => {
                let x = u.map(|v| -0.5 * v);
                in_range(&x).then(|| exp_portable(x))
            }
            KernelKind::Matern52 => {
                let r = u.map(|v| (5.0 * v).sqrt());
                let x = r.map(|v| -v);
                in_range(&x).then(|| {
                    let e = exp_portable(x);
                    std::array::from_fn(|l| (1.0 + r[l] + r[l] * r[l] / 3.0) * e[l])
                })
            }
        };
        match f {
            Some(f) => {
                for l in 0..N {
                    out[l] = o.variance * f[l];
                }
            }
            None => {
                for l in 0..N {
                    out[l] = o.variance * o.kind.f(u[l]);
                }
            }
        }
    }
}

/// The kernel vector without intrinsics: the portable path, what an aarch64 companion
/// computer runs. Eight inducing points per group ([`kernel_groups_portable`]; the last
/// four, when `m_pad` is not a multiple of 8, as a group of four): eight lanes are four
/// independent two-lane chains through the `sqrt` and the `exp`, where four lanes left
/// the two-lane units waiting on the chains' latency (`tetherloc bench gp --portable`
/// times both). The same operations per lane as [`kernel_vector_portable_by4`], so the
/// same values, bit for bit (tested).
pub(super) fn kernel_vector_portable(o: &KernelPoints, xs: &[f64; INPUT_DIM], k: &mut [f64]) {
    let m_pad = k.len();
    assert!(m_pad.is_multiple_of(4) && o.z_t.len() == INPUT_DIM * m_pad);
    let m8 = m_pad / 8 * 8;
    let (by8, rest) = k.split_at_mut(m8);
    kernel_groups_portable::<8>(o, xs, m_pad, 0, by8);
    kernel_groups_portable::<4>(o, xs, m_pad, m8, rest);
    for kv in &mut k[o.m..] {
        *kv = 0.0;
    }
}

/// The portable kernel vector four inducing points at a time: the portable path's
/// previous version, kept as `bench gp`'s baseline for [`kernel_vector_portable`].
pub(super) fn kernel_vector_portable_by4(o: &KernelPoints, xs: &[f64; INPUT_DIM], k: &mut [f64]) {
    let m_pad = k.len();
    assert!(m_pad.is_multiple_of(4) && o.z_t.len() == INPUT_DIM * m_pad);
    kernel_groups_portable::<4>(o, xs, m_pad, 0, k);
    for kv in &mut k[o.m..] {
        *kv = 0.0;
    }
}

/// The kernel vector with the scalar `exp` (and the row-major inducing points): the
/// reference the vector paths are tested against, and with [`packed_quad_scalar`] the
/// portable path as it was before it was vectorised (`bench gp`'s baseline for it).
pub(super) fn kernel_vector_generic(o: &KernelPoints, xs: &[f64; INPUT_DIM], k: &mut [f64]) {
    for (kv, z) in k.iter_mut().zip(o.z_scaled.chunks_exact(INPUT_DIM)) {
        let mut u = 0.0;
        for d in 0..o.dims {
            let t = z[d] - xs[d];
            u += t * t;
        }
        *kv = o.variance * o.kind.f(u);
    }
}

/// `1/n!`, the Taylor coefficients of `exp` up to degree 13 ([`exp_avx2`]).
const INV_FACTORIAL: [f64; 14] = [
    1.0,
    1.0,
    1.0 / 2.0,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5040.0,
    1.0 / 40320.0,
    1.0 / 362880.0,
    1.0 / 3628800.0,
    1.0 / 39916800.0,
    1.0 / 479001600.0,
    1.0 / 6227020800.0,
];

/// Largest `|x|` [`exp_avx2`] handles; outside (and for NaN) the scalar `exp` is used.
/// `e^-700 ≈ 1e-304` is still a normal number.
const EXP_SIMD_MAX_ABS: f64 = 700.0;

/// `e^x` on four lanes, all of which have `|x| ≤ EXP_SIMD_MAX_ABS` (the caller checks):
/// `x = n ln2 + r` with `n` the nearest integer to `x/ln2` and `ln2` split in two parts
/// (the products are exact in the FMA), `|r| ≤ ln2/2`; `e^r` by its Taylor series to
/// degree 13 (truncation ≤ 6e-18 relative) in Horner form, `1 + (r + r²·p(r))` last;
/// times `2^n` built in the exponent bits. The tests find it within 1 ulp of the scalar
/// `exp` (they allow 2).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_avx2(x: std::arch::x86_64::__m256d) -> std::arch::x86_64::__m256d {
    use std::arch::x86_64::*;
    const LN2_HI: f64 = std::f64::consts::LN_2;
    // ln 2 − LN2_HI.
    const LN2_LO: f64 = 2.319_046_813_846_299_6e-17;
    // 1.5·2^52: adding it rounds to an integer and leaves the integer in the low bits.
    const ROUND: f64 = 6755399441055744.0;
    let shifted = _mm256_fmadd_pd(
        x,
        _mm256_set1_pd(std::f64::consts::LOG2_E),
        _mm256_set1_pd(ROUND),
    );
    let n = _mm256_sub_pd(shifted, _mm256_set1_pd(ROUND));
    let r = _mm256_fnmadd_pd(n, _mm256_set1_pd(LN2_HI), x);
    let r = _mm256_fnmadd_pd(n, _mm256_set1_pd(LN2_LO), r);
    let mut p = _mm256_set1_pd(INV_FACTORIAL[13]);
    for &c in INV_FACTORIAL[2..13].iter().rev() {
        p = _mm256_fmadd_pd(p, r, _mm256_set1_pd(c));
    }
    let y = _mm256_add_pd(
        _mm256_fmadd_pd(p, _mm256_mul_pd(r, r), r),
        _mm256_set1_pd(1.0),
    );
    // 2^n: (n + 1023) in the exponent field (n + 1023 ∈ [13, 2033] for |x| ≤ 700).
    let two_n = _mm256_slli_epi64::<52>(_mm256_add_epi64(
        _mm256_castpd_si256(shifted),
        _mm256_set1_epi64x(1023),
    ));
    _mm256_mul_pd(y, _mm256_castsi256_pd(two_n))
}

/// Whether every lane has `|x| ≤ EXP_SIMD_MAX_ABS` (false for NaN).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_avx2_in_range(x: std::arch::x86_64::__m256d) -> bool {
    use std::arch::x86_64::*;
    let abs = _mm256_andnot_pd(_mm256_set1_pd(-0.0), x);
    let ok = _mm256_cmp_pd::<_CMP_LE_OQ>(abs, _mm256_set1_pd(EXP_SIMD_MAX_ABS));
    _mm256_movemask_pd(ok) == 0b1111
}

/// Four kernel values `k(z_c.., x)`, `c .. c + 4`, from the column-major inducing points
/// (`z_t`; lanes past `m` are not zeroed), with [`exp_avx2`]. The squared distance and the
/// Matérn polynomial are the scalar code's operations in the scalar code's order; only
/// `exp` differs (≈ 1 ulp). A group with an argument out of the vector `exp`'s range (an
/// input far from these inducing points, or not finite) is done by the scalar code.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn kernel_group_avx2(
    o: &KernelPoints,
    xv: &[std::arch::x86_64::__m256d; INPUT_DIM],
    m_pad: usize,
    c: usize,
) -> std::arch::x86_64::__m256d {
    use std::arch::x86_64::*;
    debug_assert!(c + 4 <= m_pad && o.z_t.len() == INPUT_DIM * m_pad);
    let zp = o.z_t.as_ptr();
    let mut u = _mm256_setzero_pd();
    for d in 0..o.dims {
        // SAFETY (caller): c + 4 ≤ m_pad and z_t has INPUT_DIM·m_pad entries.
        let t = _mm256_sub_pd(_mm256_loadu_pd(zp.add(d * m_pad + c)), xv[d]);
        u = _mm256_add_pd(u, _mm256_mul_pd(t, t));
    }
    let f = match o.kind {
        KernelKind::Se => {
            let x = _mm256_mul_pd(_mm256_set1_pd(-0.5), u);
            exp_avx2_in_range(x).then(|| exp_avx2(x))
        }
        KernelKind::Matern52 => {
            let r = _mm256_sqrt_pd(_mm256_mul_pd(_mm256_set1_pd(5.0), u));
            let x = _mm256_xor_pd(r, _mm256_set1_pd(-0.0));
            exp_avx2_in_range(x).then(|| {
                let poly = _mm256_add_pd(
                    _mm256_add_pd(_mm256_set1_pd(1.0), r),
                    _mm256_div_pd(_mm256_mul_pd(r, r), _mm256_set1_pd(3.0)),
                );
                _mm256_mul_pd(poly, exp_avx2(x))
            })
        }
    };
    match f {
        Some(f) => _mm256_mul_pd(_mm256_set1_pd(o.variance), f),
        None => {
            let mut lanes = [0.0; 4];
            _mm256_storeu_pd(lanes.as_mut_ptr(), u);
            for v in &mut lanes {
                *v = o.variance * o.kind.f(*v);
            }
            _mm256_loadu_pd(lanes.as_ptr())
        }
    }
}

/// `xs` in every lane, one vector per input.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn broadcast_inputs(xs: &[f64; INPUT_DIM]) -> [std::arch::x86_64::__m256d; INPUT_DIM] {
    use std::arch::x86_64::*;
    let mut xv = [_mm256_setzero_pd(); INPUT_DIM];
    for d in 0..INPUT_DIM {
        xv[d] = _mm256_set1_pd(xs[d]);
    }
    xv
}

/// The kernel vector with [`kernel_group_avx2`] (`k.len()` = `m_pad`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn kernel_vector_avx2(o: &KernelPoints, xs: &[f64; INPUT_DIM], k: &mut [f64]) {
    use std::arch::x86_64::*;
    let m_pad = k.len();
    assert!(m_pad.is_multiple_of(4) && o.z_t.len() == INPUT_DIM * m_pad);
    let xv = broadcast_inputs(xs);
    for (c, out) in (0..m_pad).step_by(4).zip(k.chunks_exact_mut(4)) {
        // SAFETY: c + 4 ≤ m_pad (asserted layout); `out` has four entries.
        _mm256_storeu_pd(out.as_mut_ptr(), kernel_group_avx2(o, &xv, m_pad, c));
    }
    for kv in &mut k[o.m..] {
        *kv = 0.0;
    }
}

/// How far ahead (in `f64`, 2 KiB) the quadratic form prefetches `Q` into L1. The loop
/// is bound by the L2 → L1 bandwidth (`Q` is ~365 KB per output, beyond L1, within L2),
/// and the hardware prefetchers alone leave part of it unused.
#[cfg(target_arch = "x86_64")]
const QUAD_PREFETCH_AHEAD: usize = 256;

/// Block `b` of the quadratic form (rows `4b .. 4b+4`, tiles `b .. nb`) read from `qp`
/// on: `tot[r] += k_{4b+r} · (row 4b+r of Q')·k`, lane-wise. Each 4-lane load of `k` serves
/// the four rows' tiles, and two tiles per step keep eight independent FMA chains in
/// flight (one chain per row would be bound by the FMA latency). Returns the pointer past
/// the block.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn quad_block_avx2(
    qp: *const f64,
    k: &[f64],
    b: usize,
    tot: &mut [std::arch::x86_64::__m256d; 4],
) -> *const f64 {
    use std::arch::x86_64::*;
    // SAFETY (caller): `qp` points at block b, 16·(nb − b) readable entries; k has 4·nb.
    let nb = k.len() / 4;
    let kp = k.as_ptr();
    let mut qp = qp;
    let mut a = [_mm256_setzero_pd(); 8];
    let mut c = b;
    while c + 2 <= nb {
        for line in 0..4 {
            // A prefetch never faults; the address may lie past the end of `Q`.
            _mm_prefetch::<_MM_HINT_T0>(
                qp.wrapping_add(QUAD_PREFETCH_AHEAD + 8 * line) as *const i8
            );
        }
        let k0 = _mm256_loadu_pd(kp.add(4 * c));
        let k1 = _mm256_loadu_pd(kp.add(4 * c + 4));
        for r in 0..4 {
            a[r] = _mm256_fmadd_pd(_mm256_loadu_pd(qp.add(4 * r)), k0, a[r]);
            a[r + 4] = _mm256_fmadd_pd(_mm256_loadu_pd(qp.add(16 + 4 * r)), k1, a[r + 4]);
        }
        qp = qp.add(32);
        c += 2;
    }
    if c < nb {
        let k0 = _mm256_loadu_pd(kp.add(4 * c));
        for r in 0..4 {
            a[r] = _mm256_fmadd_pd(_mm256_loadu_pd(qp.add(4 * r)), k0, a[r]);
        }
        qp = qp.add(16);
    }
    for r in 0..4 {
        tot[r] = _mm256_fmadd_pd(
            _mm256_set1_pd(k[4 * b + r]),
            _mm256_add_pd(a[r], a[r + 4]),
            tot[r],
        );
    }
    qp
}

/// The horizontal sum of four vectors.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn hsum4_avx2(v: &[std::arch::x86_64::__m256d; 4]) -> f64 {
    use std::arch::x86_64::*;
    let t = _mm256_add_pd(_mm256_add_pd(v[0], v[1]), _mm256_add_pd(v[2], v[3]));
    let mut lanes = [0.0f64; 4];
    _mm256_storeu_pd(lanes.as_mut_ptr(), t);
    (lanes[0] + lanes[1]) + (lanes[2] + lanes[3])
}

/// `kᵀ Q k` block by block with [`quad_block_avx2`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn packed_quad_avx2(q: &[f64], k: &[f64]) -> f64 {
    use std::arch::x86_64::*;
    let m_pad = k.len();
    assert!(m_pad.is_multiple_of(4) && q.len() == packed_len(m_pad));
    let mut qp = q.as_ptr();
    let mut tot = [_mm256_setzero_pd(); 4];
    for b in 0..m_pad / 4 {
        // SAFETY: the blocks are read in their packed order and add up to q.len().
        qp = quad_block_avx2(qp, k, b, &mut tot);
    }
    2.0 * hsum4_avx2(&tot)
}

/// Number of `f64` in [`pack_upper`]'s layout for `k.len() = m_pad`.
fn packed_len(m_pad: usize) -> usize {
    let nb = m_pad / 4;
    8 * nb * (nb + 1)
}

/// Two `f64` lanes: the width of a 128-bit vector register, SSE2's and NEON's alike, so
/// each operation on a `V2` below is one vector instruction on both (written as whole
/// two-lane values, the compiler's straight-line vectoriser maps them one to one; written
/// as loops over four lanes, it paired the lanes crosswise and spent a shuffle per load).
type V2 = [f64; 2];

/// `acc + a·b` lane-wise (a multiply and an add: Rust never fuses them by itself).
#[inline(always)]
fn mul_add2(acc: V2, a: V2, b: V2) -> V2 {
    [acc[0] + a[0] * b[0], acc[1] + a[1] * b[1]]
}

/// `s[i], s[i + 1]`.
#[inline(always)]
fn load2(s: &[f64], i: usize) -> V2 {
    [s[i], s[i + 1]]
}

/// One tile's contribution to its four rows' accumulators: `a[r] += (tile row r)·k_t`,
/// as two-lane halves (`k0, k1`: the two halves of the tile's four entries of `k`); one
/// add on each accumulator's chain per tile.
#[inline(always)]
fn tile_rows(a: &mut [V2; 4], tile: &[f64], k0: V2, k1: V2) {
    for r in 0..4 {
        let (lo, hi) = (load2(tile, 4 * r), load2(tile, 4 * r + 2));
        a[r] = add2(a[r], add2(mul2(lo, k0), mul2(hi, k1)));
    }
}

/// `a + b` lane-wise.
#[inline(always)]
fn add2(a: V2, b: V2) -> V2 {
    [a[0] + b[0], a[1] + b[1]]
}

/// `a·b` lane-wise.
#[inline(always)]
fn mul2(a: V2, b: V2) -> V2 {
    [a[0] * b[0], a[1] * b[1]]
}

/// `kᵀ Q k` without intrinsics, in two-lane vectors ([`V2`]). Two blocks of rows at a
/// time (rows `4b .. 4b+8`): each load of a tile's `k` entries serves both blocks' tiles
/// of that column, so a tile costs 8 loads of `Q` and 1 of `k` (a load port, not the
/// arithmetic, is the limit on SSE2), with eight independent add chains (one per row), at
/// the end weighted by the rows' own `k`. Accumulators and operands fit in SSE2's 16
/// vector registers (NEON has 32).
pub(super) fn packed_quad_portable(q: &[f64], k: &[f64]) -> f64 {
    let nb = k.len() / 4;
    assert!(k.len().is_multiple_of(4) && q.len() == packed_len(k.len()));
    let mut tot = [[0.0f64; 2]; 4];
    let mut weigh = |a: &[V2; 4], b: usize| {
        for r in 0..4 {
            tot[r] = mul_add2(tot[r], [k[4 * b + r]; 2], a[r]);
        }
    };
    // `rest`: the packed tiles from block `b` on; block b has `nb − b` tiles, columns b..nb.
    let mut rest = q;
    let mut b = 0;
    while b < nb {
        let kb = &k[4 * b..];
        let (block0, after) = rest.split_at(16 * (nb - b));
        let mut a0 = [[0.0f64; 2]; 4];
        // The diagonal tile (column b) belongs to block b alone.
        tile_rows(&mut a0, &block0[..16], load2(kb, 0), load2(kb, 2));
        if b + 1 == nb {
            weigh(&a0, b);
            break;
        }
        let (block1, after) = after.split_at(16 * (nb - b - 1));
        let mut a1 = [[0.0f64; 2]; 4];
        for ((kt, t0), t1) in kb[4..]
            .chunks_exact(4)
            .zip(block0[16..].chunks_exact(16))
            .zip(block1.chunks_exact(16))
        {
            let (k0, k1) = (load2(kt, 0), load2(kt, 2));
            tile_rows(&mut a0, t0, k0, k1);
            tile_rows(&mut a1, t1, k0, k1);
        }
        weigh(&a0, b);
        weigh(&a1, b + 1);
        rest = after;
        b += 2;
    }
    let s = add2(add2(tot[0], tot[1]), add2(tot[2], tot[3]));
    2.0 * (s[0] + s[1])
}

/// `kᵀ Q k` one row's dot product at a time (the tiles of [`packed_quad_portable`], one
/// add chain per row): the portable path's quadratic form before it was vectorised, kept
/// as `bench gp`'s baseline.
pub(super) fn packed_quad_scalar(q: &[f64], k: &[f64]) -> f64 {
    let dot4 = |a: &[f64], b: &[f64]| (a[0] * b[0] + a[1] * b[1]) + (a[2] * b[2] + a[3] * b[3]);
    let nb = k.len() / 4;
    assert!(k.len().is_multiple_of(4) && q.len() == packed_len(k.len()));
    let mut tiles = q.chunks_exact(16);
    let mut acc = 0.0;
    for b in 0..nb {
        let mut rows = [0.0; 4];
        for kt in k[4 * b..].chunks_exact(4) {
            let tile = tiles.next().expect("length checked");
            for (r, row) in rows.iter_mut().zip(tile.chunks_exact(4)) {
                *r += dot4(row, kt);
            }
        }
        acc += dot4(&rows, &k[4 * b..4 * b + 4]);
    }
    2.0 * acc
}

/// `kᵀ Q k` for `Q` packed by [`pack_upper`] (`k` zero-padded to a multiple of 4);
/// AVX2/FMA when the CPU has it.
pub(super) fn packed_quad(q: &[f64], k: &[f64]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU supports the features the function was compiled for.
        return unsafe { packed_quad_avx2(q, k) };
    }
    packed_quad_portable(q, k)
}

/// `v ← e^v` element-wise, four lanes at a time with [`exp_avx2`] (or [`exp_portable`]
/// without AVX2/FMA), within 2 ulp of the scalar `exp`; a group with a lane out of the
/// vector range (`|x| > 700`, NaN) and the last `len % 4` elements take the scalar `exp`.
/// The training's kernel matrices (`gp::train::bound`) are its caller.
pub(crate) fn exp_in_place(v: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU supports the features the function was compiled for.
        unsafe { exp_in_place_avx2(v) };
        return;
    }
    let in_range = |x: &[f64; 4]| x.iter().all(|v| v.abs() <= EXP_SIMD_MAX_ABS);
    let mut groups = v.chunks_exact_mut(4);
    for g in &mut groups {
        let x: [f64; 4] = [g[0], g[1], g[2], g[3]];
        let y = if in_range(&x) {
            exp_portable(x)
        } else {
            x.map(f64::exp)
        };
        g.copy_from_slice(&y);
    }
    for x in groups.into_remainder() {
        *x = x.exp();
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_in_place_avx2(v: &mut [f64]) {
    use std::arch::x86_64::*;
    let mut groups = v.chunks_exact_mut(4);
    for g in &mut groups {
        let x = _mm256_loadu_pd(g.as_ptr());
        if exp_avx2_in_range(x) {
            _mm256_storeu_pd(g.as_mut_ptr(), exp_avx2(x));
        } else {
            for e in g.iter_mut() {
                *e = e.exp();
            }
        }
    }
    for x in groups.into_remainder() {
        *x = x.exp();
    }
}

/// Dot product (short vectors: the kernel vector and `L⁻ᵀ m`), four partial sums.
pub(super) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut s = [0.0; 4];
    for (x, y) in a.chunks_exact(4).zip(b.chunks_exact(4)) {
        for l in 0..4 {
            s[l] += x[l] * y[l];
        }
    }
    let tail: f64 = a
        .chunks_exact(4)
        .remainder()
        .iter()
        .zip(b.chunks_exact(4).remainder())
        .map(|(x, y)| x * y)
        .sum();
    (s[0] + s[1]) + (s[2] + s[3]) + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::model::{synthetic_model_with, InputKind};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The outputs' kernels of a synthetic motion-input model of `m` inducing points, as
    /// loading the file builds them.
    fn kernel_points(m: usize, seed: u64, kind: KernelKind) -> Vec<KernelPoints> {
        synthetic_model_with(m, seed, kind, InputKind::Motion)
            .outputs
            .iter()
            .map(|o| {
                let inv_ls = std::array::from_fn(|d| 1.0 / o.lengthscales[d]);
                KernelPoints::new(
                    o.kernel,
                    o.variance,
                    inv_ls,
                    &o.inducing.concat(),
                    INPUT_DIM,
                )
            })
            .collect()
    }

    /// A paper model's kernels sum over its seven inputs only: the same values, bit for
    /// bit, as over all `INPUT_DIM` with the padding's zeros (every path).
    #[test]
    fn a_paper_models_kernels_skip_the_padding_exactly() {
        for kind in [KernelKind::Se, KernelKind::Matern52] {
            let model = synthetic_model_with(37, 5, kind, InputKind::Paper);
            for o in &model.outputs {
                let mut inv_ls = [1.0; INPUT_DIM];
                for (d, l) in o.lengthscales.iter().enumerate() {
                    inv_ls[d] = 1.0 / l;
                }
                let z: Vec<f64> = o
                    .inducing
                    .iter()
                    .flat_map(|r| (0..INPUT_DIM).map(|d| r.get(d).copied().unwrap_or(0.0)))
                    .collect();
                let seven = KernelPoints::new(o.kernel, o.variance, inv_ls, &z, 7);
                let all = KernelPoints::new(o.kernel, o.variance, inv_ls, &z, INPUT_DIM);
                let mut rng = ChaCha8Rng::seed_from_u64(9);
                for _ in 0..20 {
                    let xs: [f64; INPUT_DIM] = std::array::from_fn(|d| {
                        if d < 7 {
                            rng.random_range(-2.0..2.0)
                        } else {
                            0.0
                        }
                    });
                    let n = seven.m_pad();
                    for f in [kernel_vector, kernel_vector_portable, kernel_vector_generic] {
                        let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
                        f(&seven, &xs, &mut a);
                        f(&all, &xs, &mut b);
                        assert_eq!(
                            a.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                            b.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                        );
                    }
                }
            }
        }
    }

    /// How many representable doubles apart two finite doubles of the same sign are.
    fn ulps(a: f64, b: f64) -> u64 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs()
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn exp4(x: [f64; 4]) -> ([f64; 4], bool) {
        use std::arch::x86_64::*;
        let v = _mm256_loadu_pd(x.as_ptr());
        let mut y = [0.0; 4];
        _mm256_storeu_pd(y.as_mut_ptr(), exp_avx2(v));
        (y, exp_avx2_in_range(v))
    }

    #[test]
    fn simd_exp_in_place_is_within_two_ulp_and_takes_the_scalar_exp_out_of_range() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        // 4001 values: groups of four and a remainder; one group has a lane beyond 700.
        let mut x: Vec<f64> = (0..4001).map(|_| rng.random_range(-60.0..5.0)).collect();
        x[8] = -750.0;
        x[13] = f64::NAN;
        let want: Vec<f64> = x.iter().map(|v| v.exp()).collect();
        let mut got = x.clone();
        exp_in_place(&mut got);
        let mut worst = 0;
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            if w.is_nan() {
                assert!(g.is_nan(), "element {i}: {g}");
                continue;
            }
            worst = worst.max(ulps(*g, *w));
        }
        println!("exp_in_place: worst {worst} ulp");
        assert!(worst <= 2, "worst {worst} ulp");
        assert_eq!(got[8], 0.0f64.max((-750.0f64).exp()));
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn simd_exp_is_within_two_ulp_of_the_scalar_exp() {
        if !has_avx2_fma() {
            return;
        }
        let ln2 = std::f64::consts::LN_2;
        let lim = EXP_SIMD_MAX_ABS;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut xs = vec![0.0, -0.0, 1e-300, -1e-300, 1e-17, -1e-17, lim, -lim];
        // The ends of the reduction interval, where |r| is largest.
        for n in -1010..=1010 {
            for x in [(n as f64 + 0.5) * ln2, n as f64 * ln2]
                .into_iter()
                .filter(|x| *x != 0.0)
            {
                for y in [
                    x,
                    f64::from_bits(x.to_bits() + 1),
                    f64::from_bits(x.to_bits() - 1),
                ] {
                    if y.abs() <= lim {
                        xs.push(y);
                    }
                }
            }
        }
        xs.extend((0..200_000).map(|_| rng.random_range(-lim..=lim)));
        // The kernels' typical arguments.
        xs.extend((0..200_000).map(|_| rng.random_range(-20.0..=0.0)));
        let mut worst = 0;
        for chunk in xs.chunks(4) {
            let mut x = [0.0; 4];
            x[..chunk.len()].copy_from_slice(chunk);
            // SAFETY: the CPU has AVX2 and FMA (checked above).
            let (y, in_range) = unsafe { exp4(x) };
            assert!(in_range);
            for l in 0..chunk.len() {
                worst = worst.max(ulps(y[l], x[l].exp()));
            }
        }
        println!("SIMD exp: worst {worst} ulp from the scalar exp");
        assert!(worst <= 2, "SIMD exp is {worst} ulp from the scalar exp");
        // Out-of-range and NaN lanes send the group to the scalar code.
        for bad in [-lim * 1.001, lim * 1.001, f64::NAN, f64::NEG_INFINITY] {
            // SAFETY: as above.
            let (_, in_range) = unsafe { exp4([0.0, bad, -1.0, -2.0]) };
            assert!(!in_range, "{bad}");
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn simd_kernel_vector_matches_the_scalar_one() {
        if !has_avx2_fma() {
            return;
        }
        let mut worst = 0;
        for m in [1, 2, 3, 4, 5, 17, 300] {
            for kind in [KernelKind::Se, KernelKind::Matern52] {
                let points = kernel_points(m, 11 + m as u64, kind);
                let mut rng = ChaCha8Rng::seed_from_u64(m as u64);
                for trial in 0..40 {
                    // Far inputs take the scalar fallback for some or all groups.
                    let xn: [f64; INPUT_DIM] = match trial {
                        0 => [1e3; INPUT_DIM],
                        1 => [40.0; INPUT_DIM],
                        2 => [25.0; INPUT_DIM],
                        3 => [f64::NAN; INPUT_DIM],
                        _ => std::array::from_fn(|_| rng.random_range(-3.0..3.0)),
                    };
                    for o in &points {
                        let xs: [f64; INPUT_DIM] = std::array::from_fn(|d| xn[d] * o.inv_ls[d]);
                        let mut a = vec![1.0; o.m_pad()];
                        let mut b = vec![0.0; o.m_pad()];
                        // SAFETY: the CPU has AVX2 and FMA (checked above).
                        unsafe { kernel_vector_avx2(o, &xs, &mut a) };
                        kernel_vector_generic(o, &xs, &mut b);
                        for i in 0..o.m {
                            if b[i].is_nan() {
                                assert!(a[i].is_nan());
                            } else {
                                worst = worst.max(ulps(a[i], b[i]));
                            }
                        }
                        assert!(a[o.m..].iter().all(|v| *v == 0.0));
                    }
                }
            }
        }
        println!("SIMD kernel vector: worst {worst} ulp from the scalar one");
        assert!(
            worst <= 4,
            "SIMD kernel vector is {worst} ulp from the scalar one"
        );
    }

    #[test]
    fn portable_exp_is_within_two_ulp_of_the_scalar_exp() {
        let ln2 = std::f64::consts::LN_2;
        let lim = EXP_SIMD_MAX_ABS;
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut xs = vec![0.0, -0.0, 1e-300, -1e-300, 1e-17, -1e-17, lim, -lim];
        for n in -1010..=1010 {
            for x in [(n as f64 + 0.5) * ln2, n as f64 * ln2] {
                if x.abs() <= lim {
                    xs.push(x);
                }
            }
        }
        xs.extend((0..20_000).map(|_| rng.random_range(-lim..lim)));
        xs.extend((0..20_000).map(|_| rng.random_range(-30.0..0.0)));
        let mut worst = 0;
        for c in xs.chunks(8) {
            let mut x = [0.0; 8];
            x[..c.len()].copy_from_slice(c);
            let y = exp_portable(x);
            // Four lanes (the last kernel group, `exp_in_place`) give the same values.
            let (lo, hi) = x.split_at(4);
            for (part, at) in [(lo, 0), (hi, 4)] {
                let y4 = exp_portable::<4>(part.try_into().unwrap());
                for l in 0..4 {
                    assert_eq!(y4[l].to_bits(), y[at + l].to_bits(), "{}", part[l]);
                }
            }
            for l in 0..8 {
                worst = worst.max(ulps(y[l], x[l].exp()));
            }
        }
        println!("portable exp: worst {worst} ulp from the scalar exp");
        assert!(
            worst <= 2,
            "portable exp is {worst} ulp from the scalar exp"
        );
    }

    #[test]
    fn portable_kernel_vector_is_within_four_ulp_of_the_scalar_one() {
        let mut worst = 0;
        for kind in [KernelKind::Se, KernelKind::Matern52] {
            for m in [1, 3, 4, 5, 9, 17, 64, 300] {
                let points = kernel_points(m, 21 + m as u64, kind);
                let mut rng = ChaCha8Rng::seed_from_u64(m as u64 + 100);
                for trial in 0..40 {
                    // Far inputs take the scalar fallback for some or all groups.
                    let xn: [f64; INPUT_DIM] = match trial {
                        0 => [1e3; INPUT_DIM],
                        1 => [40.0; INPUT_DIM],
                        2 => [f64::NAN; INPUT_DIM],
                        _ => std::array::from_fn(|_| rng.random_range(-3.0..3.0)),
                    };
                    for o in &points {
                        let xs: [f64; INPUT_DIM] = std::array::from_fn(|d| xn[d] * o.inv_ls[d]);
                        let mut a = vec![1.0; o.m_pad()];
                        let mut b = vec![0.0; o.m_pad()];
                        let mut by4 = vec![1.0; o.m_pad()];
                        kernel_vector_portable(o, &xs, &mut a);
                        kernel_vector_generic(o, &xs, &mut b);
                        // Eight lanes per group (and four for the last group when
                        // m_pad is not a multiple of 8) give the four-lane version's
                        // values, bit for bit (NaN for NaN, whatever its sign bit).
                        kernel_vector_portable_by4(o, &xs, &mut by4);
                        for (i, (v, w)) in a.iter().zip(&by4).enumerate() {
                            assert!(
                                v.to_bits() == w.to_bits() || (v.is_nan() && w.is_nan()),
                                "m = {m}, {kind:?}, trial {trial}, point {i}: {v:e} vs {w:e}"
                            );
                        }
                        for i in 0..o.m {
                            if b[i].is_nan() {
                                assert!(a[i].is_nan());
                            } else {
                                worst = worst.max(ulps(a[i], b[i]));
                            }
                        }
                        assert!(a[o.m..].iter().all(|v| *v == 0.0));
                    }
                }
            }
        }
        println!("portable kernel vector: worst {worst} ulp from the scalar one");
        assert!(
            worst <= 4,
            "portable kernel vector is {worst} ulp from the scalar one"
        );
    }

    #[test]
    fn packed_quad_matches_the_dense_form() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for m in [1, 2, 3, 4, 5, 7, 8, 9, 16, 17, 31, 33, 64, 65, 100, 300] {
            let a = DMatrix::from_fn(m, m, |_, _| rng.random_range(-1.0..1.0));
            let q = &a + a.transpose();
            let m_pad = m.div_ceil(4) * 4;
            let packed = pack_upper(&q, m);
            assert_eq!(packed.len(), packed_len(m_pad));
            let mut k: Vec<f64> = (0..m).map(|_| rng.random_range(-1.0..1.0)).collect();
            k.resize(m_pad, 0.0);
            let (mut dense, mut scale) = (0.0, 0.0);
            for i in 0..m {
                for j in 0..m {
                    let t = k[i] * q[(i, j)] * k[j];
                    dense += t;
                    scale += t.abs();
                }
            }
            for (name, v) in [
                ("portable", packed_quad_portable(&packed, &k)),
                ("scalar", packed_quad_scalar(&packed, &k)),
            ] {
                assert!(
                    (v - dense).abs() <= 1e-13 * scale,
                    "m = {m}: {name} {v} vs {dense}"
                );
            }
            #[cfg(target_arch = "x86_64")]
            if has_avx2_fma() {
                // SAFETY: the CPU has AVX2 and FMA.
                let simd = unsafe { packed_quad_avx2(&packed, &k) };
                assert!(
                    (simd - dense).abs() <= 1e-13 * scale,
                    "m = {m}: {simd} vs {dense}"
                );
            }
        }
    }

    #[test]
    fn aligned_buffer_is_cache_line_aligned_and_zeroed() {
        let mut a = AlignedF64::zeros(13);
        assert_eq!(a.len(), 13);
        assert_eq!(a.as_ptr() as usize % 64, 0);
        a[12] = 3.0;
        a.reset(5);
        assert_eq!(&a[..], &[0.0; 5]);
        a.reset(300);
        assert!(a.iter().all(|v| *v == 0.0) && a.len() == 300);
        assert_eq!(a.as_ptr() as usize % 64, 0);
        assert!(AlignedF64::default().is_empty());
    }
}
