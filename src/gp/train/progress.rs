//! What training reports while it runs ([`Event`]) and what each phase is expected to
//! cost ([`plan`]), so a front end can show the phase, a percentage and an ETA. Pure: the
//! trainer emits events, the caller owns the clock.

use crate::gp::train::options::TrainOptions;

/// The phases of [`train`](super::train), in the order they run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Phase {
    /// k-means++ and Lloyd: the inducing points and the coverage map.
    KMeans,
    /// Adam on the collapsed bound, the three outputs on their own threads.
    Hyper,
    /// The optimal `q(u)` on all samples and without each flight (one pass over the data).
    Posterior,
    /// The leave-one-flight-out calibration: each flight predicted by the model without it.
    HeldOut,
    /// The shrinkage per region, the covariance calibration and the model error.
    Covariance,
}

impl Phase {
    /// All phases, in order.
    pub const ALL: [Phase; 5] = [
        Phase::KMeans,
        Phase::Hyper,
        Phase::Posterior,
        Phase::HeldOut,
        Phase::Covariance,
    ];

    /// Short name for progress lines and timings.
    pub fn name(self) -> &'static str {
        match self {
            Phase::KMeans => "k-means",
            Phase::Hyper => "hyper-parameters (Adam)",
            Phase::Posterior => "q(u)",
            Phase::HeldOut => "held-out flights",
            Phase::Covariance => "calibration",
        }
    }

    /// Position in [`Phase::ALL`].
    pub fn index(self) -> usize {
        Phase::ALL.iter().position(|p| *p == self).unwrap_or(0)
    }
}

/// A progress report of the trainer (called from its worker threads).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// A phase begins (the previous one has ended).
    Begin(Phase),
    /// One Adam step of `output` ended, at this bound per sample (normalised units).
    Adam {
        /// Output axis (0, 1, 2).
        output: usize,
        /// The bound divided by the subsample size.
        elbo_per_sample: f64,
    },
    /// One unit of a phase other than [`Phase::Hyper`] ended (an output's `q(u)`, a
    /// held-out flight).
    Unit(Phase),
    /// Training is complete.
    Done,
}

/// What a phase is expected to cost: `units` reports of `unit_cost` each (in multiply-adds,
/// weighted by how fast the code doing them runs, so only the ratios matter).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhasePlan {
    /// Which phase.
    pub phase: Phase,
    /// How many [`Event::Adam`] / [`Event::Unit`] reports it makes (0: only its begin).
    pub units: usize,
    /// Relative cost of one unit.
    pub unit_cost: f64,
}

/// Expected costs of the phases for `samples` training samples in `flights` flights: the
/// operation counts of each phase, with the scalar loops (k-means, prediction) weighted 4×
/// the `gemm` products. An estimate for the ETA; the measured split is in
/// `docs/results/gp-training.md`.
pub fn plan(samples: usize, flights: usize, opts: &TrainOptions) -> Vec<PhasePlan> {
    let n = samples as f64;
    let f = flights.max(1) as f64;
    let m = opts.inducing as f64;
    let b = opts.batch.min(samples) as f64;
    let d = crate::gp::model::INPUT_DIM as f64;
    const SCALAR: f64 = 4.0;
    // k-means of m and 2m centres, 21 passes over the subsample each; 2m centres also
    // assigned all samples.
    let kmeans = |centres: f64, points: f64| SCALAR * centres * d * (21.0 * b + points);
    let step = 3.2 * m * m * b + 14.0 * m * m * m + 40.0 * m * b;
    let posterior = 1.2 * m * m * n + 30.0 * m * n + (f + 1.0) * 2.0 * m * m * m;
    let per_flight = kmeans(2.0 * m, n)
        + 3.0 * 10.0 * m * m * m
        + SCALAR * 3.0 * (n / f) * (0.5 * m * m + 10.0 * m);
    vec![
        PhasePlan {
            phase: Phase::KMeans,
            units: 0,
            unit_cost: kmeans(m, 0.0) + kmeans(2.0 * m, n),
        },
        PhasePlan {
            phase: Phase::Hyper,
            units: 3 * opts.epochs,
            unit_cost: step,
        },
        PhasePlan {
            phase: Phase::Posterior,
            units: 3,
            unit_cost: posterior,
        },
        PhasePlan {
            phase: Phase::HeldOut,
            units: flights,
            unit_cost: per_flight,
        },
        PhasePlan {
            phase: Phase::Covariance,
            units: 0,
            unit_cost: SCALAR * 200.0 * n,
        },
    ]
}

/// The cost of a phase in a plan ([`PhasePlan::units`] × cost, a phase without units
/// counting its cost once).
pub fn phase_cost(p: &PhasePlan) -> f64 {
    p.units.max(1) as f64 * p.unit_cost
}

/// The fraction of the planned work done when `phase` has finished `units` of its units
/// (the phases before it complete), in `[0, 1]`.
pub fn fraction_done(plan: &[PhasePlan], phase: Phase, units: usize) -> f64 {
    let total: f64 = plan.iter().map(phase_cost).sum();
    if total <= 0.0 {
        return 0.0;
    }
    let mut done = 0.0;
    for p in plan {
        if p.phase == phase {
            if p.units > 0 {
                done += units.min(p.units) as f64 * p.unit_cost;
            }
            break;
        }
        done += phase_cost(p);
    }
    (done / total).clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plan_is_dominated_by_adam_and_the_fraction_grows_to_one() {
        let opts = TrainOptions::default();
        let plan = plan(180_000, 32, &opts);
        let total: f64 = plan.iter().map(phase_cost).sum();
        let adam = phase_cost(&plan[1]) / total;
        assert!((0.5..0.95).contains(&adam), "Adam's share {adam}");
        assert_eq!(fraction_done(&plan, Phase::KMeans, 0), 0.0);
        let mut last = 0.0;
        for (phase, units) in [
            (Phase::Hyper, 0),
            (Phase::Hyper, 450),
            (Phase::Hyper, 900),
            (Phase::Posterior, 3),
            (Phase::HeldOut, 16),
            (Phase::Covariance, 0),
        ] {
            let f = fraction_done(&plan, phase, units);
            assert!(f > last, "{phase:?} {units}: {f} after {last}");
            last = f;
        }
        assert!(last < 1.0);
        // Units past the plan count as the whole phase.
        assert_eq!(
            fraction_done(&plan, Phase::Hyper, 10_000),
            fraction_done(&plan, Phase::Posterior, 0)
        );
    }
}
