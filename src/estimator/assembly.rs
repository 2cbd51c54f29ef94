//! Sample assembly and health bookkeeping, pure: readings from the sources (each stamped
//! by its source on the daemon's clock) are combined into pipeline [`Sample`]s, checking
//! the age of every part; [`Counters`] counts every reason a reading or sample produced no
//! estimate, and [`RateLimiter`] keeps the log readable when a reason repeats.
//!
//! The TMS reading (length, tension, maybe base angles) triggers a sample: it is combined
//! with the newest base angles, drone gimbal reading and PX4 attitude when each is younger
//! than its configured maximum age; otherwise the sample is refused as `stale_<part>`.
//! The simulator and log replay deliver complete samples.

use crate::estimator::frames::Gimbal;
use crate::estimator::pipeline::{DroneSide, Sample};
use std::collections::BTreeMap;

/// One reading from a source.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reading {
    /// Tether state from the TMS; triggers a sample.
    Tether {
        /// Arrival time (s, daemon clock).
        t_s: f64,
        /// Free length (m).
        length_m: f64,
        /// Tension (N).
        tension_n: Option<f64>,
        /// Base angles `(alpha_o, beta_o)` (rad) when the TMS carries them.
        base_rad: Option<(f64, f64)>,
    },
    /// Base angles from another source (rad).
    Base {
        /// Arrival time (s).
        t_s: f64,
        /// Base azimuth (rad).
        alpha_o_rad: f64,
        /// Base elevation (rad).
        beta_o_rad: f64,
    },
    /// Drone tether gimbal from the ADC.
    Gimbal {
        /// Arrival time (s).
        t_s: f64,
        /// Gimbal angles (rad).
        gimbal: Gimbal,
    },
    /// Drone attitude, body FLU → base frame, `(w, x, y, z)`.
    Attitude {
        /// Arrival time (s).
        t_s: f64,
        /// Quaternion.
        q_wxyz: [f64; 4],
    },
    /// A complete sample (simulator, replay), with the truth when known.
    Full {
        /// The sample (t_s on the daemon clock).
        sample: Sample,
        /// Ground truth in the base frame (m).
        truth_base_m: Option<[f64; 3]>,
    },
}

/// Maximum ages of the non-triggering parts (s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MaxAges {
    /// Base angles.
    pub base_s: f64,
    /// Drone gimbal.
    pub gimbal_s: f64,
    /// Attitude.
    pub attitude_s: f64,
}

/// Combines readings into samples.
#[derive(Debug, Clone)]
pub struct Assembler {
    /// Age limits.
    max_age: MaxAges,
    /// Newest base angles `(t_s, alpha_o, beta_o)`.
    base: Option<(f64, f64, f64)>,
    /// Newest gimbal reading.
    gimbal: Option<(f64, Gimbal)>,
    /// Newest attitude.
    attitude: Option<(f64, [f64; 4])>,
}

/// What a reading turned into.
pub type Assembled = Option<Result<(Sample, Option<[f64; 3]>), &'static str>>;

impl Assembler {
    /// An empty assembler.
    pub fn new(max_age: MaxAges) -> Self {
        Self {
            max_age,
            base: None,
            gimbal: None,
            attitude: None,
        }
    }

    fn fresh<T: Copy>(part: Option<(f64, T)>, now: f64, max: f64) -> Option<T> {
        // A part stamped after the trigger (reordered channels) is as good as fresh.
        part.filter(|(t, _)| now - t <= max).map(|(_, v)| v)
    }

    /// Feeds one reading: `None` when it only updates state, else a sample or the reason
    /// none could be made.
    pub fn push(&mut self, r: Reading) -> Assembled {
        match r {
            Reading::Base {
                t_s,
                alpha_o_rad,
                beta_o_rad,
            } => {
                self.base = Some((t_s, alpha_o_rad, beta_o_rad));
                None
            }
            Reading::Gimbal { t_s, gimbal } => {
                self.gimbal = Some((t_s, gimbal));
                None
            }
            Reading::Attitude { t_s, q_wxyz } => {
                self.attitude = Some((t_s, q_wxyz));
                None
            }
            Reading::Full {
                sample,
                truth_base_m,
            } => Some(Ok((sample, truth_base_m))),
            Reading::Tether {
                t_s,
                length_m,
                tension_n,
                base_rad,
            } => Some(
                self.assemble(t_s, length_m, tension_n, base_rad)
                    .map(|s| (s, None)),
            ),
        }
    }

    fn assemble(
        &self,
        t_s: f64,
        length_m: f64,
        tension_n: Option<f64>,
        base_rad: Option<(f64, f64)>,
    ) -> Result<Sample, &'static str> {
        let (alpha_o_rad, beta_o_rad) = match base_rad {
            Some(b) => b,
            None => Self::fresh(
                self.base.map(|(t, a, b)| (t, (a, b))),
                t_s,
                self.max_age.base_s,
            )
            .ok_or("stale_base")?,
        };
        let gimbal = Self::fresh(self.gimbal, t_s, self.max_age.gimbal_s).ok_or("stale_gimbal")?;
        let q_wxyz =
            Self::fresh(self.attitude, t_s, self.max_age.attitude_s).ok_or("stale_attitude")?;
        Ok(Sample {
            t_s,
            alpha_o_rad,
            beta_o_rad,
            drone: DroneSide::Gimbal { gimbal, q_wxyz },
            length_m,
            tension_n,
        })
    }
}

