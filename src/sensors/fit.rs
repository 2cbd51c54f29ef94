//! The calibration fits behind `tetherloc calibrate`: from a few points `(raw, known value)`
//! taken with a sensor held at known angles (or the tether paid out to known lengths, or
//! known weights hung on the load cell) to the maps of [`crate::sensors::calib`], with the
//! residual of every point. Pure: plain values in, values or a typed [`FitError`] out.
//!
//! * Angle axes: a straight line `rad = offset_rad + rad_per_count · counts` (the form
//!   `[adc.*]` / `[tms.alpha_o]` / `[tms.beta_o]` take), exact through two points, the
//!   least-squares line through three (the third point's residual shows how far the
//!   potentiometer is from linear).
//! * Length encoder: the same line between counts and metres, written as
//!   `length_zero_counts` / `counts_per_m`.
//! * Load cell: the quadratic `[tms] tension_coeffs`, exact through three points (a line
//!   through two).
//!
//! The fits are done on centred and scaled raw values, so counts of 10⁹ (a long tether on
//! a fine encoder) lose no precision.

use crate::sensors::calib::{LinearCal, TetherCal};
use nalgebra::{DMatrix, DVector};

/// One calibration point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    /// What the sensor read (counts or raw units, averaged over a few scans).
    pub raw: f64,
    /// The known value it was held at (rad, m or N).
    pub value: f64,
}

/// Why a set of points gives no calibration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    /// Not enough points for the fit.
    #[error("{got} point(s): a {what} needs at least {need}")]
    TooFewPoints {
        /// Points given.
        got: usize,
        /// Points needed.
        need: usize,
        /// The fit (`line`, `quadratic`).
        what: &'static str,
    },
    /// A raw reading or a known value is NaN or infinite.
    #[error("point {index}: raw {raw}, value {value}: not a finite number")]
    NonFinite {
        /// 1-based point number.
        index: usize,
        /// Its raw reading.
        raw: f64,
        /// Its known value.
        value: f64,
    },
    /// Two points read the same raw value: the sensor did not move between them (or
    /// another axis was moved).
    #[error(
        "points {first} and {second} both read {raw}: the sensor did not move between them (is it the axis that was moved?)"
    )]
    DuplicateRaw {
        /// 1-based number of the first point.
        first: usize,
        /// 1-based number of the second.
        second: usize,
        /// The raw value both read.
        raw: f64,
    },
    /// The known values are all the same: the slope is zero.
    #[error("every point was held at the same value {value}: hold the sensor at different values")]
    SameValue {
        /// The value.
        value: f64,
    },
}

/// A polynomial fit `value = c0 + c1·raw + c2·raw²` and the residual of every point.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    /// Coefficients `[c0, c1, c2]` (`c2 = 0` for a line).
    pub coeffs: [f64; 3],
    /// `known value − fitted value` per point, in the points' order (value units).
    pub residuals: Vec<f64>,
}

impl Fit {
    /// The fitted value at `raw`.
    pub fn eval(&self, raw: f64) -> f64 {
        let [c0, c1, c2] = self.coeffs;
        c0 + raw * (c1 + raw * c2)
    }

    /// Largest `|residual|` (0 for an exact fit).
    pub fn max_abs_residual(&self) -> f64 {
        self.residuals.iter().fold(0.0, |m, r| m.max(r.abs()))
    }
}

/// Checks the points: all finite, no two with the same raw value, not all at one value.
fn check(points: &[Point], need: usize, what: &'static str) -> Result<(), FitError> {
    if points.len() < need {
        return Err(FitError::TooFewPoints {
            got: points.len(),
            need,
            what,
        });
    }
    for (i, p) in points.iter().enumerate() {
        if !p.raw.is_finite() || !p.value.is_finite() {
            return Err(FitError::NonFinite {
                index: i + 1,
                raw: p.raw,
                value: p.value,
            });
        }
    }
    for (i, p) in points.iter().enumerate() {
        if let Some(j) = points[i + 1..].iter().position(|q| q.raw == p.raw) {
            return Err(FitError::DuplicateRaw {
                first: i + 1,
                second: i + j + 2,
                raw: p.raw,
            });
        }
    }
    if points.iter().all(|p| p.value == points[0].value) {
        return Err(FitError::SameValue {
            value: points[0].value,
        });
    }
    Ok(())
}

