//! The byte side of the MAVLink link: frames in and out of one connection, signed and
//! checked here, so the receiver sees each message with what is known of its sender
//! ([`Received`]) and the trust decisions stay in the pure `mavlink::on_message`.
//!
//! * UDP (`udpin`, `udpout`) is our own socket: every datagram's source address is seen,
//!   and the link has **one peer**. `udpout`'s is its address; `udpin`'s is `[mavlink]
//!   peer` or, when that is empty, the sender of the autopilot's first heartbeat
//!   ([`Link::lock_peer`]). Datagrams from any other address are dropped before they are
//!   decoded ([`Incoming::OtherPeer`]), and everything we send goes to the peer. (The
//!   mavlink crate's `udpin` replies to the last sender of any datagram, which one junk
//!   datagram can divert, and cannot be told otherwise.)
//! * `tcpout`, `tcpin`, `serial` are the mavlink crate's connections (one peer by
//!   construction), read frame by frame without the crate's signing, which would drop
//!   refused frames without a trace.
//! * Signing: outgoing frames are signed with the key ([`encode`]); an incoming signed
//!   frame is checked by the crate's own [`SigningData::verify_signature`] (signature,
//!   link id, timestamps); what to do with unsigned and MAVLink 1 frames is the receiver's
//!   decision ([`Received::signed`], [`Received::version`]).

use crate::config::daemon::{LinkAddress, MavlinkConfig};
use crate::estimator::assembly::Counter;
use mavlink::dialects::common::MavMessage;
use mavlink::{
    AsyncMavConnection, MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message,
    SigningConfig, SigningData,
};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::OnceLock;

/// One message as it arrived: the header and what the frame says about its sender.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Received {
    /// Sender system, component and sequence, as the frame states them.
    pub header: MavHeader,
    /// MAVLink 1 or 2 (MAVLink 1 cannot be signed).
    pub version: MavlinkVersion,
    /// The frame was signed and the signature check accepted it (always `false` on a link
    /// without a key).
    pub signed: bool,
}

/// What one receive produced.
pub enum Incoming {
    /// Frames, with the datagram's source on UDP.
    Frames {
        /// The datagram's source address (UDP), `None` on stream transports.
        from: Option<SocketAddr>,
        /// The frames, in order (a datagram may carry several).
        frames: Vec<MAVLinkMessageRaw>,
    },
    /// A datagram from another address than the link's peer, dropped undecoded.
    OtherPeer(SocketAddr),
    /// A datagram from the peer (or before there is one) without one valid frame.
    Junk,
}

/// Largest UDP datagram taken (a MAVLink 2 frame is at most 280 bytes; a datagram may
/// carry several).
const MAX_DATAGRAM: usize = 65_536;

/// Our UDP socket and its one peer.
struct Udp {
    /// The bound socket (`udpin`: the listen address; `udpout`: an ephemeral port).
    socket: tokio::net::UdpSocket,
    /// The peer: fixed at open (`udpout`, `udpin` with `[mavlink] peer`) or locked once at
    /// the autopilot's first heartbeat. Set once, never changed.
    peer: OnceLock<SocketAddr>,
}

/// The transport under a link.
enum Wire {
    /// UDP, our socket.
    Udp(Udp),
    /// A mavlink crate connection (TCP, serial).
    Stream(Box<mavlink::AsyncConnection<MavMessage>>),
}

/// One open MAVLink connection: receive frames, send messages (signed with a key).
pub struct Link {
    /// The transport.
    wire: Wire,
    /// Signing key state, shared by the outgoing signatures and the incoming checks like
    /// the crate's own connections do; `None` without a key.
    signing: Option<SigningData>,
    /// Sequence number of our next frame.
    sequence: AtomicU8,
}

/// The crate's signing state for `[mavlink]`'s key: outgoing frames signed with its link
/// id; `allow_unsigned` false, though unsigned frames never reach its check here.
fn signing_data(p: &MavlinkConfig) -> Option<SigningData> {
    p.signing.map(|(key, link_id)| {
        SigningData::from_config(SigningConfig::new(key, link_id, true, false))
    })
}

/// Binds the UDP socket of a `udpin` or `udpout` address (`None` for other transports),
/// at start-up, so a bad address stops the start.
pub async fn bind_udp(p: &MavlinkConfig) -> std::io::Result<Option<tokio::net::UdpSocket>> {
    let local: SocketAddr = match p.link {
        LinkAddress::UdpIn(a) => a,
        LinkAddress::UdpOut(to) if to.is_ipv6() => "[::]:0".parse().expect("literal"),
        LinkAddress::UdpOut(_) => "0.0.0.0:0".parse().expect("literal"),
        LinkAddress::Stream => return Ok(None),
    };
    tokio::net::UdpSocket::bind(local).await.map(Some)
}

