//! Sensor calibration shared by the TMS stream and the ADS1115: per-axis linear maps from
//! raw counts to engineering units with a calibrated range, and the quadratic tension fit.
//! Pure: plain values in, values or a typed error out.

/// A reading outside the range its calibration was made over.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("{axis}: raw value {raw} outside the calibrated range [{min}, {max}]")]
pub struct OutOfRange {
    /// Which axis (`alpha_o`, `gimbal_a`, `length`, …).
    pub axis: &'static str,
    /// The raw value.
    pub raw: f64,
    /// Lower end of the calibrated range (raw units).
    pub min: f64,
    /// Upper end of the calibrated range (raw units).
    pub max: f64,
}

/// Linear calibration of one angle axis, `rad = offset_rad + rad_per_count · counts`, valid
/// for `min_counts ≤ counts ≤ max_counts` (the range the potentiometer/encoder was
/// calibrated over, as the paper calibrates its potentiometers against a protractor).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinearCal {
    /// Axis name, for messages and counters.
    pub axis: &'static str,
    /// Angle at zero counts (rad).
    pub offset_rad: f64,
    /// Slope (rad per count).
    pub rad_per_count: f64,
    /// Smallest calibrated raw value (counts).
    pub min_counts: f64,
    /// Largest calibrated raw value (counts).
    pub max_counts: f64,
}

impl LinearCal {
    /// Raw counts → rad, or [`OutOfRange`].
    pub fn apply(&self, counts: f64) -> Result<f64, OutOfRange> {
        if !(self.min_counts..=self.max_counts).contains(&counts) {
            return Err(OutOfRange {
                axis: self.axis,
                raw: counts,
                min: self.min_counts,
                max: self.max_counts,
            });
        }
        Ok(self.offset_rad + self.rad_per_count * counts)
    }
}

/// Calibration of the tether management system's length encoder and load cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TetherCal {
    /// Encoder count at zero free length (counts).
    pub length_zero_counts: f64,
    /// Encoder counts per metre of paid-out tether (counts/m, sign gives direction).
    pub counts_per_m: f64,
    /// Calibrated length range (m).
    pub length_range_m: (f64, f64),
    /// Tension fit `N = c0 + c1·r + c2·r²` over the raw load-cell value `r`.
    pub tension_coeffs: [f64; 3],
    /// Calibrated raw load-cell range.
    pub tension_raw_range: (f64, f64),
}

impl TetherCal {
    /// Encoder counts → free tether length (m).
    pub fn length_m(&self, counts: f64) -> Result<f64, OutOfRange> {
        let l = (counts - self.length_zero_counts) / self.counts_per_m;
        let (lo, hi) = self.length_range_m;
        if !(lo..=hi).contains(&l) {
            return Err(OutOfRange {
                axis: "length",
                raw: counts,
                min: lo * self.counts_per_m + self.length_zero_counts,
                max: hi * self.counts_per_m + self.length_zero_counts,
            });
        }
        Ok(l)
    }

    /// Raw load-cell value → tension (N), quadratic fit.
    pub fn tension_n(&self, raw: f64) -> Result<f64, OutOfRange> {
        let (lo, hi) = self.tension_raw_range;
        if !(lo..=hi).contains(&raw) {
            return Err(OutOfRange {
                axis: "tension",
                raw,
                min: lo,
                max: hi,
            });
        }
        let [c0, c1, c2] = self.tension_coeffs;
        Ok(c0 + raw * (c1 + raw * c2))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_axis_and_range() {
        let c = LinearCal {
            axis: "gimbal_a",
            offset_rad: -1.0,
            rad_per_count: 1e-3,
            min_counts: 0.0,
            max_counts: 2000.0,
        };
        assert!((c.apply(1500.0).unwrap() - 0.5).abs() < 1e-12);
        assert_eq!(c.apply(2000.5).unwrap_err().axis, "gimbal_a");
        assert!(c.apply(f64::NAN).is_err());
    }

    #[test]
    fn tether_length_and_quadratic_tension() {
        let c = TetherCal {
            length_zero_counts: 100.0,
            counts_per_m: 1000.0,
            length_range_m: (0.0, 50.0),
            tension_coeffs: [0.5, 0.01, 1e-6],
            tension_raw_range: (0.0, 10_000.0),
        };
        assert!((c.length_m(4384.0).unwrap() - 4.284).abs() < 1e-12);
        assert!(c.length_m(0.0).is_err());
        assert!((c.tension_n(1000.0).unwrap() - (0.5 + 10.0 + 1.0)).abs() < 1e-12);
        assert!(c.tension_n(-1.0).is_err());
    }
}
