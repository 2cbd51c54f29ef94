//! Closed-form catenary localisation (paper section III-A) with its analytic Jacobian and
//! first-order covariance (section III-B). Pure math: no I/O, no clock.
//!
//! # Formulation
//!
//! The paper's solution `a = L/D`, `b = -a asinh(tan βo)`, `c = -a cosh(b/a)`,
//! `r = b + a asinh(tan βd)`, `z = a cosh((r-b)/a) + c` with `D = tan βd - tan βo` is 0/0 at
//! the taut limit (`D → 0`) and meaningless beyond `π/2`. With `u = tan β` the drone's
//! radial distance and height are divided differences,
//! `r/L = [asinh u]/[u]` and `z/L = [√(1+u²)]/[u]`, and trigonometric identities turn them
//! into expressions without any cancellation. With `m = (βo+βd)/2`, `δ = βd-βo`:
//!
//! ```text
//! z = L · sin m / cos(δ/2)
//! r = L · cos m / cos(δ/2) · asinhc(X),   X = 2 cos m sin(δ/2) / (cos βo cos βd),
//! asinhc(X) = asinh(X)/X  (= 1 at X = 0)
//! ```
//!
//! These are exact rewrites of the paper's formula for `|β| < π/2`, accurate to a few ulps
//! through `D = 0` (then `r = L cos β`, `z = L sin β`), and they are symmetric in
//! `(βo, βd)`. For elevations beyond `π/2` (the tether leaning back over the base) they
//! give the same catenary mirrored to azimuth `αo + π` (negative `r`), which is what the
//! elevation convention in `docs/frames.md` means.
//!
//! # Validity rule
//!
//! A hanging chain has a constant horizontal tension, so both end tangents lean the same
//! way, and the drone end is the steeper one. With elevations wrapped to `[-π/2, 3π/2)`
//! the physically possible pairs are
//! `V = {-π/2 ≤ βo ≤ βd ≤ π/2} ∪ {π/2 ≤ βd ≤ βo ≤ 3π/2}` (the second set is the first one
//! mirrored, tether leaning back). [`solve`] measures how far a measured pair lies from `V`
//! in the sensors' own noise (Mahalanobis distance `k` with the `βo`, `βd` std-devs):
//!
//! * `k = 0`: a possible chain; status [`SolveStatus::Ok`].
//! * `0 < k ≤ impossible_sigma` (default 5): not a possible chain, but within noise of one
//!   (near-taut tether where noise makes `D ≤ 0`, steep tether whose ends lean opposite
//!   ways around the vertical). Status [`SolveStatus::Clamped`]. The estimate is the
//!   catenary of the nearest possible pair; its covariance is the Jacobian propagation of
//!   the input covariance inflated by `1 + k²`, plus `d dᵀ` with `d` the difference between
//!   the estimate and the formula at the measured pair: it covers both readings.
//! * `k > impossible_sigma`, `L ≤ 0`, or any non-finite input: a typed [`CatenaryError`].
//!
//! Where an end of the tether is within ~17° of vertical the position is strongly
//! non-linear in the elevations, so the elevations' share of the covariance is propagated
//! to second order there (divided differences, see [`solve`]'s helpers) instead of by the
//! Jacobian alone. Every position variance is capped at `L²` (the drone cannot be farther than `L` from the
//! base), so no estimate carries a wild covariance either.

use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3};
use std::f64::consts::{FRAC_PI_2, PI, TAU};

/// One set of calibrated tether measurements (paper Table II order).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TetherMeasurement {
    /// Base azimuth, counter-clockwise from the base frame's x axis (rad).
    pub alpha_o_rad: f64,
    /// Base elevation of the tether tangent, from horizontal, positive up (rad).
    pub beta_o_rad: f64,
    /// Drone-side elevation of the tether tangent, same convention (rad).
    pub beta_d_rad: f64,
    /// Free tether length between the base exit point and the drone (m).
    pub length_m: f64,
}

/// Standard deviations of the four measurements. Defaults are the paper's Table II.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorSigmas {
    /// σ of the base azimuth (rad).
    pub alpha_o_rad: f64,
    /// σ of the base elevation (rad).
    pub beta_o_rad: f64,
    /// σ of the drone-side elevation (rad).
    pub beta_d_rad: f64,
    /// σ of the tether length (m).
    pub length_m: f64,
}

