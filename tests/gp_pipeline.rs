//! The GP inside the pipeline: a loaded model corrects the estimate by `λ·μ` and replaces
//! the model-error term by its own covariance; a missing or refused model falls back to
//! catenary-only (or fails) as configured; a model of another version is refused by name.

use std::path::{Path, PathBuf};
use tetherloc::config::Config;
use tetherloc::estimator::pipeline::{DroneSide, Pipeline, PipelineParams, Sample};
use tetherloc::gp::load::pipeline_with_model;
use tetherloc::gp::{self, GpCorrector, KernelKind};

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tetherloc-gp-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// The message of a configuration that must be refused.
fn config_error(text: &str) -> String {
    Config::parse(text, Path::new("cfg.toml"))
        .unwrap_err()
        .to_string()
}

/// The message of a pipeline set-up that must fail.
fn pipeline_error(cfg: &Config, model: Option<&Path>, gravity_mps2: Option<f64>) -> String {
    pipeline_with_model(cfg, model, gravity_mps2)
        .err()
        .expect("refused")
        .to_string()
}

fn sample() -> Sample {
    Sample {
        t_s: 0.0,
        alpha_o_rad: 1.774,
        beta_o_rad: 0.841,
        drone: DroneSide::Elevation { beta_d_rad: 1.117 },
        length_m: 4.284,
        tension_n: Some(3.0),
        base_attitude: None,
    }
}

#[test]
fn corrector_moves_the_estimate_and_owns_the_covariance() {
    let mut file = gp::synthetic_model(30, 4, KernelKind::Se);
    // Centre the model on the sample so it is inside coverage.
    file.input_mean = vec![-0.46693, 2.26614, 3.58959, 1.774, 0.841, 1.117, 4.284];
    file.coverage = None;
    let model = gp::GpModel::from_file(file, "synthetic").unwrap();
    let gate = gp::Gate {
        s_min_m: 1.0,
        s_max_m: 2.0,
        coverage_margin: 0.5,
        shrinkage: 1.0,
    }; // σ always below s_min: λ = 1
    let mut pipe = Pipeline::new(PipelineParams::default());
    let plain = pipe.estimate(&sample()).unwrap();
    pipe.corrector = Some(Box::new(GpCorrector {
        model: model.clone(),
        gate,
        calibrated: false,
    }));
    let e = pipe.estimate(&sample()).unwrap();
    assert_eq!(e.lambda, Some(1.0));
    let x = [
        plain.position_m.x,
        plain.position_m.y,
        plain.position_m.z,
        1.774,
        0.841,
        1.117,
        4.284,
        0.0, // one sample, no history: the rates are 0
        0.0,
        0.0,
        0.0,
    ];
    let p = model.predict(&x);
    let mu = p
        .mean_m
        .zip_map(&model.max_abs_residual_m(), |m, b| m.clamp(-b, b));
    assert!((e.position_m - (plain.position_m + mu)).norm() < 1e-12);
    // λ = 1: sensor covariance + diag(v + noise beyond sensor noise).
    for j in 0..3 {
        let s = e.sensor_cov_m2[(j, j)];
        let want = s + p.var_m2[j] + (model.noise_var_m2()[j] - s).max(0.0);
        assert!((e.covariance_m2[(j, j)] - want).abs() < 1e-15);
    }
}

#[test]
fn missing_or_refused_model_falls_back_or_fails_as_configured() {
    let missing = Path::new("/nonexistent/model.json");
    let cfg = Config::parse(
        &format!("[gp]\nmodel = \"{}\"\n", missing.display()),
        Path::new("cfg.toml"),
    )
    .unwrap();
    assert!(pipeline_with_model(&cfg, None, None)
        .unwrap()
        .corrector
        .is_none());
    let cfg = Config::parse(
        &format!(
            "[gp]\nmodel = \"{}\"\nfallback = \"fail\"\n",
            missing.display()
        ),
        Path::new("cfg.toml"),
    )
    .unwrap();
    let e = pipeline_error(&cfg, None, None);
    assert!(e.contains("/nonexistent/model.json"), "{e}");

    // A model of another version is refused with a clear message.
    let mut v = serde_json::to_value(gp::synthetic_model(3, 1, KernelKind::Se)).unwrap();
    v["version"] = 8.into();
    let path = tmp("v8.json");
    std::fs::write(&path, v.to_string()).unwrap();
    let e = gp::load_model(&path, 1 << 20).unwrap_err().to_string();
    assert!(e.contains("version 8 is not supported"), "{e}");
    let e = pipeline_error(&Config::default(), Some(&path), None);
    assert!(e.contains("version 8"), "{e}");
    let e = config_error("[gp]\ns_min_m = 0.1\ns_max_m = 0.05\n");
    assert!(e.contains("gp.s_max_m"), "{e}");
    let e = config_error("[gp]\nmodle = \"x\"\n");
    assert!(e.contains("modle"), "{e}");
}