/// Least-squares polynomial of `degree` (1 or 2) through the points, exact when there
/// are `degree + 1` of them.
fn fit_poly(points: &[Point], degree: usize, what: &'static str) -> Result<Fit, FitError> {
    check(points, degree + 1, what)?;
    let n = points.len() as f64;
    let mean = points.iter().map(|p| p.raw).sum::<f64>() / n;
    let scale = points
        .iter()
        .fold(0.0f64, |m, p| m.max((p.raw - mean).abs()));
    // Distinct raw values (checked) make the scale > 0 and the Vandermonde matrix of the
    // scaled values full rank.
    let u: Vec<f64> = points.iter().map(|p| (p.raw - mean) / scale).collect();
    let a = DMatrix::from_fn(points.len(), degree + 1, |i, k| u[i].powi(k as i32));
    let y = DVector::from_iterator(points.len(), points.iter().map(|p| p.value));
    let b = a
        .svd(true, true)
        .solve(&y, 1e-14)
        .map_err(|_| FitError::TooFewPoints {
            got: points.len(),
            need: degree + 1,
            what,
        })?;
    let b2 = if degree == 2 { b[2] } else { 0.0 };
    // value = b0 + b1·u + b2·u², u = (raw − mean)/scale, expanded in powers of raw.
    let (m, s) = (mean, scale);
    let coeffs = [
        b[0] - b[1] * m / s + b2 * m * m / (s * s),
        b[1] / s - 2.0 * b2 * m / (s * s),
        b2 / (s * s),
    ];
    let mut fit = Fit {
        coeffs,
        residuals: vec![],
    };
    // Residuals in the scaled variable: the expanded form cancels digits at large counts.
    fit.residuals = points
        .iter()
        .zip(&u)
        .map(|(p, &ui)| p.value - (b[0] + ui * (b[1] + ui * b2)))
        .collect();
    Ok(fit)
}

/// A straight line through two or more points.
pub fn fit_line(points: &[Point]) -> Result<Fit, FitError> {
    fit_poly(points, 1, "line")
}

/// A quadratic through three or more points.
pub fn fit_quadratic(points: &[Point]) -> Result<Fit, FitError> {
    fit_poly(points, 2, "quadratic")
}

/// The raw range `[min, max]` a calibration holds over: the points and every raw value
/// seen while calibrating (`seen`, e.g. the sweep through the sensor's travel), widened
/// on each side by `margin` × the span (so a reading a count past the last point is kept).
pub fn raw_range(points: &[Point], seen: Option<(f64, f64)>, margin: f64) -> (f64, f64) {
    let (mut lo, mut hi) = seen.unwrap_or((f64::INFINITY, f64::NEG_INFINITY));
    for p in points {
        lo = lo.min(p.raw);
        hi = hi.max(p.raw);
    }
    let pad = (hi - lo) * margin.max(0.0);
    (lo - pad, hi + pad)
}

/// One angle axis calibrated from points `(counts, rad)`.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisFit {
    /// The calibration, over [`raw_range`] of the points and `seen`.
    pub cal: LinearCal,
    /// Residual of every point (rad).
    pub residuals_rad: Vec<f64>,
}

/// Calibrates angle axis `axis` from points `(counts, rad)` (two or more, see
/// [`fit_line`]), valid over the points and the `seen` raw range widened by `margin`.
pub fn angle_axis(
    axis: &'static str,
    points: &[Point],
    seen: Option<(f64, f64)>,
    margin: f64,
) -> Result<AxisFit, FitError> {
    let fit = fit_line(points)?;
    let (min_counts, max_counts) = raw_range(points, seen, margin);
    Ok(AxisFit {
        cal: LinearCal {
            axis,
            offset_rad: fit.coeffs[0],
            rad_per_count: fit.coeffs[1],
            min_counts,
            max_counts,
        },
        residuals_rad: fit.residuals,
    })
}