impl Default for SensorSigmas {
    fn default() -> Self {
        Self::TABLE_II
    }
}

impl SensorSigmas {
    /// The paper's measured sensor noise (Table II).
    pub const TABLE_II: SensorSigmas = SensorSigmas {
        alpha_o_rad: 0.0005,
        beta_o_rad: 0.0096,
        beta_d_rad: 0.026,
        length_m: 0.003,
    };

    /// Diagonal input covariance in the order `(αo, βo, βd, L)`.
    pub fn covariance(&self) -> Matrix4<f64> {
        Matrix4::from_diagonal(&nalgebra::Vector4::new(
            self.alpha_o_rad * self.alpha_o_rad,
            self.beta_o_rad * self.beta_o_rad,
            self.beta_d_rad * self.beta_d_rad,
            self.length_m * self.length_m,
        ))
    }
}

/// Options of [`solve`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolveOptions {
    /// Mahalanobis distance (in sensor σ) from the nearest possible chain beyond which a
    /// measurement is rejected as impossible rather than clamped.
    pub impossible_sigma: f64,
}

impl Default for SolveOptions {
    fn default() -> Self {
        Self {
            impossible_sigma: 5.0,
        }
    }
}

/// Parameters of the catenary `z(r) = a cosh((r-b)/a) + c` in the vertical plane of the
/// tether (paper eqs. 6–7), in the plane's lean direction (mirrored for elevations > π/2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CatenaryParams {
    /// `a = L/D`: horizontal tension over weight per length (m).
    pub a_m: f64,
    /// `b`: radial position of the catenary's vertex (m).
    pub b_m: f64,
    /// `c`: vertical offset of the curve (m).
    pub c_m: f64,
}

/// How a measurement was turned into an estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SolveStatus {
    /// The measured angles describe a possible hanging chain.
    Ok,
    /// Not a possible chain, but within `violation_sigma` sensor σ of one; the nearest
    /// possible chain was used and the covariance inflated (see module docs).
    Clamped {
        /// Mahalanobis distance of the measured `(βo, βd)` from the nearest possible pair.
        violation_sigma: f64,
    },
}

impl SolveStatus {
    /// Short machine-readable name (`ok`, `clamped`).
    pub fn as_str(&self) -> &'static str {
        match self {
            SolveStatus::Ok => "ok",
            SolveStatus::Clamped { .. } => "clamped",
        }
    }
}

impl Solution {
    /// Catenary parameters of the estimate, `None` for a straight (exactly taut) tether.
    pub fn params(&self) -> Option<CatenaryParams> {
        params(&self.used)
    }
}

/// Result of [`solve`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solution {
    /// Drone position in the base frame (m; x, y horizontal, z up).
    pub position_m: Vector3<f64>,
    /// Position covariance in the base frame (m²).
    pub covariance_m2: Matrix3<f64>,
    /// ∂position/∂(αo, βo, βd, L) at the measured angles.
    pub jacobian: Matrix3x4<f64>,
    /// The measurement the estimate was computed from (the nearest possible one when
    /// clamped).
    pub used: TetherMeasurement,
    /// Whether the measurement was used as is or clamped.
    pub status: SolveStatus,
}

/// Inputs that no hanging tether can produce.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CatenaryError {
    /// An input was NaN or infinite.
    #[error("non-finite input {name} = {value}")]
    NonFinite {
        /// Which input.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// The tether length was zero or negative.
    #[error("tether length {length_m} m is not positive")]
    NonPositiveLength {
        /// The measured length (m).
        length_m: f64,
    },
    /// The elevations are farther from any hanging chain than the noise allows.
    #[error(
        "impossible tether angles: beta_o = {beta_o_rad:.4} rad, beta_d = {beta_d_rad:.4} rad \
         are {violation_sigma:.1} sigma from any hanging chain (limit {limit_sigma})"
    )]
    Impossible {
        /// Measured base elevation (rad).
        beta_o_rad: f64,
        /// Measured drone elevation (rad).
        beta_d_rad: f64,
        /// Mahalanobis distance from the nearest possible pair.
        violation_sigma: f64,
        /// The configured limit.
        limit_sigma: f64,
    },
}

