//! The base on a rover (issue 17 item 4): the real daemon (`daemon::start_with`) on
//! simulated devices, a mock MAVLink peer on loopback that speaks for both vehicles on one
//! link (a MAVLink router): PX4 (system 1) with its heartbeat, ATTITUDE_QUATERNION and an
//! ATTITUDE of the *drone* tilted 10°, and the rover (system 2) with its own ATTITUDE. The
//! TMS reports the base angles a sensor on the tilted rover reads. With `[rover]
//! system_id = 2` every estimate is levelled by the rover's attitude, never by the
//! drone's; without it, the same readings give the uncompensated estimate, centimetres
//! off. When the rover falls silent, the static `[frame]` attitude stands in, counted.
//!
//! Real time (about 2 s each): the ADC scan is a thread that sleeps for its conversions.

#[allow(dead_code)]
mod common;

use common::{encode, px4_heartbeat};
use mavlink::dialects::common::*;
use mavlink::MavHeader;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tetherloc::cli::run::{FormatArg, RunArgs};
use tetherloc::config::Config;
use tetherloc::daemon;
use tetherloc::daemon::sources::I2cOpener;
use tetherloc::estimator::assembly::Counter;
use tetherloc::estimator::frames::{
    gimbal_from_tangent, tangent_from_angles, BaseAttitude, Gimbal,
};
use tetherloc::estimator::pipeline::{DroneSide, Pipeline, Sample};
use tetherloc::sensors::adc::I2cBus;
use tetherloc::sensors::tms::{encode as tms_line, TmsFrame};
use tetherloc::sim::devices::{counts_for, AdcInputs, SimAds1115};
use tokio::net::UdpSocket;

/// The one simulated ADS1115 (the drone gimbal).
struct SimBus(AdcInputs);

impl I2cOpener for SimBus {
    fn open(
        &self,
        _path: &std::path::Path,
        _address: u8,
    ) -> std::io::Result<Box<dyn I2cBus + Send>> {
        Ok(Box::new(SimAds1115::new(self.0.clone())))
    }
}

/// What the daemon prints, collected.
#[derive(Clone, Default)]
struct Lines(Arc<Mutex<Vec<u8>>>);

impl std::io::Write for Lines {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// The tether in the level frame: the paper's Table II sample.
const ALPHA_O: f64 = 1.774;
const BETA_O: f64 = 0.841;
const BETA_D: f64 = 1.117;
const LENGTH_COUNTS: i64 = 4284;
const TENSION_RAW: i32 = 350;
/// The rover's attitude as its ATTITUDE reports it (FRD: right side down 4°, nose down
/// 3°), and the drone's.
const ROVER_ROLL_PITCH: (f32, f32) = (0.0698, -0.0524);
const DRONE_ROLL_PITCH: (f32, f32) = (0.1745, 0.1396);

fn attitude(roll_pitch: (f32, f32)) -> MavMessage {
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        roll: roll_pitch.0,
        pitch: roll_pitch.1,
        yaw: 0.3,
        ..Default::default()
    })
}

/// One MAVLink 2 frame from the rover's autopilot (system 2, component 1).
fn from_rover(msg: &MavMessage, seq: u8) -> Vec<u8> {
    let mut buf = Vec::new();
    let h = MavHeader {
        system_id: 2,
        component_id: 1,
        sequence: seq,
    };
    mavlink::write_v2_msg(&mut buf, h, msg).unwrap();
    buf
}

fn frd(roll_pitch: (f32, f32)) -> BaseAttitude {
    BaseAttitude::from_rover_frd(roll_pitch.0.into(), roll_pitch.1.into(), 0.0)
}

/// What one run printed (NED positions) and counted.
struct Run {
    ned: Vec<[f64; 3]>,
    counters: tetherloc::estimator::assembly::Counters,
}

