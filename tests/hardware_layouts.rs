//! The three hardware layouts end to end on simulated devices (docs/hardware.md): the
//! real daemon (`daemon::start_with`) reads simulated ADS1115s through the I²C trait, TMS
//! lines over UDP and PX4's attitude from a mock autopilot over MAVLink, and every
//! estimate it prints is the pipeline's estimate of the calibrated readings.
//!
//! 1. everything on the TMS line (length, tension, base angles), the gimbal on the ADC;
//! 2. the base angles on a second ADS1115 (address 0x49), the TMS with length and tension;
//! 3. the base angles on the spare channels AIN2/AIN3 of the gimbal's ADS1115.
//!
//! Real time (about 1.5 s each): the ADC scan is a thread that sleeps for its
//! conversions, as on the hardware.

#[allow(dead_code)]
mod common;

use common::{encode, px4_heartbeat};
use mavlink::dialects::common::*;
use std::collections::BTreeMap;
use std::io::Write;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tetherloc::cli::devices::SimI2c;
use tetherloc::cli::run::{FormatArg, RunArgs};
use tetherloc::config::Config;
use tetherloc::daemon;
use tetherloc::estimator::assembly::Counter;
use tetherloc::estimator::frames::{gimbal_from_tangent, tangent_from_angles, Gimbal};
use tetherloc::estimator::pipeline::{DroneSide, Pipeline, Sample};
use tetherloc::sensors::tms::{encode as tms_line, TmsFrame};
use tetherloc::sim::devices::{counts_for, AdcInputs};
use tokio::net::UdpSocket;

/// What the daemon prints, collected.
#[derive(Clone, Default)]
struct Lines(Arc<Mutex<Vec<u8>>>);

