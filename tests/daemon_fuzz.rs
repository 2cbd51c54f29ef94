//! Robustness: arbitrary bytes never panic the TMS decoder, the configuration parser or
//! the log reader; what the TMS framing, the calibrations and the model loader accept is
//! sane (finite, in range, bounded), and what they refuse is a typed error (property
//! tests; each case bounded in size). The MAVLink receive path's property test is beside
//! its code (`daemon::mavlink`, `no_other_system_steers_the_estimate`).

use proptest::prelude::*;
use std::path::Path;
use tetherloc::config::Config;
use tetherloc::flightlog::parse_log;
use tetherloc::sensors::tms;

/// Fragments that make random input look like the real thing often enough to reach deep
/// code paths.
fn config_like() -> impl Strategy<Value = String> {
    let piece = prop_oneof![
        Just("[mavlink]\n".to_string()),
        Just("[daemon]\n".to_string()),
        Just("[tms]\n".to_string()),
        Just("[tms.alpha_o]\n".to_string()),
        Just("[adc.gimbal_a]\n".to_string()),
        Just("[sources]\n".to_string()),
        Just("address = \"udpin:0.0.0.0:14540\"\n".to_string()),
        Just("output_rate_hz = 1e309\n".to_string()),
        Just("channel = 7\n".to_string()),
        Just("rate_sps = 860\n".to_string()),
        Just("tension_coeffs = [1, 2]\n".to_string()),
        Just("length_range_m = [5.0, 1.0]\n".to_string()),
        "[a-z_\\.\\[\\]=\" 0-9\n-]{0,40}",
    ];
    proptest::collection::vec(piece, 0..12).prop_map(|v| v.concat())
}

fn log_like() -> impl Strategy<Value = String> {
    let header = prop_oneof![
        Just("t_s,alpha_o_rad,beta_o_rad,beta_d_rad,length_m\n".to_string()),
        Just(format!("{}\n", tetherloc::flightlog::COLUMNS.join(","))),
        "[a-z_,]{0,60}\n",
    ];
    let row = "[0-9eE\\.,+\\-naNinf ]{0,80}\n";
    (header, proptest::collection::vec(row, 0..10)).prop_map(|(h, r)| format!("{h}{}", r.concat()))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn tms_decoder_never_panics_on_any_stream(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        let mut at = 0;
        for _ in 0..700 {
            if at >= bytes.len() { break }
            match tms::decode(&bytes[at..]) {
                Ok(Some((_, n))) => at += n,
                Ok(None) => break,
                Err(e) => at += e.consumed,
            }
        }
    }

    #[test]
    fn config_parser_never_panics_on_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        let _ = Config::parse(&String::from_utf8_lossy(&bytes), Path::new("fuzz.toml"));
    }

    #[test]
    fn config_parser_never_panics_on_config_like_text(text in config_like()) {
        if let Err(e) = Config::parse(&text, Path::new("fuzz.toml")) {
            prop_assert!(e.to_string().starts_with("fuzz.toml"));
        }
    }

    #[test]
    fn log_reader_never_panics_on_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        let _ = parse_log(bytes.as_slice(), "fuzz.csv");
    }

    #[test]
    fn log_reader_never_panics_on_log_like_text(text in log_like()) {
        if let Err(e) = parse_log(text.as_bytes(), "fuzz.csv") {
            prop_assert!(e.to_string().starts_with("fuzz.csv"));
        }
    }
}

/// A valid model's JSON (8 inducing points), for the loader's truncations and mutations.
fn model_json() -> String {
    use tetherloc::gp::model::{synthetic_model, KernelKind};
    serde_json::to_string(&synthetic_model(8, 11, KernelKind::Matern52)).unwrap()
}

