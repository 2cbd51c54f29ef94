//! tetherloc behind a MAVLink router, on loopback (OS-chosen ports, tokio paused time):
//! a stand-in for mavlink-router forwards every datagram of each endpoint to all the
//! others, between a mock PX4, tetherloc (`udpin`, the router sending to it, as with
//! mavlink-router's `Mode = Normal` endpoint) and a mock ground station. Shows estimates
//! arriving at PX4, PX4's TIMESYNC answered through the router (the ground station's not),
//! and the pilot's STATUSTEXT notices at the ground station: start, flowing, the stop when
//! the simulated tether source goes silent (with its reason) and the resumption.

// Not every helper of the shared mock is used here.
#[allow(dead_code)]
mod common;

use common::{px4_heartbeat, timesync_request};
use mavlink::dialects::common::*;
use mavlink::{MavHeader, MavlinkReader};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tetherloc::cli::run::RunArgs;
use tetherloc::daemon;
use tetherloc::daemon::sources::Outage;
use tetherloc::estimator::assembly::Counter;
use tokio::net::UdpSocket;
use tokio::time::Instant;

/// What a mock peer received: arrival time (s since the test start), header, message.
type Log = Arc<Mutex<Vec<(f64, MavHeader, MavMessage)>>>;

fn decode_all(bytes: &[u8]) -> Vec<(MavHeader, MavMessage)> {
    let mut r = MavlinkReader::new(bytes);
    std::iter::from_fn(|| r.read_any_message::<MavMessage>().ok()).collect()
}

/// A mock MAVLink peer talking to `router`: every second a HEARTBEAT (`heartbeat`),
/// every 100 ms a TIMESYNC request stamped `sign ×` its clock, both from `header`;
/// records what arrives.
async fn peer(
    sock: UdpSocket,
    router: SocketAddr,
    header: MavHeader,
    heartbeat: MavMessage,
    sign: i64,
    t0: Instant,
    log: Log,
) {
    let mut buf = vec![0u8; 4096];
    let mut hb = tokio::time::interval(Duration::from_secs(1));
    let mut ts = tokio::time::interval(Duration::from_millis(100));
    let mut seq = 0u8;
    loop {
        let out = tokio::select! {
            r = sock.recv_from(&mut buf) => {
                let Ok((n, _)) = r else { continue };
                let t_s = t0.elapsed().as_secs_f64();
                let mut l = log.lock().unwrap();
                l.extend(decode_all(&buf[..n]).into_iter().map(|(h, m)| (t_s, h, m)));
                continue;
            }
            _ = hb.tick() => heartbeat.clone(),
            _ = ts.tick() => timesync_request(sign * (t0.elapsed().as_nanos() as i64 + 1)),
        };
        seq = seq.wrapping_add(1);
        let mut bytes = Vec::new();
        mavlink::write_v2_msg(
            &mut bytes,
            MavHeader {
                sequence: seq,
                ..header
            },
            &out,
        )
        .unwrap();
        let _ = sock.send_to(&bytes, router).await;
    }
}

/// The router stand-in: one socket per endpoint; a datagram arriving on one is sent on
/// each of the others to that endpoint's peer (the configured address for tetherloc,
/// the last sender for PX4 and the ground station).
async fn router(socks: Vec<(UdpSocket, Option<SocketAddr>)>) {
    /// An endpoint's socket and where its peer is (once known).
    type Endpoint = (Arc<UdpSocket>, Arc<Mutex<Option<SocketAddr>>>);
    let socks: Vec<Endpoint> = socks
        .into_iter()
        .map(|(s, to)| (Arc::new(s), Arc::new(Mutex::new(to))))
        .collect();
    let (tx, mut rx) = tokio::sync::mpsc::channel::<(usize, Vec<u8>)>(1024);
    for (i, (s, to)) in socks.iter().enumerate() {
        let (s, to, tx) = (s.clone(), to.clone(), tx.clone());
        tokio::spawn(async move {
            let mut buf = vec![0u8; 4096];
            while let Ok((n, from)) = s.recv_from(&mut buf).await {
                to.lock().unwrap().get_or_insert(from);
                if tx.send((i, buf[..n].to_vec())).await.is_err() {
                    return;
                }
            }
        });
    }
    drop(tx);
    while let Some((from, bytes)) = rx.recv().await {
        for (j, (s, to)) in socks.iter().enumerate() {
            let dest = *to.lock().unwrap();
            if let (true, Some(d)) = (j != from, dest) {
                let _ = s.send_to(&bytes, d).await;
            }
        }
    }
}

async fn bind() -> (UdpSocket, SocketAddr) {
    let s = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let a = s.local_addr().unwrap();
    (s, a)
}