impl Write for Lines {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// The paper's Table II sample.
const ALPHA_O: f64 = 1.774;
const BETA_O: f64 = 0.841;
const BETA_D: f64 = 1.117;
const LENGTH_COUNTS: i64 = 4284;
const TENSION_RAW: i32 = 350;

const POT: &str = "offset_rad = -2.6179938779914944\nrad_per_count = 1.983328695448102e-4\nmin_counts = 0.0\nmax_counts = 26400.0\n";

enum Layout {
    AllOnTms,
    SecondAdc,
    SpareChannels,
}

async fn run_layout(layout: Layout) {
    let mut text = String::from(
        "[sources]\ntms = true\nadc = true\n[tms]\nudp_listen = \"127.0.0.1:0\"\n\
         [mavlink]\naddress = \"udpin:127.0.0.1:0\"\n[adc]\ndevice = \"sim\"\n",
    );
    match layout {
        Layout::AllOnTms => {}
        Layout::SecondAdc => text.push_str(&format!(
            "base_address = 73\n[adc.alpha_o]\nchannel = 0\n{POT}[adc.beta_o]\nchannel = 1\n{POT}"
        )),
        Layout::SpareChannels => text.push_str(&format!(
            "[adc.alpha_o]\nchannel = 2\n{POT}[adc.beta_o]\nchannel = 3\n{POT}"
        )),
    }
    let cfg = Config::parse(&text, std::path::Path::new("layout.toml")).unwrap();
    let adc = &cfg.daemon.adc;
    let cal = |axis: &str| {
        adc.scan
            .axes
            .iter()
            .find(|(_, c)| c.axis == axis)
            .map(|(ch, c)| (*ch as usize, *c))
    };
    // PX4 level and facing north: the attitude in the base frame, as the link turns it.
    let att = ATTITUDE_QUATERNION_DATA {
        q1: 1.0,
        ..Default::default()
    };
    let q_base = tetherloc::daemon::mavlink::attitude_to_base(&cfg.pipeline.frame, &att).unwrap();
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        q_base[0], q_base[1], q_base[2], q_base[3],
    ));
    let (a, b) = gimbal_from_tangent(&tangent_from_angles(ALPHA_O, BETA_D), &q);

    // The devices' inputs: what the potentiometers read.
    let main: AdcInputs = Arc::new(Mutex::new([0; 4]));
    let second: AdcInputs = Arc::new(Mutex::new([0; 4]));
    let set = |inputs: &AdcInputs, axis: &str, angle: f64| -> f64 {
        let (ch, c) = cal(axis).unwrap();
        let counts = counts_for(&c, angle);
        inputs.lock().unwrap()[ch] = counts as i16;
        c.apply(counts).unwrap()
    };
    let ga = set(&main, "gimbal_a", a);
    let gb = set(&main, "gimbal_b", b);
    let (alpha, beta, tms_angles) = match layout {
        Layout::AllOnTms => {
            let t = &cfg.daemon.tms;
            let (ca, cb) = (
                counts_for(&t.alpha_o, ALPHA_O),
                counts_for(&t.beta_o, BETA_O),
            );
            (
                t.alpha_o.apply(ca).unwrap(),
                t.beta_o.apply(cb).unwrap(),
                Some((ca as i32, cb as i32)),
            )
        }
        Layout::SecondAdc => (
            set(&second, "alpha_o", ALPHA_O),
            set(&second, "beta_o", BETA_O),
            None,
        ),
        Layout::SpareChannels => (
            set(&main, "alpha_o", ALPHA_O),
            set(&main, "beta_o", BETA_O),
            None,
        ),
    };
    let bus = SimI2c(BTreeMap::from([(0x48, main), (0x49, second)]));
    let t = &cfg.daemon.tms.tether;
    let expected = Pipeline::new(cfg.pipeline)
        .estimate(&Sample {
            t_s: 0.0,
            alpha_o_rad: alpha,
            beta_o_rad: beta,
            drone: DroneSide::Gimbal {
                gimbal: Gimbal {
                    a_rad: ga,
                    b_rad: gb,
                },
                q_wxyz: q_base,
            },
            length_m: t.length_m(LENGTH_COUNTS as f64).unwrap(),
            tension_n: Some(t.tension_n(f64::from(TENSION_RAW)).unwrap()),
            base_attitude: None,
        })
        .unwrap()
        .position_ned_m;

    let args = RunArgs {
        dry_run: true,
        format: FormatArg::Json,
        ..RunArgs::default()
    };
    let plan = args.plan(&cfg).unwrap();
    let out = Lines::default();
    let running = daemon::start_with(cfg, plan, Box::new(out.clone()), Arc::new(bus))
        .await
        .unwrap();
    let (tms_to, mav_to) = (running.tms_addr.unwrap(), running.mavlink_addr.unwrap());
    let px4 = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let tms = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    px4.send_to(
        &encode(&px4_heartbeat(MavState::MAV_STATE_ACTIVE), 0),
        mav_to,
    )
    .await
    .unwrap();
    for i in 0..150u32 {
        let m = MavMessage::ATTITUDE_QUATERNION(att.clone());
        px4.send_to(&encode(&m, i as u8), mav_to).await.unwrap();
        if i % 2 == 1 && i > 20 {
            let line = tms_line(&TmsFrame {
                seq: i,
                length_counts: LENGTH_COUNTS,
                tension_raw: TENSION_RAW,
                base_angles_raw: tms_angles,
            });
            tms.send_to(line.as_bytes(), tms_to).await.unwrap();
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    running.shutdown.trigger();
    let summary = running.join().await;
    let c = &summary.counters;
    let printed = String::from_utf8(out.0.lock().unwrap().clone()).unwrap();
    let n = printed.lines().count();
    assert!(n >= 40, "{n} estimates; counters: {}", c.summary());
    assert_eq!(c.get(Counter::StaleBase), 0, "{}", c.summary());
    assert_eq!(c.get(Counter::AdcIoError), 0, "{}", c.summary());
    for line in printed.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let p: Vec<f64> = (0..3).map(|i| v["ned_m"][i].as_f64().unwrap()).collect();
        let err = ((p[0] - expected.x).powi(2)
            + (p[1] - expected.y).powi(2)
            + (p[2] - expected.z).powi(2))
        .sqrt();
        assert!(err < 1e-9, "{line} vs {expected:?}");
    }
}

#[tokio::test]
async fn layout_1_everything_on_the_tms_line() {
    run_layout(Layout::AllOnTms).await;
}

#[tokio::test]
async fn layout_2_base_angles_on_a_second_ads1115() {
    run_layout(Layout::SecondAdc).await;
}

#[tokio::test]
async fn layout_3_base_angles_on_the_spare_channels() {
    run_layout(Layout::SpareChannels).await;
}