/// Any prediction of `model` at a sample of the flight envelope: finite, bounded by the
/// model's residual bound, covariance finite and non-negative.
fn model_predicts_sanely(model: tetherloc::gp::predict::GpModel) -> Result<(), TestCaseError> {
    use tetherloc::estimator::catenary::{position, TetherMeasurement};
    use tetherloc::estimator::pipeline::{CorrectionInput, ResidualCorrector};
    use tetherloc::gp::corrector::GpCorrector;
    let bound = model.max_abs_residual_m();
    let c = GpCorrector::new(model, tetherloc::gp::predict::Gate::default());
    let m = TetherMeasurement {
        alpha_o_rad: 0.3,
        beta_o_rad: 0.8,
        beta_d_rad: 1.1,
        length_m: 3.0,
    };
    let input = CorrectionInput {
        position_m: position(&m),
        measurement: m,
        sensor_cov_m2: nalgebra::Matrix3::identity() * 1e-4,
        rates: Default::default(),
    };
    if let Some(k) = c.correct(&input) {
        prop_assert!(k.delta_m.iter().all(|x| x.is_finite()), "{:?}", k.delta_m);
        for j in 0..3 {
            prop_assert!(k.delta_m[j].abs() <= bound[j] + 1e-12);
            prop_assert!(k.added_cov_m2[(j, j)] >= 0.0);
        }
        prop_assert!(k.added_cov_m2.iter().all(|x| x.is_finite()));
        prop_assert!((0.0..=1.0).contains(&k.lambda));
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// Every frame the TMS decoder accepts consumed a whole line within the maximum, every
    /// refusal consumes something (the reader always makes progress), "need more" only
    /// without a newline; an accepted frame through the shipped calibration is finite and
    /// inside its calibrated range, or refused as out of range.
    #[test]
    fn tms_frames_are_whole_lines_and_calibrate_to_plausible_values(
        bytes in proptest::collection::vec(any::<u8>(), 0..300),
        seq in any::<u32>(), length in any::<i64>(), tension in any::<i32>(),
        angles in proptest::option::of(any::<(i32, i32)>()),
    ) {
        let cfg = Config::default().daemon.tms;
        // A real frame among the garbage, so that accepted frames occur.
        let frame = tms::TmsFrame { seq, length_counts: length, tension_raw: tension, base_angles_raw: angles };
        let line = tms::encode(&frame);
        prop_assert_eq!(tms::decode(line.as_bytes()), Ok(Some((frame, line.len()))));
        let mut stream = bytes.clone();
        stream.extend_from_slice(line.as_bytes());
        stream.extend_from_slice(&bytes);
        let mut at = 0;
        while at < stream.len() {
            let rest = &stream[at..];
            match tms::decode(rest) {
                Ok(Some((f, n))) => {
                    prop_assert!(n > 0 && n <= rest.len().min(tms::MAX_LINE));
                    prop_assert_eq!(rest[n - 1], b'\n');
                    let t = &cfg.tether;
                    if let Ok(l) = t.length_m(f.length_counts as f64) {
                        prop_assert!(l.is_finite() && (t.length_range_m.0..=t.length_range_m.1).contains(&l));
                    }
                    if let Ok(n) = t.tension_n(f.tension_raw as f64) {
                        prop_assert!(n.is_finite());
                    }
                    if let Some((a, b)) = f.base_angles_raw {
                        for (cal, raw) in [(&cfg.alpha_o, a), (&cfg.beta_o, b)] {
                            if let Ok(x) = cal.apply(raw as f64) {
                                prop_assert!(x.is_finite() && x.abs() < 100.0, "{x}");
                            }
                        }
                    }
                    at += n;
                }
                Ok(None) => {
                    prop_assert!(!rest.contains(&b'\n') && rest.len() < tms::MAX_LINE);
                    break;
                }
                Err(e) => {
                    prop_assert!(e.consumed > 0 && e.consumed <= rest.len(), "{e:?}");
                    at += e.consumed;
                }
            }
        }
    }

    /// The calibrations never let a non-finite or out-of-range value through, whatever the
    /// raw value (NaN, infinities, the extremes of the counters).
    #[test]
    fn calibration_outputs_are_finite_and_in_range(raw in prop_oneof![
        any::<f64>(), Just(f64::NAN), Just(f64::INFINITY), Just(f64::NEG_INFINITY),
        Just(i64::MAX as f64), Just(i64::MIN as f64), -1e7f64..1e7,
    ]) {
        let cfg = Config::default().daemon.tms;
        let t = cfg.tether;
        match t.length_m(raw) {
            Ok(l) => prop_assert!(l.is_finite() && l >= t.length_range_m.0 && l <= t.length_range_m.1),
            Err(e) => prop_assert!(!(e.min..=e.max).contains(&raw) || e.min > e.max, "{e}"),
        }
        if let Ok(n) = t.tension_n(raw) {
            prop_assert!(n.is_finite() && raw.is_finite());
        }
        for cal in [cfg.alpha_o, cfg.beta_o] {
            if let Ok(x) = cal.apply(raw) {
                prop_assert!(x.is_finite() && raw >= cal.min_counts && raw <= cal.max_counts);
            }
        }
    }

    /// The model loader: a truncated or corrupted model file is a typed error, never a
    /// panic; whatever it accepts predicts finite, bounded corrections.
    #[test]
    fn model_loader_refuses_broken_files_and_accepted_ones_predict_sanely(
        cut in 0.0f64..1.0,
        flips in proptest::collection::vec((0.0f64..1.0, any::<u8>()), 0..4),
    ) {
        use tetherloc::gp::predict::GpModel;
        let text = model_json();
        let n = ((text.len() as f64) * cut) as usize;
        prop_assert!(GpModel::from_json(&text[..n], "m.json").is_err());
        let mut bytes = text.clone().into_bytes();
        for (at, b) in &flips {
            let last = bytes.len() - 1;
            let i = ((bytes.len() as f64) * at) as usize;
            bytes[i.min(last)] = *b;
        }
        if let Ok(s) = String::from_utf8(bytes) {
            match GpModel::from_json(&s, "m.json") {
                Ok(m) => model_predicts_sanely(m)?,
                Err(e) => prop_assert!(e.to_string().contains("m.json"), "{e}"),
            }
        }
    }
}
