//! Cross-check against an independent implementation (issue 4, item 5): GPy's sparse GP
//! (`tests/fixtures/gp/make_fixture.py`) trained on a small synthetic residual set. Our
//! predictor, fed GPy's trained parameters, must reproduce GPy's predictive mean and
//! latent variance to 1e-6 relative; our trainer, on the same data, must reach a bound and
//! a held-out RMSE comparable to GPy's.

use tetherloc::gp::train::{train, TrainData, TrainOptions};
use tetherloc::gp::{GpModel, ModelFile, INPUT_DIM};

/// A paper input (the fixture's seven) in tetherloc's input vector: the rates, which a
/// paper model ignores, set to values that would matter if it did not.
fn full(x: &[f64; 7]) -> [f64; INPUT_DIM] {
    std::array::from_fn(|d| if d < 7 { x[d] } else { 0.3 * d as f64 })
}

#[derive(serde::Deserialize)]
struct Fixture {
    model: ModelFile,
    test_x: Vec<[f64; 7]>,
    test_y: Vec<[f64; 3]>,
    gpy_mean_m: Vec<[f64; 3]>,
    gpy_var_m2: Vec<[f64; 3]>,
    train_x: Vec<[f64; 7]>,
    train_y: Vec<[f64; 3]>,
    gpy_elbo_per_output: Vec<f64>,
    gpy_test_rmse_m: f64,
}

fn fixture() -> Fixture {
    let text = include_str!("fixtures/gp/gpy_fixture.json");
    serde_json::from_str(text).expect("fixture parses")
}

#[test]
fn predictions_match_gpy_to_1e6_relative() {
    let f = fixture();
    let model = GpModel::from_file(f.model, "gpy_fixture.json").expect("GPy model loads");
    let (mut worst_mean, mut worst_var) = (0.0f64, 0.0f64);
    for ((x, want_m), want_v) in f.test_x.iter().zip(&f.gpy_mean_m).zip(&f.gpy_var_m2) {
        let x = &full(x);
        for p in [model.predict(x), model.predict_naive(x)] {
            for j in 0..3 {
                worst_mean = worst_mean.max((p.mean_m[j] - want_m[j]).abs() / want_m[j].abs());
                worst_var = worst_var.max((p.var_m2[j] - want_v[j]).abs() / want_v[j].abs());
            }
        }
    }
    println!("worst relative difference to GPy: mean {worst_mean:.2e}, variance {worst_var:.2e}");
    assert!(
        worst_mean <= 1e-6,
        "mean differs from GPy by {worst_mean:e} relative"
    );
    assert!(
        worst_var <= 1e-6,
        "variance differs from GPy by {worst_var:e} relative"
    );
}

#[test]
fn our_training_is_comparable_to_gpy() {
    let f = fixture();
    // Two halves stand in for flights (the trainer's calibration holds out one at a time;
    // it does not change the fitted model compared here).
    let half = f.train_x.len() / 2;
    let data = TrainData {
        x: f.train_x.iter().map(full).collect(),
        y: f.train_y.clone(),
        flight_starts: vec![0, half],
        flight_names: vec!["first half".into(), "second half".into()],
        sensor_cov_m2: Vec::new(),
        ..TrainData::default()
    };
    let opts = TrainOptions {
        inducing: 20,
        epochs: 1500,
        batch: data.x.len(),
        seed: 1,
        learning_rate: 0.05,
        // GPy's model is of the paper's seven inputs.
        inputs: tetherloc::gp::model::InputKind::Paper,
        ..TrainOptions::default()
    };
    let file = train(&data, &opts, "", vec![], &|_| {}).expect("trains");
    let ours_elbo = file.training.final_elbo;
    let model = GpModel::from_file(file, "ours").unwrap();
    let se: f64 = f
        .test_x
        .iter()
        .zip(&f.test_y)
        .map(|(x, y)| {
            let p = model.predict(&full(x));
            (0..3).map(|j| (p.mean_m[j] - y[j]).powi(2)).sum::<f64>()
        })
        .sum();
    let ours_rmse = (se / f.test_x.len() as f64).sqrt();
    let gpy_elbo: f64 = f.gpy_elbo_per_output.iter().sum();
    println!(
        "bound (sum of 3 outputs, normalised units): ours {ours_elbo:.2}, GPy {gpy_elbo:.2}; \
         held-out 3-D RMSE: ours {ours_rmse:.5} m, GPy {:.5} m",
        f.gpy_test_rmse_m
    );
    // GPy's jitter is 1e-8, ours 1e-6, and Adam runs a fixed number of steps where GPy's
    // L-BFGS-B converges: allow a few nats per output.
    assert!(
        ours_elbo >= gpy_elbo - 0.05 * gpy_elbo.abs() - 15.0,
        "bound {ours_elbo} vs GPy {gpy_elbo}"
    );
    assert!(
        ours_rmse <= 1.3 * f.gpy_test_rmse_m,
        "RMSE {ours_rmse} vs GPy {}",
        f.gpy_test_rmse_m
    );
}