/// Runs the daemon with `extra` config for 150 steps of 10 ms: PX4 throughout, the rover
/// until step `rover_until`, TMS lines from step 21 on.
async fn run(extra: &str, rover_until: u32) -> (Run, Config, Sample) {
    let text = format!(
        "[sources]\ntms = true\nadc = true\n[tms]\nudp_listen = \"127.0.0.1:0\"\n\
         [mavlink]\naddress = \"udpin:127.0.0.1:0\"\n[adc]\ndevice = \"sim\"\n{extra}"
    );
    let cfg = Config::parse(&text, std::path::Path::new("rover.toml")).unwrap();
    // PX4 level and facing north: the drone's attitude in the base frame.
    let att = ATTITUDE_QUATERNION_DATA {
        q1: 1.0,
        ..Default::default()
    };
    let q_base = tetherloc::daemon::mavlink::attitude_to_base(&cfg.pipeline.frame, &att).unwrap();
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        q_base[0], q_base[1], q_base[2], q_base[3],
    ));
    let (a, b) = gimbal_from_tangent(&tangent_from_angles(ALPHA_O, BETA_D), &q);
    let inputs: AdcInputs = Arc::new(Mutex::new([0; 4]));
    let adc = &cfg.daemon.adc;
    let set = |axis: &str, angle: f64| -> f64 {
        let (ch, c) = adc
            .scan
            .axes
            .iter()
            .find(|(_, c)| c.axis == axis)
            .map(|(ch, c)| (*ch as usize, *c))
            .unwrap();
        let counts = counts_for(&c, angle);
        inputs.lock().unwrap()[ch] = counts as i16;
        c.apply(counts).unwrap()
    };
    let ga = set("gimbal_a", a);
    let gb = set("gimbal_b", b);
    // The base sensor turns with the rover: it reads the level tangent rotated back.
    let t = frd(ROVER_ROLL_PITCH).rotation().inverse() * tangent_from_angles(ALPHA_O, BETA_O);
    let tms = &cfg.daemon.tms;
    let (ca, cb) = (
        counts_for(&tms.alpha_o, t.y.atan2(t.x)),
        counts_for(&tms.beta_o, t.z.asin()),
    );
    let seen = Sample {
        t_s: 0.0,
        alpha_o_rad: tms.alpha_o.apply(ca).unwrap(),
        beta_o_rad: tms.beta_o.apply(cb).unwrap(),
        drone: DroneSide::Gimbal {
            gimbal: Gimbal {
                a_rad: ga,
                b_rad: gb,
            },
            q_wxyz: q_base,
        },
        length_m: tms.tether.length_m(LENGTH_COUNTS as f64).unwrap(),
        tension_n: Some(tms.tether.tension_n(f64::from(TENSION_RAW)).unwrap()),
        base_attitude: None,
    };
    let args = RunArgs {
        dry_run: true,
        format: FormatArg::Json,
        ..RunArgs::default()
    };
    let plan = args.plan(&cfg).unwrap();
    let out = Lines::default();
    let running = daemon::start_with(
        cfg.clone(),
        plan,
        Box::new(out.clone()),
        Arc::new(SimBus(inputs)),
    )
    .await
    .unwrap();
    let (tms_to, mav_to) = (running.tms_addr.unwrap(), running.mavlink_addr.unwrap());
    // One socket for both vehicles: a router's.
    let router = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let tms_tx = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    router
        .send_to(
            &encode(&px4_heartbeat(MavState::MAV_STATE_ACTIVE), 0),
            mav_to,
        )
        .await
        .unwrap();
    for i in 0..150u32 {
        let seq = i as u8;
        let q = MavMessage::ATTITUDE_QUATERNION(att.clone());
        for frame in [encode(&q, seq), encode(&attitude(DRONE_ROLL_PITCH), seq)] {
            router.send_to(&frame, mav_to).await.unwrap();
        }
        if i < rover_until {
            let frame = from_rover(&attitude(ROVER_ROLL_PITCH), seq);
            router.send_to(&frame, mav_to).await.unwrap();
        }
        if i % 2 == 1 && i > 20 {
            let line = tms_line(&TmsFrame {
                seq: i,
                length_counts: LENGTH_COUNTS,
                tension_raw: TENSION_RAW,
                base_angles_raw: Some((ca as i32, cb as i32)),
            });
            tms_tx.send_to(line.as_bytes(), tms_to).await.unwrap();
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    running.shutdown.trigger();
    let summary = running.join().await;
    let printed = String::from_utf8(out.0.lock().unwrap().clone()).unwrap();
    let ned = printed
        .lines()
        .map(|line| {
            let v: serde_json::Value = serde_json::from_str(line).unwrap();
            [0, 1, 2].map(|i| v["ned_m"][i].as_f64().unwrap())
        })
        .collect();
    (
        Run {
            ned,
            counters: summary.counters,
        },
        cfg,
        seen,
    )
}

fn distance(a: &[f64; 3], b: &nalgebra::Vector3<f64>) -> f64 {
    (nalgebra::Vector3::from(*a) - b).norm()
}

#[tokio::test]
async fn the_rovers_attitude_levels_the_base_and_the_drones_does_not() {
    let (with, cfg, seen) = run("[rover]\nsystem_id = 2\n", u32::MAX).await;
    let pipe = Pipeline::new(cfg.pipeline);
    let ned = |s: &Sample| pipe.estimate(s).unwrap().position_ned_m;
    let levelled = ned(&Sample {
        base_attitude: Some(frd(ROVER_ROLL_PITCH)),
        ..seen
    });
    let by_the_drone = ned(&Sample {
        base_attitude: Some(frd(DRONE_ROLL_PITCH)),
        ..seen
    });
    let uncompensated = ned(&seen);
    let level = ned(&Sample {
        alpha_o_rad: ALPHA_O,
        beta_o_rad: BETA_O,
        ..seen
    });
    let c = &with.counters;
    assert!(
        with.ned.len() >= 40,
        "{} estimates; {}",
        with.ned.len(),
        c.summary()
    );
    assert!(
        c.get(Counter::BaseAttitudeReceived) >= 100,
        "{}",
        c.summary()
    );
    assert_eq!(c.get(Counter::StaleBaseAttitude), 0, "{}", c.summary());
    // The rover's attitude undoes its tilt (to the TMS counts' resolution); the drone's
    // or none would not.
    assert!((levelled - level).norm() < 0.005, "{levelled} vs {level}");
    assert!((by_the_drone - level).norm() > 0.05);
    assert!((uncompensated - level).norm() > 0.05, "{uncompensated}");
    for p in &with.ned {
        assert!(distance(p, &levelled) < 1e-9, "{p:?} vs {levelled}");
    }

    // The same messages without `[rover]`: the rover is just another system, refused.
    let (without, _, _) = run("", u32::MAX).await;
    let c = &without.counters;
    assert!(without.ned.len() >= 40, "{}", c.summary());
    assert_eq!(c.get(Counter::BaseAttitudeReceived), 0);
    assert!(
        c.get(Counter::MavlinkNotAutopilot) >= 100,
        "{}",
        c.summary()
    );
    for p in &without.ned {
        assert!(
            distance(p, &uncompensated) < 1e-9,
            "{p:?} vs {uncompensated}"
        );
    }
}

#[tokio::test]
async fn a_silent_rover_falls_back_to_the_static_attitude_or_refuses() {
    // The rover stops at step 80 (0.8 s); 200 ms later its attitude is stale. The chord
    // azimuth's high-pass (azimuth_blend_tau_s) would smear the switch over a second:
    // off here, so that every estimate is one of the two exactly.
    let no_blend = "[estimator]\nazimuth_blend = 0.0\n";
    let (run_static, cfg, seen) = run(&format!("{no_blend}[rover]\nsystem_id = 2\n"), 80).await;
    let pipe = Pipeline::new(cfg.pipeline);
    let levelled = pipe
        .estimate(&Sample {
            base_attitude: Some(frd(ROVER_ROLL_PITCH)),
            ..seen
        })
        .unwrap()
        .position_ned_m;
    let fallback = pipe.estimate(&seen).unwrap().position_ned_m;
    let c = &run_static.counters;
    let stale = c.get(Counter::StaleBaseAttitude);
    assert!(stale >= 10, "{}", c.summary());
    let n_levelled = run_static
        .ned
        .iter()
        .filter(|p| distance(p, &levelled) < 1e-9)
        .count();
    let n_fallback = run_static
        .ned
        .iter()
        .filter(|p| distance(p, &fallback) < 1e-9)
        .count();
    assert_eq!(n_levelled + n_fallback, run_static.ned.len());
    assert_eq!(n_fallback as u64, stale, "{}", c.summary());
    assert!(n_levelled >= 10, "{n_levelled}");

    let refuse = format!("{no_blend}[rover]\nsystem_id = 2\non_stale = \"refuse\"\n");
    let (refusing, _, _) = run(&refuse, 80).await;
    let c = &refusing.counters;
    assert!(c.get(Counter::StaleBaseAttitude) >= 10, "{}", c.summary());
    for p in &refusing.ned {
        assert!(distance(p, &levelled) < 1e-9, "{p:?} vs {levelled}");
    }
}

/// The link's receiver, pure: the rover's ATTITUDE becomes a base attitude only with
/// `[rover]`; PX4's messages always go to the autopilot's trust.
#[test]
fn the_link_takes_the_rovers_attitude_first_and_hears_the_rest() {
    use tetherloc::daemon::mavlink::{Action, AttitudeListener, OnMessage, Trust, WithRover};
    use tetherloc::daemon::rover::RoverAttitude;
    use tetherloc::daemon::transport::Received;
    use tetherloc::estimator::assembly::Reading;
    use tetherloc::estimator::frames::BaseFrame;
    let cfg = Config::parse("[rover]\nsystem_id = 2\n", std::path::Path::new("r.toml")).unwrap();
    let listener = AttitudeListener {
        frame: BaseFrame::default(),
        trust: Trust::new(&cfg.daemon.mavlink),
        mocap: None,
    };
    let rover = RoverAttitude::new(&cfg.rover.unwrap(), false);
    let mut with = WithRover::new(Some(rover), listener.clone());
    let mut without = WithRover::new(None, listener);
    let from = |system: u8| Received {
        header: MavHeader {
            system_id: system.into(),
            component_id: 1,
            sequence: 0,
        },
        version: mavlink::MavlinkVersion::V2,
        signed: false,
    };
    let m = attitude(ROVER_ROLL_PITCH);
    assert_eq!(
        with.on_message(&from(2), &m, 1.5, 0),
        vec![
            Action::Count(Counter::BaseAttitudeReceived),
            Action::Attitude(Reading::BaseAttitude {
                t_s: 1.5,
                attitude: frd(ROVER_ROLL_PITCH)
            })
        ]
    );
    assert_eq!(
        without.on_message(&from(2), &m, 1.5, 0),
        vec![Action::Count(Counter::MavlinkNotAutopilot)]
    );
    // PX4's ATTITUDE (the drone's) goes to the autopilot's trust in both: before its
    // heartbeat, refused as such; never a base attitude.
    for l in [&mut with, &mut without] {
        assert_eq!(
            l.on_message(&from(1), &attitude(DRONE_ROLL_PITCH), 1.5, 0),
            vec![Action::Count(Counter::MavlinkBeforeAutopilot)]
        );
    }
}