/// `asinh(x)/x`, accurate for all `x` (1 at 0, → 0 at ±∞).
#[inline]
pub fn asinhc(x: f64) -> f64 {
    let ax = x.abs();
    if ax < 1e-4 {
        let x2 = x * x;
        1.0 - x2 / 6.0 + 0.075 * x2 * x2
    } else if ax.is_finite() {
        x.asinh() / x
    } else {
        0.0
    }
}

/// `(asinhc(x), d/dx asinhc(x))`, accurate for all `x`, with one `asinh`.
#[inline]
fn asinhc_and_prime(x: f64) -> (f64, f64) {
    let ax = x.abs();
    if ax < 1e-3 {
        let x2 = x * x;
        let g = 1.0 - x2 / 6.0 + 0.075 * x2 * x2 - (15.0 / 336.0) * x2 * x2 * x2;
        (g, x * (-1.0 / 3.0 + 0.3 * x2 - (45.0 / 168.0) * x2 * x2))
    } else if ax < 1e150 {
        // asinh|x| = ln(|x| + √(1+x²)); √(1+x²) is needed for the derivative anyway.
        let root = (1.0 + ax * ax).sqrt();
        let ash = if ax < 0.5 {
            (ax + ax * ax / (1.0 + root)).ln_1p()
        } else {
            (ax + root).ln()
        };
        (ash / ax, (ax / root - ash) / (ax * ax) * x.signum())
    } else {
        (0.0, 0.0)
    }
}

/// Sines and cosines of both elevations and of their half-sum and half-difference, from
/// three `sin_cos` calls (angle-addition identities).
#[derive(Clone, Copy)]
struct Trig {
    so: f64,
    co: f64,
    sd: f64,
    cd: f64,
    sm: f64,
    cm: f64,
    sh: f64,
    ch: f64,
    sa: f64,
    ca: f64,
}

#[inline]
fn trig(m: &TetherMeasurement) -> Trig {
    let (sm, cm) = (0.5 * (m.beta_d_rad + m.beta_o_rad)).sin_cos();
    let (sh, ch) = (0.5 * (m.beta_d_rad - m.beta_o_rad)).sin_cos();
    let (sa, ca) = m.alpha_o_rad.sin_cos();
    Trig {
        // βo = m − h, βd = m + h
        so: sm * ch - cm * sh,
        co: cm * ch + sm * sh,
        sd: sm * ch + cm * sh,
        cd: cm * ch - sm * sh,
        sm,
        cm,
        sh,
        ch,
        sa,
        ca,
    }
}

/// Drone position in the base frame from the four measurements, by the cancellation-free
/// form of the paper's catenary (module docs). Defined and smooth for every finite input
/// except on the lines `cos β = 0`, where it stays continuous; no validity check.
#[inline]
pub fn position(m: &TetherMeasurement) -> Vector3<f64> {
    let t = trig(m);
    let sec_h = 1.0 / t.ch;
    let r = m.length_m * t.cm * sec_h * asinhc(2.0 * t.cm * t.sh / (t.co * t.cd));
    Vector3::new(r * t.ca, r * t.sa, m.length_m * t.sm * sec_h)
}

/// [`position`] and its Jacobian ∂(x, y, z)/∂(αo, βo, βd, L).
pub fn position_and_jacobian(m: &TetherMeasurement) -> (Vector3<f64>, Matrix3x4<f64>) {
    let (pos, jac, _) = evaluate(m);
    (pos, jac)
}

