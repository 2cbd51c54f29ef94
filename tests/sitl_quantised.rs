//! The SITL coupling on PX4's truth as PX4 sends it. PX4 v1.16's HIL_STATE_QUATERNION
//! carries the vehicle's position in 1e-7° (1.1 cm north, 0.75 cm east at SIH's home) and
//! millimetres, truncated; the coupling smooths it with the velocity fed forward before it
//! moves the simulated tether's end (`tetherloc sitl --smoothing`). Fed through unsmoothed,
//! or smoothed too little, the centimetre steps jolted the simulated TMS on a 4 m tether
//! into a whip between slack and its 6 N arm stop, which PX4's vehicle (it does not feel
//! the tether) flew on into, and the flight left its path (sitl/README.md). Whether a given
//! flight whips is sensitive to small differences (the whip is a large-amplitude
//! oscillation that a jolt of the right size starts): the test holds the one case that
//! always shows, the unsmoothed quantisation, against the default. The fixture is the first
//! 100 s of a recorded PX4 v1.16.0 SIH flight of sitl/campaign.py's circle-2.5-h3.5,
//! quantised as sent (tests/fixtures/make_px4_quantised_truth.py).

use mavlink::dialects::common::HIL_STATE_QUATERNION_DATA;
use tetherloc::estimator::frames::BaseFrame;
use tetherloc::sim::sitl::{GroundTruth, SitlOptions, SitlTether, DEFAULT_SMOOTHING_S};
use tetherloc::sim::{FlightSpec, SimConfig};

/// The recorded states: (PX4 time s, the message PX4 sent).
fn recorded() -> Vec<(f64, HIL_STATE_QUATERNION_DATA)> {
    read_fixture("px4_circle_truth_hil.csv")
}

/// The states of the fixture `name` (see tests/fixtures/make_px4_quantised_truth.py).
fn read_fixture(name: &str) -> Vec<(f64, HIL_STATE_QUATERNION_DATA)> {
    let path = format!("{}/tests/fixtures/{name}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(path).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let v: Vec<i64> = l.split(',').map(|c| c.parse().unwrap()).collect();
            let q = |k: usize| v[k] as f32 * 1e-4;
            let m = HIL_STATE_QUATERNION_DATA {
                time_usec: 0, // as PX4 v1.16 sends it
                attitude_quaternion: [q(7), q(8), q(9), q(10)],
                lat: v[1] as i32,
                lon: v[2] as i32,
                alt: v[3] as i32,
                vx: v[4] as i16,
                vy: v[5] as i16,
                vz: v[6] as i16,
                ..Default::default()
            };
            (v[0] as f64 * 1e-3, m)
        })
        .collect()
}

/// Replays `states` through the coupling at `smoothing_s`, calling `each` with the
/// tether after every state it stepped and the row it measured.
fn replay(
    states: &[(f64, HIL_STATE_QUATERNION_DATA)],
    smoothing_s: f64,
    mut each: impl FnMut(&SitlTether, &tetherloc::flightlog::LogRow),
) {
    let opts = SitlOptions {
        spec: FlightSpec::default(),
        attach_frd_m: nalgebra::Vector3::new(0.0, 0.0, 0.10),
        smoothing_s,
    };
    let mut tether = SitlTether::new(&opts, &SimConfig::default(), BaseFrame::default(), None);
    for (t, m) in states {
        // Recorded in PX4's time, which times the tether live as well (from PX4's
        // TIMESYNC requests, `Px4Clock`).
        let g = GroundTruth {
            px4_s: Some(*t),
            ..GroundTruth::from_mavlink(m, *t).expect("a valid recorded state")
        };
        if let Ok(row) = tether.step(&g) {
            each(&tether, &row);
        }
    }
}

/// Steps of the flight with the tether pulling harder than the vehicle could resist, and
/// the largest tension at the drone in them (N), through the coupling at `smoothing_s`.
fn overpull(states: &[(f64, HIL_STATE_QUATERNION_DATA)], smoothing_s: f64) -> (usize, f64) {
    let (mut steps, mut worst, mut rows) = (0, 0.0f64, 0);
    replay(states, smoothing_s, |tether, _| {
        rows += 1;
        if let Some(o) = tether.overpull() {
            steps += 1;
            worst = worst.max(o.tension_n);
        }
    });
    assert!(rows > 3700, "{rows} states stepped");
    (steps, worst)
}

#[test]
fn px4s_quantised_truth_does_not_set_the_simulated_tether_whipping_at_the_default_smoothing() {
    let states = recorded();
    let (raw, raw_worst) = overpull(&states, 0.0);
    let (s02, _) = overpull(&states, 0.2);
    let (s05, _) = overpull(&states, 0.5);
    let (smoothed, worst) = overpull(&states, DEFAULT_SMOOTHING_S);
    println!(
        "over-pull steps: unsmoothed {raw} (up to {raw_worst:.1} N), at 0.2 s {s02}, at 0.5 s {s05}, at {DEFAULT_SMOOTHING_S} s {smoothed} (up to {worst:.1} N)"
    );
    // The quantisation alone, fed through, jolts the tether: the case this guards against.
    assert!(raw > 100, "unsmoothed: {raw} steps");
    // At the default, the recorded flight's tether never pulls beyond what a vehicle holds.
    assert_eq!(
        smoothed, 0,
        "at {DEFAULT_SMOOTHING_S} s: {smoothed} steps up to {worst:.1} N"
    );
}

/// Five-second windows of the flight in which the tension at the base swings by more than
/// 0.8 N (standard deviation; the recorded flights hold 0.2-0.4 N), through the coupling at
/// the default smoothing with PX4's truth as `states`, and the first such window's start (s).
fn whipping_windows(states: &[(f64, HIL_STATE_QUATERNION_DATA)]) -> (usize, Option<f64>) {
    let mut windows: Vec<Vec<f64>> = Vec::new();
    replay(states, DEFAULT_SMOOTHING_S, |_, row| {
        let k = (row.t_s / 5.0) as usize;
        if windows.len() <= k {
            windows.resize(k + 1, Vec::new());
        }
        if let Some(tension) = row.tension_n.filter(|x| x.is_finite()) {
            windows[k].push(tension);
        }
    });
    let std = |w: &[f64]| {
        let m = w.iter().sum::<f64>() / w.len() as f64;
        (w.iter().map(|x| (x - m).powi(2)).sum::<f64>() / w.len() as f64).sqrt()
    };
    let swinging: Vec<usize> = (0..windows.len())
        .filter(|&k| windows[k].len() > 100 && std(&windows[k]) > 0.8)
        .collect();
    (swinging.len(), swinging.first().map(|&k| k as f64 * 5.0))
}

/// Finding 10 of sitl/README.md: the first 160 s of a recorded PX4 v1.16.0 SIH flight of
/// the 2.5 m circle at 3.5 m (4.3 m of tether), whose simulated tether began to whip
/// after 120 s in flight and took the vehicle off its path. Replayed as PX4 sent it with
/// the truth smoothing's first stage alone (the filter before finding 10), four of its 32
/// windows whip, from 140 s; with the second stage none does.
#[test]
fn the_recorded_long_tether_circle_does_not_whip_with_the_two_stage_smoothing() {
    let states = read_fixture("px4_circle_whip_hil.csv");
    assert!(states.len() > 7900, "{} states", states.len());
    let (n, first) = whipping_windows(&states);
    assert_eq!(n, 0, "{n} windows whipping, the first from {first:?} s");
}
