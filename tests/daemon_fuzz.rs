//! Robustness: arbitrary bytes never panic the TMS decoder, the configuration parser or
//! the log reader (property tests; each case bounded in size).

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