/// Position, Jacobian and the elevations' trigonometry.
#[inline]
fn evaluate(m: &TetherMeasurement) -> (Vector3<f64>, Matrix3x4<f64>, Trig) {
    let l = m.length_m;
    let t = trig(m);
    let Trig {
        so,
        co,
        sd,
        cd,
        sm,
        cm,
        sh,
        ch,
        sa,
        ca,
    } = t;
    let sec_h = 1.0 / ch;
    let sec2_h = sec_h * sec_h;

    // z = L sin m / cos(δ/2) and its derivatives (∂/∂βo = L/2 sec²(δ/2) cos βd, ...).
    let z = l * sm * sec_h;
    let dz_dbo = 0.5 * l * sec2_h * cd;
    let dz_dbd = 0.5 * l * sec2_h * co;

    // r = q · asinhc(X), q = L cos m / cos(δ/2).
    let q = l * cm * sec_h;
    let dq_dbo = -0.5 * l * sec2_h * sd;
    let dq_dbd = -0.5 * l * sec2_h * so;
    let cc = co * cd;
    let x_arg = 2.0 * cm * sh / cc;
    let (g, gp) = asinhc_and_prime(x_arg);
    let (dr_dbo, dr_dbd) = if x_arg.is_finite() {
        let one_m_ss = 1.0 - so * sd;
        // ∂X/∂βo = (sin βo sin βd − 1)/(cos²βo cos βd), ∂X/∂βd = (1 − sin βo sin βd)/(cos²βd cos βo)
        let dx_dbo = -one_m_ss / (co * cc);
        let dx_dbd = one_m_ss / (cd * cc);
        (dq_dbo * g + q * gp * dx_dbo, dq_dbd * g + q * gp * dx_dbd)
    } else {
        (0.0, 0.0)
    };
    let r = q * g;

    let pos = Vector3::new(r * ca, r * sa, z);
    let (dr_dl, dz_dl) = (cm * sec_h * g, sm * sec_h);
    #[rustfmt::skip]
    let jac = Matrix3x4::new(
        -r * sa, dr_dbo * ca, dr_dbd * ca, dr_dl * ca,
         r * ca, dr_dbo * sa, dr_dbd * sa, dr_dl * sa,
         0.0,    dz_dbo,      dz_dbd,      dz_dl,
    );
    (pos, jac, t)
}

/// First-order output covariance `J Σ_in Jᵀ` (paper section III-B).
#[inline]
pub fn propagate(jac: &Matrix3x4<f64>, input_cov: &Matrix4<f64>) -> Matrix3<f64> {
    jac * input_cov * jac.transpose()
}

/// [`propagate`] for independent inputs with std-devs `sig` (Table II): `(J S)(J S)ᵀ`.
#[inline]
fn propagate_diagonal(jac: &Matrix3x4<f64>, sig: &SensorSigmas) -> Matrix3<f64> {
    let js = jac
        * Matrix4::from_diagonal(&nalgebra::Vector4::new(
            sig.alpha_o_rad,
            sig.beta_o_rad,
            sig.beta_d_rad,
            sig.length_m,
        ));
    js * js.transpose()
}

/// Catenary parameters `a, b, c` (paper eqs. 6–7), `None` when `D = 0` (straight tether).
pub fn params(m: &TetherMeasurement) -> Option<CatenaryParams> {
    let (so, co) = m.beta_o_rad.sin_cos();
    let (_, cd) = m.beta_d_rad.sin_cos();
    // D = tan βd − tan βo = sin(βd − βo)/(cos βd cos βo), without cancellation.
    let d = (m.beta_d_rad - m.beta_o_rad).sin() / (co * cd);
    if d == 0.0 || !d.is_finite() {
        return None;
    }
    // Mirror to the lean direction so that the plane's r axis points along the lean.
    let sign = if co < 0.0 { -1.0 } else { 1.0 };
    let a = sign * m.length_m / d;
    let tan_o = sign * so / co;
    let b = -a * tan_o.asinh();
    let c = -a * (1.0 + tan_o * tan_o).sqrt();
    Some(CatenaryParams {
        a_m: a,
        b_m: b,
        c_m: c,
    })
}

/// Wraps an elevation into `[-π/2, 3π/2)`.
#[inline]
fn wrap_elevation(beta: f64) -> f64 {
    beta - TAU * ((beta + FRAC_PI_2) / TAU).floor()
}

