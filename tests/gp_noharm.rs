//! Issue 4 item 7, "no harm out of the training regime": a small GP trained in-process on
//! a few short simulated flights must leave the catenary's RMSE no worse on flights of
//! other centres, sizes, heights and shapes (random waypoints), and must be refused for a
//! flight at another gravity. The same flights with the no-harm mechanism switched off
//! (shrinkage 1, coverage gate opened, no gravity check) are printed for comparison
//! (`--nocapture`); the test also requires that this unprotected GP does make at least
//! one of them worse, so the held-out set keeps exercising the mechanism. That is for the
//! paper's seven inputs; a model of the default motion inputs trained on the same flights
//! must keep every held-out flight within the 1.02 × the catenary.

use tetherloc::cli::replay::estimate_rows;
use tetherloc::estimator::fused::Solver;
use tetherloc::estimator::pipeline::{Pipeline, PipelineParams};

/// The pipeline's defaults with the closed form: the GP is trained on and corrects the
/// closed form (`tetherloc train`, `gp::load`), whatever the default solver.
fn closed_form() -> PipelineParams {
    let mut p = PipelineParams::default();
    p.fusion.solver = Solver::ClosedForm;
    p
}
use tetherloc::eval::metrics::FlightEval;
use tetherloc::flightlog::LogRow;
use tetherloc::gp::model::InputKind;
use tetherloc::gp::train::{train, TrainData, TrainOptions};
use tetherloc::gp::{Gate, GpCorrector, GpError, GpModel};
use tetherloc::sim::{simulate, FlightSpec, Shape, SimConfig};

fn spec(shape: Shape, size_m: f64, height_m: f64, center_m: [f64; 2], seed: u64) -> FlightSpec {
    FlightSpec {
        shape,
        size_m,
        height_m,
        center_m,
        speed_mps: 0.3,
        laps: 0.8,
        seed,
        ..FlightSpec::default()
    }
}