#[tokio::test(start_paused = true)]
async fn estimates_timesync_and_statustext_pass_a_router_shared_with_a_ground_station() {
    let t0 = Instant::now();
    // tetherloc: udpin on loopback, the simulated flight with the tether source silent
    // from 6 s to 8 s.
    let cfg = common::bearing30_config();
    let args = RunArgs {
        sim: true,
        mavlink: Some("udpin:127.0.0.1:0".into()),
        duration: Some(12.0),
        pace: 1.0,
        outages: vec![Outage {
            start_s: 6.0,
            len_s: 2.0,
        }],
        ..RunArgs::default()
    };
    let running = daemon::start(
        cfg.clone(),
        args.plan(&cfg).unwrap(),
        Box::new(std::io::sink()),
    )
    .await
    .unwrap();
    let tetherloc = running.mavlink_addr.unwrap();

    let (r_px4, r_px4_addr) = bind().await;
    let (r_tl, _) = bind().await;
    let (r_gcs, r_gcs_addr) = bind().await;
    tokio::spawn(router(vec![
        (r_px4, None),
        (r_tl, Some(tetherloc)),
        (r_gcs, None),
    ]));

    let px4_log: Log = Log::default();
    let gcs_log: Log = Log::default();
    let (px4_sock, _) = bind().await;
    let (gcs_sock, _) = bind().await;
    let px4 = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    let gcs = MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    };
    let gcs_heartbeat = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        mavtype: MavType::MAV_TYPE_GCS,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        ..match px4_heartbeat(MavState::MAV_STATE_ACTIVE) {
            MavMessage::HEARTBEAT(h) => h,
            _ => unreachable!(),
        }
    });
    let px4_task = tokio::spawn(peer(
        px4_sock,
        r_px4_addr,
        px4,
        px4_heartbeat(MavState::MAV_STATE_STANDBY),
        1,
        t0,
        px4_log.clone(),
    ));
    // The ground station's TIMESYNC requests carry negative stamps: an answer to one would
    // show up as a reply with ts1 < 0.
    let gcs_task = tokio::spawn(peer(
        gcs_sock,
        r_gcs_addr,
        gcs,
        gcs_heartbeat,
        -1,
        t0,
        gcs_log.clone(),
    ));

    let summary = running.join().await;
    px4_task.abort();
    gcs_task.abort();
    let c = &summary.counters;
    eprintln!("counters: {}", c.summary());
    let px4_log = px4_log.lock().unwrap();
    let gcs_log = gcs_log.lock().unwrap();

    // Estimates reach PX4 through the router, from tetherloc's ids.
    let vpe: Vec<f64> = px4_log
        .iter()
        .filter(|(_, h, m)| {
            matches!(m, MavMessage::VISION_POSITION_ESTIMATE(_))
                && (h.system_id, h.component_id) == (1, 197)
        })
        .map(|(t, _, _)| *t)
        .collect();
    assert!(vpe.len() > 150, "{} estimates at PX4", vpe.len());
    assert!(
        !vpe.iter().any(|t| (6.3..8.0).contains(t)),
        "estimates during the outage"
    );

    // TIMESYNC: PX4's requests answered through the router, the ground station's not.
    let replies: Vec<&TIMESYNC_DATA> = px4_log
        .iter()
        .chain(gcs_log.iter())
        .filter_map(|(_, h, m)| match m {
            MavMessage::TIMESYNC(t) if t.tc1 != 0 && h.component_id == 197 => Some(t),
            _ => None,
        })
        .collect();
    assert!(replies.len() > 50, "{} TIMESYNC replies", replies.len());
    assert!(
        replies.iter().all(|t| t.ts1 > 0),
        "a ground-station request was answered"
    );
    assert!(c.get(Counter::TimesyncAnswered) > 50);
    // The ground station's heartbeats and requests passed the same router address and
    // were refused as not the autopilot.
    assert!(c.get(Counter::MavlinkNotAutopilot) > 50, "{}", c.summary());

    // The pilot's notices at the ground station, in order, with their severities.
    let notices: Vec<(f64, MavSeverity, String)> = gcs_log
        .iter()
        .filter_map(|(t, h, m)| match m {
            MavMessage::STATUSTEXT(s) if h.component_id == 197 => {
                Some((*t, s.severity, s.text.to_str().unwrap().to_string()))
            }
            _ => None,
        })
        .collect();
    eprintln!("{notices:#?}");
    let texts: Vec<&str> = notices.iter().map(|(_, _, s)| s.as_str()).collect();
    assert_eq!(texts[0], "tetherloc started, GP off");
    assert_eq!(texts[1], "tetherloc: estimates flowing");
    let stop = notices
        .iter()
        .find(|(_, _, s)| s.starts_with("tetherloc stopped"))
        .expect("a stop notice");
    assert_eq!(stop.2, "tetherloc stopped: no tether data");
    assert_eq!(stop.1, MavSeverity::MAV_SEVERITY_CRITICAL);
    assert!((6.3..7.0).contains(&stop.0), "stop said at {} s", stop.0);
    let resume = notices
        .iter()
        .find(|(_, _, s)| s.starts_with("tetherloc resumed after"))
        .expect("a resume notice");
    assert!(
        (8.0..8.5).contains(&resume.0),
        "resume said at {} s",
        resume.0
    );
    assert_eq!(resume.1, MavSeverity::MAV_SEVERITY_NOTICE);
    // PX4 got the same notices (the router sends them to every endpoint).
    let at_px4 = px4_log
        .iter()
        .filter(|(_, _, m)| matches!(m, MavMessage::STATUSTEXT(_)))
        .count();
    assert_eq!(at_px4, notices.len());
    assert_eq!(c.get(Counter::StatustextSent), notices.len() as u64);
}