/// Closest point to `p` on the segment `a–b` (2-D).
#[inline]
fn closest_on_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let ap = [p[0] - a[0], p[1] - a[1]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if len2 > 0.0 {
        ((ap[0] * ab[0] + ap[1] * ab[1]) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    [a[0] + t * ab[0], a[1] + t * ab[1]]
}

/// Nearest possible `(βo, βd)` pair to a measured one, in the metric of the angle sensors'
/// noise, and the Mahalanobis distance to it (0 when the pair is possible). Both angles
/// are returned wrapped to `[-π/2, 3π/2)`.
pub fn nearest_possible(
    beta_o_rad: f64,
    beta_d_rad: f64,
    sigmas: &SensorSigmas,
) -> ((f64, f64), f64) {
    let bo = wrap_elevation(beta_o_rad);
    let bd = wrap_elevation(beta_d_rad);
    let lo = -FRAC_PI_2;
    let mid = FRAC_PI_2;
    let hi = 1.5 * PI;
    if (lo..=mid).contains(&bo) && bo <= bd && bd <= mid {
        return ((bo, bd), 0.0);
    }
    if (mid..=hi).contains(&bo) && mid <= bd && bd <= bo {
        return ((bo, bd), 0.0);
    }
    // Outside both triangles: the nearest point lies on one of their edges. Work in
    // coordinates scaled by the σ so that Euclidean distance is the Mahalanobis distance.
    let (so, sd) = (sigmas.beta_o_rad, sigmas.beta_d_rad);
    let p = [bo / so, bd / sd];
    let s = |o: f64, d: f64| [o / so, d / sd];
    let triangles = [
        [s(lo, lo), s(lo, mid), s(mid, mid)],
        [s(mid, mid), s(hi, mid), s(hi, hi)],
    ];
    let mut best = (p, f64::INFINITY);
    for tri in &triangles {
        for (a, b) in [(tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])] {
            let c = closest_on_segment(p, a, b);
            let dist = ((c[0] - p[0]).powi(2) + (c[1] - p[1]).powi(2)).sqrt();
            if dist < best.1 {
                best = (c, dist);
            }
        }
    }
    ((best.0[0] * so, best.0[1] * sd), best.1)
}

/// Caps every variance at `limit` (m²) by scaling rows and columns, keeping correlations.
pub fn cap_variances(cov: &mut Matrix3<f64>, limit: f64) {
    for i in 0..3 {
        let v = cov[(i, i)];
        if v > limit {
            let s = (limit / v).sqrt();
            for j in 0..3 {
                cov[(i, j)] *= s;
                cov[(j, i)] *= s;
            }
        }
    }
}

/// Solves one measurement: validates it, applies the validity rule (module docs), and
/// returns the position, its covariance, the Jacobian and the catenary parameters.
pub fn solve(
    m: &TetherMeasurement,
    sigmas: &SensorSigmas,
    opts: &SolveOptions,
) -> Result<Solution, CatenaryError> {
    for (name, value) in [
        ("alpha_o_rad", m.alpha_o_rad),
        ("beta_o_rad", m.beta_o_rad),
        ("beta_d_rad", m.beta_d_rad),
        ("length_m", m.length_m),
    ] {
        if !value.is_finite() {
            return Err(CatenaryError::NonFinite { name, value });
        }
    }
    if m.length_m <= 0.0 {
        return Err(CatenaryError::NonPositiveLength {
            length_m: m.length_m,
        });
    }
    let (pos, jac, t) = evaluate(m);
    let ((bo, bd), k) = nearest_possible(m.beta_o_rad, m.beta_d_rad, sigmas);
    if k > opts.impossible_sigma {
        return Err(CatenaryError::Impossible {
            beta_o_rad: m.beta_o_rad,
            beta_d_rad: m.beta_d_rad,
            violation_sigma: k,
            limit_sigma: opts.impossible_sigma,
        });
    }
    // Clamped measurements get their angle noise inflated by 1 + k².
    let mut sig = *sigmas;
    if k > 0.0 {
        let f = (1.0 + k * k).sqrt();
        sig.beta_o_rad *= f;
        sig.beta_d_rad *= f;
    }
    let steep = t.co.abs() < STEEP_COS || t.cd.abs() < STEEP_COS;
    let mut cov = if steep {
        second_order_covariance(m, &pos, &jac, &sig, &t)
    } else {
        propagate_diagonal(&jac, &sig)
    };
    // Second-order azimuth × radius term: the across-track error is r·δα with r itself
    // uncertain, so its variance is σα²(r² + σr²); the Jacobian only has σα² r². It matters
    // when the estimated r is small against its uncertainty (steep tether).
    let radial = Vector3::new(t.ca, t.sa, 0.0);
    let across = Vector3::new(-t.sa, t.ca, 0.0);
    let var_r = (radial.transpose() * cov * radial)[0];
    cov += across * across.transpose() * (sig.alpha_o_rad * sig.alpha_o_rad * var_r);
    let (position_m, used, status) = if k == 0.0 {
        (pos, *m, SolveStatus::Ok)
    } else {
        let clamped = TetherMeasurement {
            beta_o_rad: bo,
            beta_d_rad: bd,
            ..*m
        };
        let est = position(&clamped);
        let d = pos - est;
        cov += d * d.transpose();
        (est, clamped, SolveStatus::Clamped { violation_sigma: k })
    };
    cap_variances(&mut cov, m.length_m * m.length_m);
    Ok(Solution {
        position_m,
        covariance_m2: cov,
        jacobian: jac,
        used,
        status,
    })
}

/// `|cos β|` below which an end of the tether counts as steep (within ~17° of vertical):
/// there the position is strongly non-linear in the elevations (`z ≈ L(1 − ε²/2)`, and
/// `r` has a logarithmic kink at the vertical), and first-order propagation underestimates
/// the error.
pub const STEEP_COS: f64 = 0.3;

/// Second-order covariance for steep tethers: the drone-side elevation's contribution by
/// central divided differences over `±√3 σ` (the second-order divided-difference filter of
/// Nørgaard, Poulsen & Ravn, 2000: `S1 S1ᵀ + S2 S2ᵀ`) plus the square of the second-order
/// bias that the (uncorrected) estimate carries. The base elevation (σ 2.7× smaller, so
/// its second-order terms ~7× smaller), the azimuth and the length, in which the position
/// is (nearly) linear, go through the analytic Jacobian.
fn second_order_covariance(
    m: &TetherMeasurement,
    f0: &Vector3<f64>,
    jac: &Matrix3x4<f64>,
    sig: &SensorSigmas,
    t: &Trig,
) -> Matrix3<f64> {
    const H: f64 = 1.732_050_807_568_877_2; // √3, optimal for Gaussian inputs
    let mut cov = jac.column(0) * jac.column(0).transpose() * (sig.alpha_o_rad * sig.alpha_o_rad)
        + jac.column(1) * jac.column(1).transpose() * (sig.beta_o_rad * sig.beta_o_rad)
        + jac.column(3) * jac.column(3).transpose() * (sig.length_m * sig.length_m);
    // βd moves the drone within the vertical plane at αo: work in (r, z). A step of ±2e in
    // βd moves (m, δ/2) by (±e, ±e) (one in βo would be (±e, ∓e)); the shifted sines and
    // cosines follow from angle addition, without further sin_cos calls.
    let plane = |sm: f64, cm: f64, sh: f64, ch: f64| -> nalgebra::Vector2<f64> {
        let (co, cd) = (cm * ch + sm * sh, cm * ch - sm * sh);
        let sec_h = m.length_m / ch;
        nalgebra::Vector2::new(sec_h * cm * asinhc(2.0 * cm * sh / (co * cd)), sec_h * sm)
    };
    let p0 = nalgebra::Vector2::new(f0.x * t.ca + f0.y * t.sa, f0.z);
    let lift = |v: nalgebra::Vector2<f64>| Vector3::new(v.x * t.ca, v.x * t.sa, v.y);
    let (se, ce) = (0.5 * H * sig.beta_d_rad).sin_cos();
    let eval = |dir: f64| {
        let e = dir * se;
        plane(
            t.sm * ce + t.cm * e,
            t.cm * ce - t.sm * e,
            t.sh * ce + t.ch * e,
            t.ch * ce - t.sh * e,
        )
    };
    let (fp, fm) = (eval(1.0), eval(-1.0));
    let s1 = lift((fp - fm) / (2.0 * H));
    let curv = fp + fm - 2.0 * p0;
    let s2 = lift(curv * ((H * H - 1.0).sqrt() / (2.0 * H * H)));
    cov += s1 * s1.transpose() + s2 * s2.transpose();
    let bias = curv / (2.0 * H * H);
    let bias = lift(bias);
    cov + bias * bias.transpose()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meas(alpha: f64, bo: f64, bd: f64, l: f64) -> TetherMeasurement {
        TetherMeasurement {
            alpha_o_rad: alpha,
            beta_o_rad: bo,
            beta_d_rad: bd,
            length_m: l,
        }
    }

    /// The paper's formula, literally (valid for |β| < π/2, D well away from 0).
    fn paper_position(m: &TetherMeasurement) -> Vector3<f64> {
        let d = m.beta_d_rad.tan() - m.beta_o_rad.tan();
        let a = m.length_m / d;
        let b = -a * m.beta_o_rad.tan().asinh();
        let c = -a * (b / a).cosh();
        let r = b + a * m.beta_d_rad.tan().asinh();
        let z = a * ((r - b) / a).cosh() + c;
        Vector3::new(r * m.alpha_o_rad.cos(), r * m.alpha_o_rad.sin(), z)
    }

    #[test]
    fn table_ii_sample_matches_design_reference() {
        let m = meas(1.774, 0.841, 1.117, 4.284);
        let s = solve(&m, &SensorSigmas::TABLE_II, &SolveOptions::default()).unwrap();
        let want = Vector3::new(-0.46693, 2.26614, 3.58959);
        assert!(
            (s.position_m - want).abs().max() < 1e-5,
            "{:?}",
            s.position_m
        );
        let sd: Vec<f64> = (0..3).map(|i| s.covariance_m2[(i, i)].sqrt()).collect();
        for (got, want) in sd.iter().zip([0.0131, 0.0632, 0.0390]) {
            assert!((got - want).abs() < 5e-4, "std-devs {sd:?}");
        }
        assert_eq!(s.status, SolveStatus::Ok);
    }

    #[test]
    fn agrees_with_paper_formula_away_from_taut() {
        for &(a, bo, bd, l) in &[
            (0.3, 0.2, 0.9, 3.0),
            (-2.0, -0.3, 1.2, 5.0),
            (1.0, 0.7, 0.75, 2.0),
            (3.0, 1.2, 1.5, 4.5),
        ] {
            let m = meas(a, bo, bd, l);
            let ours = position(&m);
            let theirs = paper_position(&m);
            assert!(
                (ours - theirs).norm() < 1e-9 * l,
                "{m:?}: {ours:?} vs {theirs:?}"
            );
        }
    }

    #[test]
    fn params_reproduce_the_curve_through_origin_and_drone() {
        let m = meas(0.0, 0.3, 1.0, 4.0);
        let p = params(&m).unwrap();
        let pos = position(&m);
        let curve = |r: f64| p.a_m * ((r - p.b_m) / p.a_m).cosh() + p.c_m;
        assert!(curve(0.0).abs() < 1e-12);
        assert!((curve(pos.x) - pos.z).abs() < 1e-9);
        assert!(params(&meas(0.0, 0.5, 0.5, 1.0)).is_none());
    }

    #[test]
    fn mirrored_elevations_lean_back_over_the_base() {
        // (βo, βd) beyond π/2 describe the chain at azimuth α + π with elevations π − β.
        let m = meas(0.4, PI - 0.9, PI - 1.3, 3.0);
        let mirror = meas(0.4 + PI, 0.9, 1.3, 3.0);
        let s = solve(&m, &SensorSigmas::TABLE_II, &SolveOptions::default()).unwrap();
        assert_eq!(s.status, SolveStatus::Ok);
        assert!((s.position_m - position(&mirror)).norm() < 1e-12);
    }

    #[test]
    fn straight_up_and_crossing_the_vertical_stay_sane() {
        let sig = SensorSigmas::TABLE_II;
        let opts = SolveOptions::default();
        for &(bo, bd) in &[
            (FRAC_PI_2, FRAC_PI_2),
            (FRAC_PI_2 + 0.01, FRAC_PI_2 - 0.01),
            (FRAC_PI_2 - 0.01, FRAC_PI_2 + 0.02),
            (FRAC_PI_2 - 0.05, FRAC_PI_2),
            (1.5, 1.6),
            (1.6, 1.58),
        ] {
            let s = solve(&meas(0.7, bo, bd, 3.0), &sig, &opts).unwrap();
            assert!(
                s.position_m.norm() <= 3.0 * 1.01,
                "{bo} {bd}: {:?}",
                s.position_m
            );
            assert!(s.position_m.z > 2.9, "{bo} {bd}: {:?}", s.position_m);
            assert!(s.covariance_m2.iter().all(|v| v.is_finite()));
            for i in 0..3 {
                assert!(s.covariance_m2[(i, i)] <= 9.0 + 1e-9);
            }
        }
    }

    #[test]
    fn below_taut_within_noise_is_clamped_to_the_chord() {
        let sig = SensorSigmas::TABLE_II;
        let m = meas(0.0, 0.6, 0.59, 2.0);
        let s = solve(&m, &sig, &SolveOptions::default()).unwrap();
        match s.status {
            SolveStatus::Clamped { violation_sigma } => assert!(violation_sigma < 1.0),
            other => panic!("{other:?}"),
        }
        // The estimate is a straight chord (βo = βd) of length L.
        assert!((s.position_m.norm() - 2.0).abs() < 1e-12);
        // The covariance covers the distance to the unclamped formula.
        let d = position(&m) - s.position_m;
        let inv = s.covariance_m2.try_inverse().unwrap();
        assert!((d.transpose() * inv * d)[0] <= 1.0 + 1e-9);
    }

    #[test]
    fn impossible_inputs_are_typed_errors() {
        let sig = SensorSigmas::TABLE_II;
        let o = SolveOptions::default();
        assert!(matches!(
            solve(&meas(0.0, 1.0, 0.3, 2.0), &sig, &o),
            Err(CatenaryError::Impossible { .. })
        ));
        assert!(matches!(
            solve(&meas(0.0, 0.3, 0.5, 0.0), &sig, &o),
            Err(CatenaryError::NonPositiveLength { .. })
        ));
        assert!(matches!(
            solve(&meas(0.0, 0.3, 0.5, -1.0), &sig, &o),
            Err(CatenaryError::NonPositiveLength { .. })
        ));
        assert!(matches!(
            solve(&meas(f64::NAN, 0.3, 0.5, 1.0), &sig, &o),
            Err(CatenaryError::NonFinite {
                name: "alpha_o_rad",
                ..
            })
        ));
        assert!(matches!(
            solve(&meas(0.0, 0.3, f64::INFINITY, 1.0), &sig, &o),
            Err(CatenaryError::NonFinite {
                name: "beta_d_rad",
                ..
            })
        ));
        // The drone end leaning back far past the vertical while the base leans forward.
        assert!(matches!(
            solve(&meas(0.0, 0.2, 2.9, 2.0), &sig, &o),
            Err(CatenaryError::Impossible { .. })
        ));
    }

    #[test]
    fn nearest_possible_is_identity_inside_and_projects_outside() {
        let sig = SensorSigmas::TABLE_II;
        assert_eq!(nearest_possible(0.2, 0.5, &sig), ((0.2, 0.5), 0.0));
        let ((bo, bd), k) = nearest_possible(0.5, 0.5 - 0.01, &sig);
        assert!((bo - bd).abs() < 1e-12);
        let want_k = 0.01 / (sig.beta_o_rad.powi(2) + sig.beta_d_rad.powi(2)).sqrt();
        assert!((k - want_k).abs() < 1e-9, "{k} vs {want_k}");
        // Wrapping: the same direction expressed with 2π added is still possible.
        assert_eq!(nearest_possible(0.2 + TAU, 0.5 - TAU, &sig).1, 0.0);
    }

    #[test]
    fn asinhc_and_its_derivative_are_continuous_across_branches() {
        for &x in &[1e-4f64, 1e-3] {
            let lo = asinhc(x * (1.0 - 1e-9));
            let hi = asinhc(x * (1.0 + 1e-9));
            assert!((lo - hi).abs() < 1e-12);
            let lo = asinhc_and_prime(x * (1.0 - 1e-9)).1;
            let hi = asinhc_and_prime(x * (1.0 + 1e-9)).1;
            assert!((lo - hi).abs() < 1e-9, "{lo} {hi}");
        }
        assert_eq!(asinhc(0.0), 1.0);
        assert_eq!(asinhc(f64::INFINITY), 0.0);
    }
}