impl Link {
    /// A UDP link on `socket` (from [`bind_udp`]).
    pub fn udp(p: &MavlinkConfig, socket: tokio::net::UdpSocket) -> Self {
        let peer = OnceLock::new();
        match (&p.link, p.peer) {
            (LinkAddress::UdpOut(to), _) => {
                let _ = peer.set(*to);
            }
            (_, Some(configured)) => {
                let _ = peer.set(configured);
            }
            _ => {}
        }
        Self {
            wire: Wire::Udp(Udp { socket, peer }),
            signing: signing_data(p),
            sequence: AtomicU8::new(0),
        }
    }

    /// Opens a stream transport (TCP, serial) through the mavlink crate.
    pub async fn connect(p: &MavlinkConfig) -> std::io::Result<Self> {
        let mut c: mavlink::AsyncConnection<MavMessage> =
            mavlink::connect_async(&p.address).await?;
        c.set_protocol_version(MavlinkVersion::V2);
        // Both versions reach the receiver, which refuses MAVLink 1 when signing is on.
        c.set_allow_recv_any_version(true);
        Ok(Self {
            wire: Wire::Stream(Box::new(c)),
            signing: signing_data(p),
            sequence: AtomicU8::new(0),
        })
    }

    /// Whether this link reopens by reconnecting (stream transports) rather than keeping
    /// its socket (UDP).
    pub fn reconnects(&self) -> bool {
        matches!(self.wire, Wire::Stream(_))
    }

    /// The peer, once there is one (UDP).
    pub fn peer(&self) -> Option<SocketAddr> {
        match &self.wire {
            Wire::Udp(u) => u.peer.get().copied(),
            Wire::Stream(_) => None,
        }
    }

    /// The local address of a UDP link.
    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &self.wire {
            Wire::Udp(u) => u.socket.local_addr().ok(),
            Wire::Stream(_) => None,
        }
    }

    /// Locks a `udpin` link to `from` if it has no peer yet; `true` if it did now.
    pub fn lock_peer(&self, from: Option<SocketAddr>) -> bool {
        match (&self.wire, from) {
            (Wire::Udp(u), Some(from)) => u.peer.set(from).is_ok(),
            _ => false,
        }
    }

    /// The next frames. An error is the transport's (a stream that dropped, a socket that
    /// failed); frames that do not decode are skipped by the framing.
    pub async fn recv(&self) -> Result<Incoming, mavlink::error::MessageReadError> {
        match &self.wire {
            Wire::Stream(c) => Ok(Incoming::Frames {
                from: None,
                frames: vec![c.recv_raw().await?],
            }),
            Wire::Udp(u) => {
                let mut buf = vec![0u8; MAX_DATAGRAM];
                let (n, from) = u.socket.recv_from(&mut buf).await?;
                if u.peer.get().is_some_and(|p| *p != from) {
                    return Ok(Incoming::OtherPeer(from));
                }
                let frames = split_frames(&buf[..n]);
                Ok(if frames.is_empty() {
                    Incoming::Junk
                } else {
                    Incoming::Frames {
                        from: Some(from),
                        frames,
                    }
                })
            }
        }
    }

    /// Checks and decodes one frame: the message and what is known of its sender, or the
    /// counter refusing it (`mavlink_bad_signature`, `mavlink_bad_frame`).
    pub fn open(&self, raw: &MAVLinkMessageRaw) -> Result<(Received, MavMessage), Counter> {
        open_frame(self.signing.as_ref(), raw)
    }

    /// Sends one message with our header (the sequence number is the link's); `Ok(0)`
    /// when a `udpin` link has no peer yet.
    pub async fn send(
        &self,
        header: &MavHeader,
        msg: &MavMessage,
    ) -> Result<usize, mavlink::error::MessageWriteError> {
        let header = MavHeader {
            sequence: self.sequence.fetch_add(1, Ordering::Relaxed),
            ..*header
        };
        let raw = encode(header, msg, self.signing.as_ref());
        match &self.wire {
            Wire::Stream(c) => c.send_raw(&MAVLinkMessageRaw::V2(raw)).await,
            Wire::Udp(u) => match u.peer.get() {
                None => Ok(0),
                Some(peer) => Ok(u.socket.send_to(raw.raw_bytes(), peer).await?),
            },
        }
    }
}

/// Every valid frame in one datagram, in order (junk between them skipped). Pure.
pub fn split_frames(bytes: &[u8]) -> Vec<MAVLinkMessageRaw> {
    let mut r = mavlink::MavlinkReader::new(bytes);
    std::iter::from_fn(|| r.read_any_raw_message::<MavMessage>().ok()).collect()
}

