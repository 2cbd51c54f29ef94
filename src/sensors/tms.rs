//! The tether management system's (TMS) line protocol: raw length-encoder counts, load-cell
//! tension and (optionally) the base angle encoders, one ASCII line per measurement, over a
//! serial port or UDP. The decoder is pure over bytes (`Ok(None)` = need more); the async
//! reader in `daemon::sources` owns the buffer.
//!
//! # Protocol (version 1)
//!
//! ```text
//! $TMS,<seq>,<length_counts>,<tension_raw>,<alpha_raw>,<beta_raw>*<CS>\r\n
//! ```
//!
//! * ASCII, one frame per line, terminated by `\n` (a preceding `\r` is ignored); at most
//!   [`MAX_LINE`] bytes including the terminator.
//! * `seq`: unsigned 32-bit frame counter, wrapping; a jump shows dropped frames.
//! * `length_counts`: signed 64-bit length-encoder count (calibrated by `[tms]`
//!   `length_zero_counts` / `counts_per_m`).
//! * `tension_raw`: signed 32-bit load-cell reading (calibrated by the quadratic
//!   `[tms] tension_coeffs`).
//! * `alpha_raw`, `beta_raw`: signed 32-bit base azimuth / elevation encoder counts
//!   (calibrated per axis, `[tms.alpha_o]`, `[tms.beta_o]`). Both empty when the base
//!   angles are read elsewhere (ADS1115).
//! * `CS`: two hexadecimal digits (either case), the XOR of every byte strictly between
//!   `$` and `*` (NMEA 0183 style).
//!
//! Example: `$TMS,42,4384,1000,8870,4205*6E` (see the unit tests for how `CS` is formed).
//!
//! Over UDP each datagram carries one or more complete lines.

/// Longest accepted line, terminator included (bytes).
pub const MAX_LINE: usize = 128;

/// One decoded TMS frame (raw, uncalibrated values).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TmsFrame {
    /// Frame counter (wrapping).
    pub seq: u32,
    /// Length encoder (counts).
    pub length_counts: i64,
    /// Load cell (raw units).
    pub tension_raw: i32,
    /// Base angle encoders `(alpha_o, beta_o)` (counts), if the TMS carries them.
    pub base_angles_raw: Option<(i32, i32)>,
}

/// Why a line was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TmsErrorKind {
    /// The checksum does not match the content.
    #[error("checksum mismatch")]
    BadChecksum,
    /// No newline within [`MAX_LINE`] bytes.
    #[error("line longer than {MAX_LINE} bytes")]
    Overlong,
    /// Anything else: wrong prefix, field count or number syntax.
    #[error("malformed line: {0}")]
    Malformed(&'static str),
}

impl TmsErrorKind {
    /// Counter name.
    pub fn reason(&self) -> &'static str {
        match self {
            TmsErrorKind::BadChecksum => "tms_bad_checksum",
            TmsErrorKind::Overlong => "tms_overlong",
            TmsErrorKind::Malformed(_) => "tms_malformed",
        }
    }
}

/// A refused line and how many bytes to drop to get past it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{kind}")]
pub struct TmsError {
    /// What is wrong.
    pub kind: TmsErrorKind,
    /// Bytes of the buffer the bad line occupies (drop them and decode on).
    pub consumed: usize,
}

/// Decodes the first line of `buf`: `Ok(None)` when no complete line is there yet,
/// `Ok(Some((frame, consumed)))`, or an error saying how many bytes to skip.
pub fn decode(buf: &[u8]) -> Result<Option<(TmsFrame, usize)>, TmsError> {
    let window = &buf[..buf.len().min(MAX_LINE)];
    let Some(nl) = window.iter().position(|&b| b == b'\n') else {
        if buf.len() >= MAX_LINE {
            // Skip up to the next newline if one is buffered, else all we have.
            let consumed = buf
                .iter()
                .position(|&b| b == b'\n')
                .map_or(buf.len(), |i| i + 1);
            return Err(TmsError {
                kind: TmsErrorKind::Overlong,
                consumed,
            });
        }
        return Ok(None);
    };
    let consumed = nl + 1;
    let line = &buf[..nl];
    let line = line.strip_suffix(b"\r").unwrap_or(line);
    parse_line(line)
        .map(|f| Some((f, consumed)))
        .map_err(|kind| TmsError { kind, consumed })
}

/// XOR checksum of a frame body (the bytes between `$` and `*`).
pub fn checksum(body: &[u8]) -> u8 {
    body.iter().fold(0u8, |a, b| a ^ b)
}

/// Formats a frame as a complete line (used by tests, the benchmark and TMS simulators).
pub fn encode(f: &TmsFrame) -> String {
    let angles = match f.base_angles_raw {
        Some((a, b)) => format!("{a},{b}"),
        None => ",".to_string(),
    };
    let body = format!(
        "TMS,{},{},{},{}",
        f.seq, f.length_counts, f.tension_raw, angles
    );
    format!("${body}*{:02X}\r\n", checksum(body.as_bytes()))
}