/// Simulates flights on two threads (the machine has two cores).
fn fly(specs: &[(String, FlightSpec)]) -> Vec<(String, Vec<LogRow>)> {
    let cfg = SimConfig::default();
    std::thread::scope(|s| {
        let handles: Vec<_> = specs
            .chunks(specs.len().div_ceil(2))
            .map(|chunk| {
                let cfg = &cfg;
                s.spawn(move || {
                    chunk
                        .iter()
                        .map(|(name, sp)| (name.clone(), simulate(sp, cfg, &mut |_| {})))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("simulation thread"))
            .collect()
    })
}

/// Catenary and corrected RMSE, mean λ, of one flight.
fn rmse(pipe: &Pipeline, rows: &[LogRow]) -> (f64, f64, f64) {
    let mut fe = FlightEval::default();
    for (row, e) in rows.iter().zip(estimate_rows(pipe, rows)) {
        fe.record(row.t_s, row.gt_m, e.as_ref().map_err(|r| *r));
    }
    let cat = fe.catenary.stats().rmse_m;
    let gp = fe.corrected.as_ref().map_or(cat, |c| c.stats().rmse_m);
    (cat, gp, fe.lambda_mean().unwrap_or(0.0))
}

#[test]
fn gp_does_no_harm_out_of_the_training_regime() {
    // Training: the paper's shapes around the base, 1.2–2.0 m, 2.0–2.8 m high.
    let training = [
        ("circle", spec(Shape::Circle, 1.5, 2.2, [0.0, 0.0], 101)),
        ("triangle", spec(Shape::Triangle, 2.0, 2.6, [0.0, 0.0], 102)),
        ("eight", spec(Shape::Eight, 1.4, 2.0, [0.0, 0.0], 103)),
        ("sine", spec(Shape::Sine, 1.8, 2.8, [0.2, -0.1], 104)),
        ("circle2", spec(Shape::Circle, 1.2, 2.5, [-0.2, 0.2], 105)),
    ]
    .map(|(n, s)| (n.to_string(), s));
    // Held out: other centres, sizes, heights, a shape never trained on.
    let mut mars = spec(Shape::Circle, 1.5, 2.2, [0.0, 0.0], 207);
    mars.gravity_mps2 = 3.71;
    let held = [
        (
            "circle centre (3, 2)",
            spec(Shape::Circle, 1.0, 2.0, [3.0, 2.0], 201),
        ),
        (
            "triangle centre (-2, -2), 3.0 h",
            spec(Shape::Triangle, 1.5, 3.0, [-2.0, -2.0], 202),
        ),
        (
            "circle 2.0 m, 4.5 h",
            spec(Shape::Circle, 2.0, 4.5, [0.0, 0.0], 203),
        ),
        (
            "eight 3.0 m, 1.5 h",
            spec(Shape::Eight, 3.0, 1.5, [0.0, 0.0], 204),
        ),
        (
            "waypoints 2.0 m, 2.5 h",
            spec(Shape::Waypoints, 2.0, 2.5, [0.0, 0.0], 205),
        ),
        (
            "circle 0.6 m, 1.2 h",
            spec(Shape::Circle, 0.6, 1.2, [0.0, 0.0], 206),
        ),
        ("circle, gravity 3.71", mars),
    ]
    .map(|(n, s)| (n.to_string(), s));
    let mut all: Vec<(String, FlightSpec)> = training.to_vec();
    all.extend_from_slice(&held);
    let flown = fly(&all);
    let (train_rows, held_rows) = flown.split_at(training.len());

    let plain = Pipeline::new(closed_form());
    let mut data = TrainData::default();
    for (name, rows) in train_rows {
        data.extend_from_log(name, rows, &plain);
    }
    let opts = TrainOptions {
        inducing: 40,
        epochs: 80,
        batch: 2000,
        seed: 1,
        learning_rate: 0.05,
        inputs: InputKind::Paper,
        ..TrainOptions::default()
    };
    let file = train(&data, &opts, "", vec![], &|_| {}).expect("trains");
    let cal = file.calibration.clone().expect("calibrated");
    println!("calibrated shrinkage {:.3}", cal.shrinkage);
    for f in &cal.flights {
        println!(
            "  held-out training flight {:<10} catenary {:.4} m, GP {:.4} m, best shrinkage {:?}",
            f.source, f.catenary_rmse_m, f.gp_rmse_m, f.best_shrinkage
        );
        assert!(f.gp_rmse_m <= f.catenary_rmse_m, "{f:?}");
    }
    let model = GpModel::from_file(file, "test model").expect("loads");
    let gate = Gate::default();
    let mut on = Pipeline::new(closed_form());
    on.corrector = Some(Box::new(GpCorrector::new(model.clone(), gate)));
    // The mechanism switched off: no shrinkage, coverage gate open (ramp 1000 wide).
    let mut off = Pipeline::new(closed_form());
    off.corrector = Some(Box::new(GpCorrector {
        model: model.clone(),
        gate: Gate {
            shrinkage: 1.0,
            coverage_margin: 1e3,
            ..gate
        },
        calibrated: false,
    }));

    // Only the shrinkage off (coverage gate as configured), to tell the two apart.
    let mut no_shrink = Pipeline::new(closed_form());
    no_shrink.corrector = Some(Box::new(GpCorrector {
        model: model.clone(),
        gate: Gate {
            shrinkage: 1.0,
            ..gate
        },
        calibrated: false,
    }));

    let mut worse = Vec::new();
    let mut worse_off = 0;
    println!(
        "{:<34} {:>9} {:>9} {:>7} {:>7} | {:>9} {:>7} | {:>9} {:>7}",
        "held-out flight",
        "cat_m",
        "gp_m",
        "change",
        "lambda",
        "κ=1: gp_m",
        "change",
        "off: gp_m",
        "change"
    );
    for ((name, sp), (_, rows)) in held.iter().zip(held_rows) {
        let (pipe_on, gravity_refused) = match model.check_gravity(sp.gravity_mps2, name) {
            Ok(()) => (&on, false),
            Err(GpError::Gravity { .. }) => (&plain, true),
            Err(e) => panic!("unexpected {e}"),
        };
        // A model trained on Earth is refused exactly for the flight at Mars gravity.
        assert_eq!(gravity_refused, sp.gravity_mps2 != 9.81, "{name}");
        let (cat, gp, lambda) = rmse(pipe_on, rows);
        let (_, gp_k1, _) = rmse(&no_shrink, rows);
        let (_, gp_off, _) = rmse(&off, rows);
        let pct = |x: f64| 100.0 * (x / cat - 1.0);
        println!(
            "{name:<34} {cat:>9.4} {gp:>9.4} {:>+6.1}% {lambda:>7.3} | {gp_k1:>9.4} {:>+6.1}% | {gp_off:>9.4} {:>+6.1}%{}",
            pct(gp),
            pct(gp_k1),
            pct(gp_off),
            if gravity_refused {
                "  (GP refused: gravity)"
            } else {
                ""
            }
        );
        if gp > cat {
            worse.push(format!("{name}: {cat:.4} → {gp:.4} m"));
        }
        if gp_off > cat {
            worse_off += 1;
        }
    }
    println!("flights worse with the mechanism off: {worse_off}");
    assert!(worse.is_empty(), "GP made flights worse: {worse:?}");
    assert!(
        worse_off >= 1,
        "without shrinkage, coverage gate and gravity check no held-out flight got worse: \
         the held-out flights no longer test the mechanism"
    );

    // The default inputs, the seven and the rates, on the same flights.
    let motion = TrainOptions {
        inputs: InputKind::Motion,
        ..opts
    };
    let file = train(&data, &motion, "", vec![], &|_| {}).expect("trains");
    for f in &file.calibration.as_ref().expect("calibrated").flights {
        assert!(f.gp_rmse_m <= f.catenary_rmse_m, "motion inputs: {f:?}");
    }
    let model = GpModel::from_file(file, "motion model").expect("loads");
    let mut on = Pipeline::new(closed_form());
    on.corrector = Some(Box::new(GpCorrector::new(model, gate)));
    let mut beyond = Vec::new();
    for ((name, sp), (_, rows)) in held.iter().zip(held_rows) {
        if sp.gravity_mps2 != 9.81 {
            continue;
        }
        let (cat, gp, lambda) = rmse(&on, rows);
        println!(
            "motion inputs: {name:<34} {cat:>9.4} {gp:>9.4} {:>+6.1}% {lambda:>7.3}",
            100.0 * (gp / cat - 1.0)
        );
        if gp > 1.02 * cat {
            beyond.push(format!("{name}: {cat:.4} → {gp:.4} m"));
        }
    }
    assert!(
        beyond.is_empty(),
        "motion inputs beyond 1.02 × catenary: {beyond:?}"
    );
}
