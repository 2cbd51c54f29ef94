//! The motion-aware GP inputs (issue 12 item 5) end to end: `train` (its `TrainData`) and
//! `evaluate` / `replay` / the daemon (the consistency monitor in front of the pipeline)
//! hand the GP the same rates for the same log, gaps and rows without ground truth
//! included; and `[gp] inputs` refuses a model of the other kind by name.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use tetherloc::cli::replay::estimate_rows;
use tetherloc::config::Config;
use tetherloc::estimator::motion::MotionRates;
use tetherloc::estimator::pipeline::{Correction, CorrectionInput, Pipeline, ResidualCorrector};
use tetherloc::flightlog::LogRow;
use tetherloc::gp::load::pipeline_with_model;
use tetherloc::gp::model::{synthetic_model_with, InputKind};
use tetherloc::gp::train::TrainData;
use tetherloc::gp::KernelKind;
use tetherloc::sim::{simulate, FlightSpec, SimConfig};

/// What the corrector was given: `[beta_o, beta_d, L]`, the rates and `[x, y, z,
/// alpha_o]` (the position and the azimuth it was solved with).
type Seen = Vec<([f64; 3], MotionRates, [f64; 4])>;

/// Records what the pipeline gives a corrector, and declines.
struct Recorder(Arc<Mutex<Seen>>);

impl ResidualCorrector for Recorder {
    fn correct(&self, input: &CorrectionInput) -> Option<Correction> {
        let mut v = self.0.lock().unwrap();
        let m = &input.measurement;
        let p = input.position_m;
        v.push((
            [m.beta_o_rad, m.beta_d_rad, m.length_m],
            input.rates,
            [p.x, p.y, p.z, m.alpha_o_rad],
        ));
        None
    }
}

/// A simulated clockwise circle with a 1.5 s hole in it and every fifth row of one stretch
/// without ground truth.
fn rows() -> Vec<LogRow> {
    let spec = FlightSpec {
        laps: 0.5,
        seed: 7,
        clockwise: true,
        ..FlightSpec::default()
    };
    let mut rows = simulate(&spec, &SimConfig::default(), &mut |_| {});
    let t0 = rows[0].t_s;
    rows.retain(|r| !(10.0..11.5).contains(&(r.t_s - t0)));
    for (i, r) in rows.iter_mut().enumerate() {
        if (20.0..25.0).contains(&(r.t_s - t0)) && i % 5 == 0 {
            r.gt_m = None;
        }
    }
    rows
}

#[test]
fn train_and_evaluate_give_the_gp_the_same_rates() {
    let rows = rows();
    // The default pipeline, chord-azimuth blend included: training runs it as `evaluate`
    // does (`consistency::base_estimate`).
    let params = Config::default().pipeline;
    let seen = Arc::new(Mutex::new(Vec::new()));
    let mut pipe = Pipeline::new(params);
    pipe.corrector = Some(Box::new(Recorder(seen.clone())));
    let est = estimate_rows(&pipe, &rows);
    assert!(est.iter().filter(|e| e.is_ok()).count() > rows.len() / 2);
    let seen = seen.lock().unwrap().clone();

    let mut data = TrainData::default();
    data.extend_from_log("f", &rows, &Pipeline::new(params));
    assert!(data.x.len() > rows.len() / 2);
    assert!(
        data.x.len() < seen.len(),
        "rows without truth are not training samples"
    );
    // Every training sample's rates are the ones `evaluate` gave the GP at that row
    // (matched by the elevations and the length, which together are distinct row to row).
    let mut matched = 0;
    for x in &data.x {
        let r: Vec<(&MotionRates, &[f64; 4])> = seen
            .iter()
            .filter(|(k, _, _)| k[..] == x[4..7])
            .map(|(_, r, p)| (r, p))
            .collect();
        if r.len() != 1 {
            continue;
        }
        assert_eq!(x[7..11], r[0].0.as_array(), "at L = {}", x[6]);
        // The same position and azimuth (the blended one) as the corrector was given.
        assert_eq!(x[0..4], r[0].1[..], "at L = {}", x[6]);
        matched += 1;
    }
    assert!(
        matched > data.x.len() * 95 / 100,
        "{matched} of {}",
        data.x.len()
    );
    // A clockwise circle: the azimuth turns negative, and after the hole it starts again
    // from 0 (a new history).
    let t0 = rows[0].t_s;
    let after_hole = rows.iter().position(|r| r.t_s - t0 >= 11.5).unwrap();
    let rate_at = |i: usize| {
        let (bo, l) = (rows[i].beta_o_rad, rows[i].length_m);
        seen.iter()
            .find(|(k, _, _)| k[0] == bo && k[2] == l)
            .map(|(_, r, _)| *r)
            .unwrap()
    };
    assert_eq!(rate_at(after_hole), MotionRates::default());
    assert_ne!(rate_at(after_hole - 1), MotionRates::default());
    // (Mostly: the climb to the shape and its corners turn the other way at times.)
    let turning = |sign: f64| {
        seen.iter()
            .filter(|(_, r, _)| sign * r.alpha_o_rad_s > 0.03)
            .count()
    };
    let (cw, ccw) = (turning(-1.0), turning(1.0));
    assert!(
        cw > 500 && cw > 4 * ccw,
        "turning clockwise {cw}, counter-clockwise {ccw}"
    );
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tetherloc-motion-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn gp_inputs_setting_refuses_a_model_of_the_other_kind() {
    let path = tmp("motion.json");
    let f = synthetic_model_with(5, 2, KernelKind::Se, InputKind::Motion);
    std::fs::write(&path, serde_json::to_string(&f).unwrap()).unwrap();
    let cfg = |extra: &str| {
        Config::parse(
            &format!("[gp]\nmodel = {:?}\n{extra}", path.display().to_string()),
            Path::new("cfg.toml"),
        )
        .unwrap()
    };
    // Not set: any model loads; set to its kind: loads.
    for extra in ["", "inputs = \"motion\"\n"] {
        let p = pipeline_with_model(&cfg(extra), None, None).unwrap();
        assert!(p.corrector.is_some(), "{extra}");
    }
    // The other kind: catenary-only by the fallback, or an error naming both.
    let p = pipeline_with_model(&cfg("inputs = \"paper\"\n"), None, None).unwrap();
    assert!(p.corrector.is_none());
    let e = pipeline_with_model(
        &cfg("inputs = \"paper\"\nfallback = \"fail\"\n"),
        None,
        None,
    )
    .err()
    .expect("refused")
    .to_string();
    assert!(
        e.contains("motion.json") && e.contains("motion inputs") && e.contains("\"paper\""),
        "{e}"
    );
    let e = Config::parse("[gp]\ninputs = \"rates\"\n", Path::new("cfg.toml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("inputs") && e.contains("paper"), "{e}");
}
