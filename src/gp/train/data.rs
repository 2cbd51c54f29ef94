//! The training data: the residuals `gt − catenary` of every log row with ground truth
//! whose catenary estimate succeeded, with the GP inputs, flight by flight
//! ([`TrainData`]), and the column statistics the normalisation and the residual bound
//! use. "Catenary" is the pipeline's base estimate, the closed form or the fused one
//! (`[estimator] solver`); the data records which ([`TrainData::base_estimator`]).

use crate::estimator::azimuth::AzimuthBlend;
use crate::estimator::catenary::TetherMeasurement;
use crate::estimator::consistency::{base_estimate, new_weight};
use crate::estimator::fused::Solver;
use crate::estimator::motion::MotionTracker;
use crate::estimator::pipeline::Pipeline;
use crate::estimator::weight::TetherWeight;
use crate::flightlog::LogRow;
use crate::gp::model::{input_vector, INPUT_DIM as D, OUTPUT_DIM};

/// Training inputs and targets (raw units).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrainData {
    /// Inputs, all of `INPUT_NAMES` (the paper's seven and the rates; a paper model's
    /// training ignores the rates).
    pub x: Vec<[f64; D]>,
    /// Residuals `gt − catenary` (m).
    pub y: Vec<[f64; OUTPUT_DIM]>,
    /// Index of the first sample of each flight, ascending (the calibration holds out one
    /// flight at a time).
    pub flight_starts: Vec<usize>,
    /// Name of each flight (its log's file name), parallel to `flight_starts`.
    pub flight_names: Vec<String>,
    /// Sensor-noise covariance `J Σ Jᵀ` of each sample's catenary position (m², base
    /// frame; upper triangle `xx, xy, xz, yy, yz, zz`), for the covariance calibration.
    /// May be empty (then taken as zero).
    pub sensor_cov_m2: Vec<[f64; 6]>,
    /// The estimator whose residuals these are: that of the pipeline of the first pushed
    /// row (`None` before any). Training writes it into the model, which then corrects
    /// that estimate only.
    pub base_estimator: Option<Solver>,
    /// Whether rows were pushed through pipelines of different estimators (training
    /// refuses such data: one model learns one estimate's error).
    pub mixed_base_estimators: bool,
    /// Time constant the rates were made with (s): that of the pipeline of the first
    /// pushed row (`None` before any; training then records
    /// [`crate::estimator::motion::RATE_TIME_CONSTANT_S`]).
    pub rate_time_constant_s: Option<f64>,
    /// The current flight's motion history (`estimator::motion`): fed every row with a
    /// sample, with ground truth or not, as `consistency::Monitor` is in `evaluate`.
    pub motion: MotionTracker,
    /// The current flight's chord-azimuth filter (`estimator::azimuth`), as
    /// `consistency::Monitor` runs it in `evaluate` and the daemon.
    pub blend: AzimuthBlend,
    /// The current flight's learnt tether weight (`estimator::weight`), as
    /// `consistency::Monitor` learns it; set up at the flight's first row.
    pub weight: Option<TetherWeight>,
}

impl TrainData {
    /// Appends the residual samples of a log: every row with ground truth whose catenary
    /// estimate succeeded (the pipeline must have no corrector).
    pub fn extend_from_log(&mut self, name: &str, rows: &[LogRow], pipe: &Pipeline) {
        self.start_flight(name);
        for row in rows {
            self.push_row(row, pipe);
        }
    }

    /// Appends the residual sample of one row of the current flight, if it has ground
    /// truth and a catenary estimate (rows streamed from a log; see
    /// [`TrainData::extend_from_log`]).
    pub fn push_row(&mut self, row: &LogRow, pipe: &Pipeline) {
        let solver = pipe.params.fusion.solver;
        self.rate_time_constant_s
            .get_or_insert(pipe.rate_time_constant_s);
        match self.base_estimator {
            None => self.base_estimator = Some(solver),
            Some(b) if b != solver => self.mixed_base_estimators = true,
            Some(_) => {}
        }
        {
            let Some(s) = row.sample() else { return };
            // The estimate as evaluate and the daemon make it (levelled, chord azimuth,
            // rates): the residual learnt is that of the estimate corrected.
            let weight = self.weight.get_or_insert_with(|| new_weight(pipe));
            let e = base_estimate(pipe, &mut self.blend, &mut self.motion, weight, &s);
            let (Some(gt), Ok((s, e))) = (row.gt_m, e) else {
                return;
            };
            let m = TetherMeasurement {
                alpha_o_rad: s.alpha_o_rad,
                beta_o_rad: s.beta_o_rad,
                beta_d_rad: e.beta_d_rad,
                length_m: s.length_m,
            };
            let p = e.catenary_m;
            let x = input_vector(&p, &m, &self.motion.rates());
            let y = [gt[0] - p.x, gt[1] - p.y, gt[2] - p.z];
            let c = &e.sensor_cov_m2;
            let cov = [
                c[(0, 0)],
                c[(0, 1)],
                c[(0, 2)],
                c[(1, 1)],
                c[(1, 2)],
                c[(2, 2)],
            ];
            if x.iter().chain(&y).chain(&cov).all(|v| v.is_finite()) {
                self.x.push(x);
                self.y.push(y);
                self.sensor_cov_m2.push(cov);
            }
        }
    }

    /// Marks the start of a new flight: the samples pushed from now on belong to it.
    pub fn start_flight(&mut self, name: &str) {
        self.motion = MotionTracker::new();
        self.blend = AzimuthBlend::default();
        self.weight = None;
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

    /// The sensor-noise covariance of sample `i` (zero when not recorded).
    pub fn sensor_cov(&self, i: usize) -> nalgebra::Matrix3<f64> {
        match self.sensor_cov_m2.get(i) {
            Some(c) => nalgebra::Matrix3::new(c[0], c[1], c[2], c[1], c[3], c[4], c[2], c[4], c[5]),
            None => nalgebra::Matrix3::zeros(),
        }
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
pub(super) fn moments<const N: usize>(rows: &[[f64; N]], floor: f64) -> ([f64; N], [f64; N]) {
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

/// Largest |residual| along axis `j` (m), floored.
pub(super) fn max_abs_residual<'a>(
    y: impl Iterator<Item = &'a [f64; OUTPUT_DIM]>,
    j: usize,
) -> f64 {
    y.map(|r| r[j].abs()).fold(0.0f64, f64::max).max(1e-6)
}

#[cfg(test)]
mod tests {
    use super::*;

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
    }
}