/// Counts by reason (`stale_gimbal`, `slack`, `tms_bad_checksum`, `sent`, …).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Counters {
    /// Count per reason.
    pub by_reason: BTreeMap<&'static str, u64>,
}

impl Counters {
    /// Adds one to `reason`.
    pub fn bump(&mut self, reason: &'static str) -> u64 {
        let c = self.by_reason.entry(reason).or_insert(0);
        *c += 1;
        *c
    }
    /// The count of `reason`.
    pub fn get(&self, reason: &str) -> u64 {
        self.by_reason.get(reason).copied().unwrap_or(0)
    }
    /// Adds another set of counts.
    pub fn merge(&mut self, other: &Counters) {
        for (k, v) in &other.by_reason {
            *self.by_reason.entry(k).or_insert(0) += v;
        }
    }
    /// `reason=count` pairs, space-separated.
    pub fn summary(&self) -> String {
        let v: Vec<String> = self
            .by_reason
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        v.join(" ")
    }
}

/// At most one log line per reason per interval; reports how many were suppressed.
#[derive(Debug, Clone)]
pub struct RateLimiter {
    /// Minimum interval (s).
    interval_s: f64,
    /// Per reason: last logged time and occurrences since.
    last: BTreeMap<&'static str, (f64, u64)>,
}

impl RateLimiter {
    /// A limiter with the given interval (s).
    pub fn new(interval_s: f64) -> Self {
        Self {
            interval_s,
            last: BTreeMap::new(),
        }
    }
    /// `Some(suppressed_since_last_line)` when a line for `reason` may be logged at `now_s`.
    pub fn check(&mut self, reason: &'static str, now_s: f64) -> Option<u64> {
        match self.last.get_mut(reason) {
            Some((t, n)) if now_s - *t < self.interval_s => {
                *n += 1;
                None
            }
            Some((t, n)) => {
                let suppressed = *n;
                *t = now_s;
                *n = 0;
                Some(suppressed)
            }
            None => {
                self.last.insert(reason, (now_s, 0));
                Some(0)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const AGES: MaxAges = MaxAges {
        base_s: 0.1,
        gimbal_s: 0.1,
        attitude_s: 0.1,
    };

    fn tether(t_s: f64, base: Option<(f64, f64)>) -> Reading {
        Reading::Tether {
            t_s,
            length_m: 4.0,
            tension_n: Some(3.0),
            base_rad: base,
        }
    }

    #[test]
    fn combines_fresh_parts_and_names_the_stale_one() {
        let mut a = Assembler::new(AGES);
        assert_eq!(
            a.push(tether(0.0, Some((1.0, 0.8)))),
            Some(Err("stale_gimbal"))
        );
        let g = Gimbal {
            a_rad: 0.1,
            b_rad: 0.2,
        };
        assert_eq!(
            a.push(Reading::Gimbal {
                t_s: 0.0,
                gimbal: g
            }),
            None
        );
        assert_eq!(
            a.push(tether(0.05, Some((1.0, 0.8)))),
            Some(Err("stale_attitude"))
        );
        a.push(Reading::Attitude {
            t_s: 0.02,
            q_wxyz: [1.0, 0.0, 0.0, 0.0],
        });
        let Some(Ok((s, None))) = a.push(tether(0.1, Some((1.0, 0.8)))) else {
            panic!()
        };
        assert_eq!(
            s.drone,
            DroneSide::Gimbal {
                gimbal: g,
                q_wxyz: [1.0, 0.0, 0.0, 0.0]
            }
        );
        assert_eq!((s.t_s, s.alpha_o_rad, s.length_m), (0.1, 1.0, 4.0));
        // The gimbal is now 0.15 s old.
        assert_eq!(
            a.push(tether(0.15, Some((1.0, 0.8)))),
            Some(Err("stale_gimbal"))
        );
        assert_eq!(a.push(tether(0.05, None)), Some(Err("stale_base")));
        a.push(Reading::Base {
            t_s: 0.04,
            alpha_o_rad: 2.0,
            beta_o_rad: 0.5,
        });
        let Some(Ok((s, _))) = a.push(tether(0.05, None)) else {
            panic!()
        };
        assert_eq!((s.alpha_o_rad, s.beta_o_rad), (2.0, 0.5));
    }

    #[test]
    fn rate_limiter_reports_suppressed() {
        let mut r = RateLimiter::new(5.0);
        assert_eq!(r.check("slack", 0.0), Some(0));
        assert_eq!(r.check("slack", 1.0), None);
        assert_eq!(r.check("slack", 2.0), None);
        assert_eq!(r.check("stale_base", 2.0), Some(0));
        assert_eq!(r.check("slack", 5.0), Some(2));
    }
}