fn parse_line(line: &[u8]) -> Result<TmsFrame, TmsErrorKind> {
    use TmsErrorKind::Malformed;
    let rest = line.strip_prefix(b"$").ok_or(Malformed("missing `$`"))?;
    let star = rest
        .iter()
        .rposition(|&b| b == b'*')
        .ok_or(Malformed("missing `*`"))?;
    let (body, cs) = (&rest[..star], &rest[star + 1..]);
    if cs.len() != 2 {
        return Err(Malformed("checksum is not two hex digits"));
    }
    let cs = std::str::from_utf8(cs)
        .ok()
        .and_then(|s| u8::from_str_radix(s, 16).ok())
        .ok_or(Malformed("checksum is not two hex digits"))?;
    if checksum(body) != cs {
        return Err(TmsErrorKind::BadChecksum);
    }
    let body = std::str::from_utf8(body).map_err(|_| Malformed("not ASCII"))?;
    let mut fields = body.split(',');
    if fields.next() != Some("TMS") {
        return Err(Malformed("not a TMS frame"));
    }
    let mut next = || fields.next().ok_or(Malformed("too few fields"));
    let seq = next()?.parse().map_err(|_| Malformed("bad seq"))?;
    let length_counts = next()?
        .parse()
        .map_err(|_| Malformed("bad length_counts"))?;
    let tension_raw = next()?.parse().map_err(|_| Malformed("bad tension_raw"))?;
    let (a, b) = (next()?, next()?);
    let base_angles_raw = match (a.is_empty(), b.is_empty()) {
        (true, true) => None,
        (false, false) => Some((
            a.parse().map_err(|_| Malformed("bad alpha_raw"))?,
            b.parse().map_err(|_| Malformed("bad beta_raw"))?,
        )),
        _ => return Err(Malformed("only one base angle present")),
    };
    if fields.next().is_some() {
        return Err(Malformed("too many fields"));
    }
    Ok(TmsFrame {
        seq,
        length_counts,
        tension_raw,
        base_angles_raw,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const F: TmsFrame = TmsFrame {
        seq: 42,
        length_counts: 4384,
        tension_raw: 1000,
        base_angles_raw: Some((8870, 4205)),
    };

    #[test]
    fn round_trip_and_documented_example() {
        let line = encode(&F);
        assert_eq!(line, "$TMS,42,4384,1000,8870,4205*6E\r\n");
        assert_eq!(decode(line.as_bytes()), Ok(Some((F, line.len()))));
        let bare = TmsFrame {
            base_angles_raw: None,
            ..F
        };
        let l2 = encode(&bare);
        assert_eq!(decode(l2.as_bytes()).unwrap().unwrap().0, bare);
    }

    #[test]
    fn partial_line_needs_more() {
        let line = encode(&F);
        for cut in 0..line.len() - 1 {
            assert_eq!(decode(&line.as_bytes()[..cut]), Ok(None), "cut {cut}");
        }
    }

    #[test]
    fn errors_say_what_and_how_much_to_skip() {
        let e = decode(b"$TMS,42,4384,1000,8870,4205*6F\nxx").unwrap_err();
        assert_eq!((e.kind, e.consumed), (TmsErrorKind::BadChecksum, 31));
        let e = decode(b"garbage\n").unwrap_err();
        assert_eq!(e.kind.reason(), "tms_malformed");
        let body = "TMS,1,2,3,4";
        let l = format!("${body}*{:02X}\n", checksum(body.as_bytes()));
        assert_eq!(
            decode(l.as_bytes()).unwrap_err().kind.reason(),
            "tms_malformed"
        );
        let long = vec![b'x'; MAX_LINE + 5];
        let e = decode(&long).unwrap_err();
        assert_eq!((e.kind, e.consumed), (TmsErrorKind::Overlong, long.len()));
    }

    #[test]
    fn stream_of_good_and_bad_lines() {
        let mut s = Vec::new();
        s.extend_from_slice(encode(&F).as_bytes());
        s.extend_from_slice(b"$TMS,1,2*00\n\n");
        s.extend_from_slice(encode(&TmsFrame { seq: 43, ..F }).as_bytes());
        let (mut ok, mut bad, mut at) = (0, 0, 0);
        while at < s.len() {
            match decode(&s[at..]) {
                Ok(Some((_, n))) => {
                    ok += 1;
                    at += n
                }
                Ok(None) => break,
                Err(e) => {
                    bad += 1;
                    at += e.consumed
                }
            }
        }
        assert_eq!((ok, bad, at), (2, 2, s.len()));
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic_and_always_progress(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            let mut at = 0;
            let mut steps = 0;
            while at < bytes.len() && steps < 1000 {
                steps += 1;
                match decode(&bytes[at..]) {
                    Ok(Some((_, n))) => { prop_assert!(n > 0); at += n }
                    Ok(None) => { prop_assert!(bytes.len() - at < MAX_LINE); break }
                    Err(e) => { prop_assert!(e.consumed > 0 && e.consumed <= bytes.len() - at); at += e.consumed }
                }
            }
        }

        #[test]
        fn encoded_frames_decode(seq in any::<u32>(), l in any::<i64>(), t in any::<i32>(), a in proptest::option::of(any::<(i32, i32)>())) {
            let f = TmsFrame { seq, length_counts: l, tension_raw: t, base_angles_raw: a };
            let line = encode(&f);
            prop_assert_eq!(decode(line.as_bytes()), Ok(Some((f, line.len()))));
        }
    }
}