/// The length encoder calibrated from points `(counts, metres of free tether)`.
#[derive(Debug, Clone, PartialEq)]
pub struct LengthFit {
    /// Encoder count at zero free length (`[tms] length_zero_counts`).
    pub length_zero_counts: f64,
    /// Counts per metre (`[tms] counts_per_m`; negative when the count falls as the
    /// tether pays out).
    pub counts_per_m: f64,
    /// Residual of every point (m).
    pub residuals_m: Vec<f64>,
}

/// Calibrates the length encoder from two or more points `(counts, m)`.
pub fn length_encoder(points: &[Point]) -> Result<LengthFit, FitError> {
    let fit = fit_line(points)?;
    // metres = c0 + c1·counts  ⇔  counts = (metres − c0)/c1 = zero + counts_per_m·metres.
    let [c0, c1, _] = fit.coeffs;
    Ok(LengthFit {
        length_zero_counts: -c0 / c1,
        counts_per_m: 1.0 / c1,
        residuals_m: fit.residuals,
    })
}

impl LengthFit {
    /// This fit in a [`TetherCal`] (range and tension taken from `base`).
    pub fn apply_to(&self, base: &TetherCal) -> TetherCal {
        TetherCal {
            length_zero_counts: self.length_zero_counts,
            counts_per_m: self.counts_per_m,
            ..*base
        }
    }
}

/// The load cell calibrated from points `(raw, N)`: quadratic through three or more,
/// a line through two. Its raw range stays the configured `[tms] tension_raw_range`: the
/// weights at hand rarely reach the tensions of a flight.
#[derive(Debug, Clone, PartialEq)]
pub struct TensionFit {
    /// `[tms] tension_coeffs` `[c0, c1, c2]`.
    pub coeffs: [f64; 3],
    /// Residual of every point (N).
    pub residuals_n: Vec<f64>,
}