#[test]
fn model_of_another_base_estimator_is_refused_with_a_typed_error() {
    use tetherloc::estimator::fused::Solver;
    use tetherloc::gp::load::{pipeline_and_use, GpLoadError, GpUse};
    // A model of the closed form's residuals: as written before version 4 (no
    // `base_estimator`), and one that records it.
    let mut f = gp::synthetic_model(3, 1, KernelKind::Se);
    f.base_estimator = None;
    let old = tmp("old-closed-form.json");
    std::fs::write(&old, serde_json::to_string(&f).unwrap()).unwrap();
    f.base_estimator = Some(Solver::ClosedForm);
    let cf = tmp("closed-form.json");
    std::fs::write(&cf, serde_json::to_string(&f).unwrap()).unwrap();
    let cfg = |text: &str| Config::parse(text, Path::new("cfg.toml")).unwrap();
    let closed = "[estimator]\nsolver = \"closed_form\"\n";
    for path in [&old, &cf] {
        // Its own estimator: used, and the pipeline keeps the configured estimator.
        let (pipe, used) = pipeline_and_use(&cfg(closed), Some(path), None).unwrap();
        assert_eq!(used, GpUse::On);
        assert_eq!(pipe.params.fusion.solver, Solver::ClosedForm);
        // The fused estimator (the default) named on the command line: a typed error.
        match pipeline_and_use(&Config::default(), Some(path), None) {
            Err(GpLoadError::Model(gp::GpError::BaseEstimator { model, run, .. })) => {
                assert_eq!((model, run), (Solver::ClosedForm, Solver::Fused));
            }
            Err(e) => panic!("{e}"),
            Ok((_, used)) => panic!("not refused: {used:?}"),
        }
        // Named in [gp] model: as `fallback` says.
        let named = format!("[gp]\nmodel = {:?}\n", path.display().to_string());
        let (pipe, used) = pipeline_and_use(&cfg(&named), None, None).unwrap();
        assert_eq!(used, GpUse::Refused);
        assert!(pipe.corrector.is_none());
        assert_eq!(pipe.params.fusion.solver, Solver::Fused);
        let e = pipeline_error(&cfg(&format!("{named}fallback = \"fail\"\n")), None, None);
        assert!(
            e.contains("model trained on the residuals of the closed_form estimate, this run's estimator is fused"),
            "{e}"
        );
    }
    // A fused model on the fused estimator: used, estimator unchanged.
    f.base_estimator = Some(Solver::Fused);
    let fused = tmp("fused.json");
    std::fs::write(&fused, serde_json::to_string(&f).unwrap()).unwrap();
    let (pipe, used) = pipeline_and_use(&Config::default(), Some(&fused), None).unwrap();
    assert_eq!(
        (used, pipe.params.fusion.solver),
        (GpUse::On, Solver::Fused)
    );
    assert!(matches!(
        pipeline_and_use(&cfg(closed), Some(&fused), None),
        Err(GpLoadError::Model(gp::GpError::BaseEstimator {
            model: Solver::Fused,
            run: Solver::ClosedForm,
            ..
        }))
    ));
}

#[test]
fn model_of_another_gravity_is_refused_with_the_configured_fallback() {
    let path = tmp("earth.json");
    std::fs::write(
        &path,
        serde_json::to_string(&gp::synthetic_model(3, 1, KernelKind::Se)).unwrap(),
    )
    .unwrap();
    let cfg = |extra: &str| {
        Config::parse(
            &format!("[gp]\nmodel = \"{}\"\n{extra}", path.display()),
            Path::new("cfg.toml"),
        )
        .unwrap()
    };
    // The daemon-facing loader refuses by gravity too.
    assert!(GpCorrector::load(&path, gp::Gate::default(), 9.81).is_ok());
    assert!(matches!(
        GpCorrector::load(&path, gp::Gate::default(), 3.71),
        Err(gp::GpError::Gravity { .. })
    ));
    // Same gravity (config default 9.81): the GP is used.
    assert!(pipeline_with_model(&cfg(""), None, None)
        .unwrap()
        .corrector
        .is_some());
    // Mars from the config or from --gravity: catenary-only.
    assert!(
        pipeline_with_model(&cfg("gravity_mps2 = 3.71\n"), None, None)
            .unwrap()
            .corrector
            .is_none()
    );
    assert!(
        pipeline_with_model(&Config::default(), Some(&path), Some(3.71))
            .unwrap()
            .corrector
            .is_none()
    );
    // fallback = "fail": the refusal is an error that says why.
    let e = pipeline_error(&cfg("fallback = \"fail\"\n"), None, Some(3.71));
    assert!(
        e.contains("trained at gravity 9.81") && e.contains("3.71"),
        "{e}"
    );
    let e = pipeline_error(&Config::default(), Some(&path), Some(0.0));
    assert!(e.contains("--gravity must be within"), "{e}");
    let e = config_error("[gp]\ngravity_mps2 = -3\n");
    assert!(e.contains("gp.gravity_mps2"), "{e}");
}

#[test]
fn a_model_file_over_the_size_cap_is_refused_before_it_is_parsed() {
    // A valid model, larger than a small cap: refused by size, naming the file and the cap.
    let f = gp::synthetic_model(20, 3, KernelKind::Matern52);
    let text = serde_json::to_string(&f).unwrap();
    assert!(text.len() > 4096);
    let path = tmp("big-model.json");
    std::fs::write(&path, &text).unwrap();
    let cfg = |max: usize, fallback: &str| {
        let text = format!(
            "[gp]\nmodel = {:?}\nmax_model_bytes = {max}\nfallback = \"{fallback}\"\n",
            path.display().to_string()
        );
        Config::parse(&text, Path::new("cfg.toml")).unwrap()
    };
    let e = pipeline_error(&cfg(4096, "fail"), None, None);
    assert!(
        e.contains("big-model.json") && e.contains("max_model_bytes = 4096"),
        "{e}"
    );
    // Not parsed: garbage of the same size says the same, not "not a tetherloc GP model".
    let junk = tmp("big-junk.json");
    std::fs::write(&junk, "x".repeat(5000)).unwrap();
    let e = gp::load_model(&junk, 4096).unwrap_err().to_string();
    assert!(
        e.contains("max_model_bytes = 4096") && !e.contains("not a tetherloc"),
        "{e}"
    );
    // Under the cap it loads; the cap has bounds.
    assert!(pipeline_with_model(&cfg(text.len(), "fail"), None, None).is_ok());
    let e = config_error("[gp]\nmax_model_bytes = 10\n");
    assert!(e.contains("gp.max_model_bytes"), "{e}");
}