/// A MAVLink 2 frame of `msg` from `header`, signed when `signing` is given.
pub fn encode(
    header: MavHeader,
    msg: &MavMessage,
    signing: Option<&SigningData>,
) -> MAVLinkV2MessageRaw {
    let mut raw = MAVLinkV2MessageRaw::new();
    match signing {
        Some(s) => {
            raw.serialize_message_for_signing(header, msg);
            s.sign_message(&mut raw);
        }
        None => raw.serialize_message(header, msg),
    }
    raw
}

/// Checks one frame's signature (when it has one and there is a key) and decodes it.
pub fn open_frame(
    signing: Option<&SigningData>,
    raw: &MAVLinkMessageRaw,
) -> Result<(Received, MavMessage), Counter> {
    let signed = match (raw, signing) {
        (MAVLinkMessageRaw::V2(v2), Some(s))
            if v2.incompatibility_flags() & mavlink::consts::v2::IFLAG_SIGNED != 0 =>
        {
            if !s.verify_signature(v2) {
                return Err(Counter::MavlinkBadSignature);
            }
            true
        }
        _ => false,
    };
    let version = raw.version();
    let msg = MavMessage::parse(version, raw.message_id(), raw.payload())
        .map_err(|_| Counter::MavlinkBadFrame)?;
    let header = MavHeader {
        system_id: raw.system_id(),
        component_id: raw.component_id(),
        sequence: raw.sequence(),
    };
    Ok((
        Received {
            header,
            version,
            signed,
        },
        msg,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{HEARTBEAT_DATA, TIMESYNC_DATA};

    fn key(k: u8) -> SigningData {
        SigningData::from_config(SigningConfig::new([k; 32], 3, true, false))
    }

    fn hdr(seq: u8) -> MavHeader {
        MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: seq,
        }
    }

    fn ts() -> MavMessage {
        MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: 5,
            target_system: 0,
            target_component: 0,
        })
    }

    fn only(bytes: &[u8]) -> MAVLinkMessageRaw {
        let mut f = split_frames(bytes);
        assert_eq!(f.len(), 1);
        f.remove(0)
    }

    #[test]
    fn a_datagram_splits_into_its_frames_around_junk() {
        let a = encode(hdr(1), &ts(), None);
        let b = encode(
            hdr(2),
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()),
            None,
        );
        let mut d = vec![0x55, 0xFD, 0x00];
        d.extend_from_slice(a.raw_bytes());
        d.extend_from_slice(&[1, 2, 3]);
        d.extend_from_slice(b.raw_bytes());
        let f = split_frames(&d);
        assert_eq!(f.iter().map(|r| r.sequence()).collect::<Vec<_>>(), [1, 2]);
        assert!(split_frames(&[0x55]).is_empty());
    }

    #[test]
    fn signatures_are_checked_with_the_crates_rules() {
        let ours = key(0x42);
        // The sender's key state is its own, as on a real autopilot.
        let px4 = key(0x42);
        let signed = encode(hdr(1), &ts(), Some(&px4));
        let (rx, msg) = open_frame(Some(&ours), &only(signed.raw_bytes())).unwrap();
        assert!(rx.signed && rx.version == MavlinkVersion::V2);
        assert_eq!((rx.header.system_id, msg), (1, ts()));
        // Replayed (same timestamp): refused.
        assert_eq!(
            open_frame(Some(&ours), &only(signed.raw_bytes())).unwrap_err(),
            Counter::MavlinkBadSignature
        );
        // Another key: refused.
        let other = encode(hdr(2), &ts(), Some(&key(0x43)));
        assert_eq!(
            open_frame(Some(&ours), &only(other.raw_bytes())).unwrap_err(),
            Counter::MavlinkBadSignature
        );
        // A signature byte changed in transit: refused.
        let mut bytes = encode(hdr(3), &ts(), Some(&px4)).raw_bytes().to_vec();
        let last = bytes.len() - 1;
        bytes[last] ^= 1;
        assert_eq!(
            open_frame(Some(&ours), &only(&bytes)).unwrap_err(),
            Counter::MavlinkBadSignature
        );
        // Unsigned: opened, and says so; the receiver decides.
        let plain = encode(hdr(4), &ts(), None);
        let (rx, _) = open_frame(Some(&ours), &only(plain.raw_bytes())).unwrap();
        assert!(!rx.signed);
        // Without a key nothing is "signed", whatever the frame carries.
        let (rx, _) =
            open_frame(None, &only(encode(hdr(5), &ts(), Some(&px4)).raw_bytes())).unwrap();
        assert!(!rx.signed);
    }

    #[test]
    fn mavlink_1_frames_say_so() {
        let mut b = Vec::new();
        mavlink::write_v1_msg(&mut b, hdr(9), &ts()).unwrap();
        let (rx, _) = open_frame(Some(&key(1)), &only(&b)).unwrap();
        assert_eq!((rx.version, rx.signed), (MavlinkVersion::V1, false));
    }
}