/// Calibrates the load cell from points `(raw, N)`.
pub fn load_cell(points: &[Point]) -> Result<TensionFit, FitError> {
    let fit = if points.len() >= 3 {
        fit_quadratic(points)?
    } else {
        fit_line(points)?
    };
    Ok(TensionFit {
        coeffs: fit.coeffs,
        residuals_n: fit.residuals,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn pts(v: &[(f64, f64)]) -> Vec<Point> {
        v.iter().map(|&(raw, value)| Point { raw, value }).collect()
    }

    #[test]
    fn two_points_give_the_exact_line_and_zero_residuals() {
        let a = angle_axis(
            "gimbal_a",
            &pts(&[(1000.0, -0.5), (3000.0, 0.5)]),
            None,
            0.0,
        )
        .unwrap();
        assert!((a.cal.rad_per_count - 5e-4).abs() < 1e-15);
        assert!((a.cal.offset_rad + 1.0).abs() < 1e-12);
        assert_eq!((a.cal.min_counts, a.cal.max_counts), (1000.0, 3000.0));
        assert!(a.residuals_rad.iter().all(|r| r.abs() < 1e-12));
        assert!((a.cal.apply(2000.0).unwrap()).abs() < 1e-12);
    }

    #[test]
    fn three_points_give_the_least_squares_line_and_its_residuals() {
        // 3 mrad of bow in the middle point: the line takes a third of it (residuals −1, +2, −1 mrad).
        let f = fit_line(&pts(&[(0.0, 0.0), (1000.0, 0.503), (2000.0, 1.0)])).unwrap();
        assert!((f.coeffs[1] - 5e-4).abs() < 1e-12, "{f:?}");
        assert!((f.residuals[1] - 0.002).abs() < 1e-12, "{f:?}");
        assert!((f.residuals[0] + 0.001).abs() < 1e-12, "{f:?}");
        assert!((f.residuals.iter().sum::<f64>()).abs() < 1e-12);
        assert!((f.max_abs_residual() - 0.002).abs() < 1e-12);
    }

    #[test]
    fn the_range_is_the_points_and_the_sweep_widened_by_the_margin() {
        let p = pts(&[(1000.0, -0.5), (3000.0, 0.5)]);
        assert_eq!(raw_range(&p, Some((500.0, 2000.0)), 0.1), (250.0, 3250.0));
        assert_eq!(raw_range(&p, None, 0.0), (1000.0, 3000.0));
    }

    #[test]
    fn length_encoder_from_two_known_lengths() {
        // 4096 counts per metre, zero at 100 counts, counting down as the tether pays out.
        let l =
            length_encoder(&pts(&[(100.0 - 4096.0, 1.0), (100.0 - 4096.0 * 5.0, 5.0)])).unwrap();
        assert!((l.counts_per_m + 4096.0).abs() < 1e-9, "{l:?}");
        assert!((l.length_zero_counts - 100.0).abs() < 1e-9, "{l:?}");
        let cal = l.apply_to(&TetherCal {
            length_zero_counts: 0.0,
            counts_per_m: 1.0,
            length_range_m: (0.2, 100.0),
            tension_coeffs: [0.0; 3],
            tension_raw_range: (0.0, 1.0),
        });
        assert!((cal.length_m(100.0 - 4096.0 * 4.284).unwrap() - 4.284).abs() < 1e-12);
    }

    #[test]
    fn load_cell_quadratic_through_three_weights() {
        let truth = |r: f64| 0.5 + 0.01 * r + 2e-6 * r * r;
        let p = pts(&[
            (0.0, truth(0.0)),
            (1000.0, truth(1000.0)),
            (3000.0, truth(3000.0)),
        ]);
        let t = load_cell(&p).unwrap();
        for (got, want) in t.coeffs.iter().zip([0.5, 0.01, 2e-6]) {
            assert!((got - want).abs() < 1e-9 * want.max(1.0), "{:?}", t.coeffs);
        }
        // Two weights: a line.
        let t = load_cell(&p[..2]).unwrap();
        assert_eq!(t.coeffs[2], 0.0);
    }

    #[test]
    fn bad_points_are_typed_errors() {
        assert_eq!(
            fit_line(&pts(&[(1.0, 0.0)])),
            Err(FitError::TooFewPoints {
                got: 1,
                need: 2,
                what: "line"
            })
        );
        assert!(matches!(
            fit_quadratic(&pts(&[(1.0, 0.0), (2.0, 1.0)])),
            Err(FitError::TooFewPoints { need: 3, .. })
        ));
        assert_eq!(
            fit_line(&pts(&[(5.0, 0.0), (7.0, 1.0), (5.0, 0.3)])),
            Err(FitError::DuplicateRaw {
                first: 1,
                second: 3,
                raw: 5.0
            })
        );
        assert!(matches!(
            fit_line(&pts(&[(5.0, 0.0), (f64::NAN, 1.0)])),
            Err(FitError::NonFinite { index: 2, .. })
        ));
        assert!(matches!(
            fit_line(&pts(&[(5.0, f64::INFINITY), (6.0, 1.0)])),
            Err(FitError::NonFinite { index: 1, .. })
        ));
        assert_eq!(
            length_encoder(&pts(&[(5.0, 2.0), (900.0, 2.0)])),
            Err(FitError::SameValue { value: 2.0 })
        );
        let e = fit_line(&pts(&[(5.0, 0.0), (5.0, 1.0)]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("did not move"), "{e}");
    }

    proptest! {
        /// Points on any line through an angle range (counts up to 10⁹ included) give
        /// that line back, and the map reads every point's value back. Counts are
        /// integers, as a converter gives them (a fractional count near 10⁹ is already
        /// rounded by its f64, by up to 1e-8 of a 12-count step).
        #[test]
        fn any_line_is_recovered(offset in -3.0f64..3.0, slope in 1e-6f64..1e-2,
                                 base in -1_000_000_000i64..1_000_000_000,
                                 step in 10i64..10_000, n in 2usize..5) {
            let (base, step) = (base as f64, step as f64);
            let p: Vec<Point> = (0..n).map(|i| Point {
                raw: base + step * i as f64,
                value: offset + slope * step * i as f64,
            }).collect();
            let a = angle_axis("alpha_o", &p, None, 0.0).unwrap();
            prop_assert!((a.cal.rad_per_count - slope).abs() <= 1e-9 * slope);
            for q in &p {
                let got = a.cal.apply(q.raw).unwrap();
                prop_assert!((got - q.value).abs() < 1e-6, "{got} vs {}", q.value);
            }
            prop_assert!(a.residuals_rad.iter().all(|r| r.abs() < 1e-9));
        }
    }
}
