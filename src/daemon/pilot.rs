//! What the pilot is told in the ground station (STATUSTEXT, sent by the MAVLink link):
//! that tetherloc started, that estimates flow, that they stopped and why (stale sensor,
//! slack tether, impossible angles, a check holding them back, no tether data, the link
//! to the autopilot), that they resumed, and that the covariance is being grown. A pure
//! state machine: the link feeds it estimates, rejection reasons and send results with
//! their times and asks [`Pilot::poll`] what to say; a notice counts as said only once
//! [`Pilot::said`] confirms it went out, so nothing is lost while the link is down. Each
//! kind of notice (start, flowing, stopped for one reason, resumed, one grown check) is
//! said at most once per interval; the state said last is said again when it changed in
//! between.

use crate::estimator::assembly::Counter;
use std::collections::BTreeMap;

/// STATUSTEXT's text field: at most this many bytes in one message.
pub const MAX_TEXT_BYTES: usize = 50;

/// Consecutive estimates a check must grow before the pilot hears of it (a third of a
/// second at 30 Hz): the checks fire on single samples in normal flight (about 10 % of
/// the simulator's estimates), which is not worth a warning.
pub const GROWN_RUN: u32 = 10;

/// How urgent a notice is (MAVLink's MAV_SEVERITY of the same name).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Severity {
    /// Position aiding lost: the pilot must act (MAV_SEVERITY_CRITICAL).
    Critical,
    /// Estimates usable, with less confidence (MAV_SEVERITY_WARNING).
    Warning,
    /// Back to normal (MAV_SEVERITY_NOTICE).
    Notice,
    /// Informational (MAV_SEVERITY_INFO).
    Info,
}

/// One message for the ground station.
#[derive(Debug, Clone, PartialEq)]
pub struct Notice {
    /// Its urgency.
    pub severity: Severity,
    /// The text, at most [`MAX_TEXT_BYTES`] bytes.
    pub text: String,
    /// What it says (the rate limit's key).
    kind: Kind,
}

/// Why no estimate reaches the autopilot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Reason {
    /// No reading at all since the last estimate (the TMS stream is silent).
    NoData,
    /// Samples arrive but are refused, for this reason (the newest one).
    Rejected(Counter),
    /// Estimates are made but cannot be sent to the autopilot.
    Link,
}

impl Reason {
    /// Words for the pilot.
    fn words(&self) -> String {
        use Counter::*;
        match self {
            Reason::NoData => "no tether data".into(),
            Reason::Link => "link to autopilot".into(),
            Reason::Rejected(c) => match c {
                StaleBase | StaleGimbal | StaleAttitude | NoDroneAngle => {
                    format!("stale sensor ({c})")
                }
                Slack => "slack tether".into(),
                Impossible => "impossible angles".into(),
                NonPlanar => "tether not planar".into(),
                HeldOverTension | HeldTension | HeldPlane | HeldMotion | HeldUnderTension => {
                    format!("held ({c})")
                }
                _ => c.as_str().into(),
            },
        }
    }
}

/// The state the pilot knows of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum State {
    /// Nothing said about the estimates yet.
    Unknown,
    /// Estimates reach the autopilot.
    Flowing,
    /// They do not, for this reason.
    Stopped(Reason),
}

/// What a notice says: the rate limit's key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Kind {
    Start,
    State(State),
    Resumed,
    LinkBack,
    Grown(Counter),
}

/// The state machine (module docs). Times are seconds on the daemon clock.
#[derive(Debug, Clone)]
pub struct Pilot {
    /// At most one notice of a kind per this interval (s).
    interval_s: f64,
    /// Longer than this without an estimate (or a successful send) is a stop (s).
    stop_after_s: f64,
    /// What the start notice says after "tetherloc started".
    start_detail: String,
    /// When it started.
    start_s: f64,
    /// Whether the start notice went out.
    start_said: bool,
    /// The newest estimate.
    last_estimate_s: Option<f64>,
    /// The newest rejection, and when.
    last_rejection: Option<(Counter, f64)>,
    /// Since when sends fail (`None`: the last one went out).
    link_down_since: Option<f64>,
    /// A link outage longer than a stop that ended before anything could be said about
    /// it (nothing goes out while the link is down): its length (s), said once back.
    link_gap_unsaid_s: Option<f64>,
    /// Grown checks not yet said, with the newest time each was seen.
    grown: BTreeMap<Counter, f64>,
    /// How many consecutive estimates each check has grown.
    runs: BTreeMap<Counter, u32>,
    /// The state said last.
    announced: State,
    /// When the stop said last began (for "resumed after").
    stopped_since_s: f64,
    /// When each kind was said last.
    said_at: BTreeMap<Kind, f64>,
}

impl Pilot {
    /// A machine started at `start_s`: notices of a kind at most every `interval_s`, a
    /// stop after `stop_after_s` without estimates; `start_detail` ends the start notice
    /// (e.g. "GP on").
    pub fn new(start_s: f64, interval_s: f64, stop_after_s: f64, start_detail: &str) -> Self {
        Self {
            interval_s,
            stop_after_s,
            start_detail: start_detail.to_string(),
            start_s,
            start_said: false,
            last_estimate_s: None,
            last_rejection: None,
            link_down_since: None,
            link_gap_unsaid_s: None,
            grown: BTreeMap::new(),
            runs: BTreeMap::new(),
            announced: State::Unknown,
            stopped_since_s: start_s,
            said_at: BTreeMap::new(),
        }
    }

    /// An estimate was made at `t_s`, with the checks that grew its covariance (a check
    /// is worth a notice after [`GROWN_RUN`] estimates in a row).
    pub fn estimate(&mut self, t_s: f64, grown: &[Counter]) {
        self.last_estimate_s = Some(t_s);
        self.runs.retain(|c, _| grown.contains(c));
        for c in grown {
            let run = self.runs.entry(*c).or_insert(0);
            *run += 1;
            if *run >= GROWN_RUN {
                self.grown.insert(*c, t_s);
            }
        }
    }

    /// A sample was refused at `t_s` for `reason`.
    pub fn rejected(&mut self, reason: Counter, t_s: f64) {
        self.last_rejection = Some((reason, t_s));
    }

    /// A message to the autopilot went out (`true`) or could not (`false`) at `t_s`.
    pub fn sent(&mut self, ok: bool, t_s: f64) {
        if ok {
            if let Some(since) = self.link_down_since.take() {
                if t_s - since > self.stop_after_s
                    && !matches!(self.announced, State::Stopped(Reason::Link))
                {
                    self.link_gap_unsaid_s = Some(t_s - since);
                }
            }
        } else if self.link_down_since.is_none() {
            self.link_down_since = Some(t_s);
        }
    }

    /// The state at `now_s`.
    fn state(&self, now_s: f64) -> State {
        let estimating = self
            .last_estimate_s
            .is_some_and(|t| now_s - t <= self.stop_after_s);
        let link_ok = self
            .link_down_since
            .is_none_or(|t| now_s - t <= self.stop_after_s);
        match (estimating, link_ok) {
            (true, true) => State::Flowing,
            (true, false) => State::Stopped(Reason::Link),
            (false, _) => {
                let since = self.last_estimate_s.unwrap_or(f64::NEG_INFINITY);
                match self.last_rejection {
                    Some((c, t)) if t >= since => State::Stopped(Reason::Rejected(c)),
                    // Before the first estimate, sources get an interval to come up.
                    _ if self.last_estimate_s.is_none()
                        && now_s - self.start_s <= self.interval_s.max(self.stop_after_s) =>
                    {
                        State::Unknown
                    }
                    _ => State::Stopped(Reason::NoData),
                }
            }
        }
    }

    /// Whether a notice of `kind` may go out at `now_s`.
    fn allowed(&self, kind: Kind, now_s: f64) -> bool {
        self.interval_s > 0.0
            && self
                .said_at
                .get(&kind)
                .is_none_or(|t| now_s - t >= self.interval_s)
    }

    /// The next notice due at `now_s`, if any (not marked said: see [`Pilot::said`]).
    pub fn poll(&self, now_s: f64) -> Option<Notice> {
        if self.interval_s <= 0.0 {
            return None;
        }
        if !self.start_said {
            return Some(notice(
                Severity::Info,
                format!("tetherloc started, {}", self.start_detail),
                Kind::Start,
            ));
        }
        let state = self.state(now_s);
        if state != self.announced && state != State::Unknown {
            let n = match state {
                State::Flowing if matches!(self.announced, State::Stopped(_)) => notice(
                    Severity::Notice,
                    format!(
                        "tetherloc resumed after {:.1} s",
                        (now_s - self.stopped_since_s).max(0.0)
                    ),
                    Kind::Resumed,
                ),
                State::Flowing => notice(
                    Severity::Info,
                    "tetherloc: estimates flowing".into(),
                    Kind::State(state),
                ),
                State::Stopped(r) => notice(
                    Severity::Critical,
                    format!("tetherloc stopped: {}", r.words()),
                    Kind::State(state),
                ),
                State::Unknown => unreachable!("excluded above"),
            };
            if self.allowed(n.kind, now_s) {
                return Some(n);
            }
        }
        if let (State::Flowing, Some(gap_s)) = (state, self.link_gap_unsaid_s) {
            if self.allowed(Kind::LinkBack, now_s) {
                return Some(notice(
                    Severity::Notice,
                    format!("tetherloc link to autopilot back after {gap_s:.1} s"),
                    Kind::LinkBack,
                ));
            }
        }
        // Grown covariance, only while the estimates flow (a stop says more).
        if state == State::Flowing {
            for (&c, &t) in &self.grown {
                let k = Kind::Grown(c);
                if now_s - t <= self.interval_s && self.allowed(k, now_s) {
                    return Some(notice(
                        Severity::Warning,
                        format!("tetherloc covariance grown: {c}"),
                        k,
                    ));
                }
            }
        }
        None
    }

    /// `n` (from [`Pilot::poll`]) went out at `now_s`.
    pub fn said(&mut self, n: &Notice, now_s: f64) {
        self.said_at.insert(n.kind, now_s);
        match n.kind {
            Kind::Start => self.start_said = true,
            Kind::State(s) => {
                if matches!(s, State::Stopped(_)) && !matches!(self.announced, State::Stopped(_)) {
                    self.stopped_since_s = self.stop_began(now_s);
                }
                self.announced = s;
            }
            Kind::Resumed => self.announced = State::Flowing,
            Kind::LinkBack => self.link_gap_unsaid_s = None,
            Kind::Grown(c) => {
                self.grown.remove(&c);
            }
        }
    }

    /// When the current stop began: the last estimate (or the link's failure, or start).
    fn stop_began(&self, now_s: f64) -> f64 {
        match self.state(now_s) {
            State::Stopped(Reason::Link) => self.link_down_since.unwrap_or(now_s),
            _ => self.last_estimate_s.unwrap_or(self.start_s),
        }
    }
}

/// A notice with its text cut to [`MAX_TEXT_BYTES`] on a character boundary.
fn notice(severity: Severity, mut text: String, kind: Kind) -> Notice {
    if text.len() > MAX_TEXT_BYTES {
        let mut end = MAX_TEXT_BYTES;
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        text.truncate(end);
    }
    Notice {
        severity,
        text,
        kind,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Feeds and polls every 0.1 s from `from_s` to `to_s`, saying every notice at once;
    /// the notices with their times.
    fn run(
        p: &mut Pilot,
        from_s: f64,
        to_s: f64,
        mut feed: impl FnMut(&mut Pilot, f64),
    ) -> Vec<(f64, Notice)> {
        let mut out = vec![];
        for k in (from_s * 10.0).round() as u32..=(to_s * 10.0).round() as u32 {
            let t = k as f64 / 10.0;
            feed(p, t);
            while let Some(n) = p.poll(t) {
                p.said(&n, t);
                out.push((t, n));
            }
        }
        out
    }

    fn texts(v: &[(f64, Notice)]) -> Vec<String> {
        v.iter()
            .map(|(t, n)| format!("{t:.1} {:?} {}", n.severity, n.text))
            .collect()
    }

    #[test]
    fn start_flow_stop_with_the_reason_and_resume() {
        let mut p = Pilot::new(0.0, 5.0, 0.4, "GP off");
        // Estimates from 1 s to 3 s; slack from 3 s to 6 s; estimates again from 6 s.
        let out = run(&mut p, 0.0, 8.0, |p, t| {
            if (1.0..3.0).contains(&t) || t >= 6.0 {
                p.estimate(t, &[]);
            } else if t >= 3.0 {
                p.rejected(Counter::Slack, t);
            }
            p.sent(true, t);
        });
        assert_eq!(
            texts(&out),
            [
                "0.0 Info tetherloc started, GP off",
                "1.0 Info tetherloc: estimates flowing",
                "3.4 Critical tetherloc stopped: slack tether",
                "6.0 Notice tetherloc resumed after 3.1 s",
            ]
        );
    }

    #[test]
    fn a_silent_source_is_no_tether_data_and_every_reason_has_words() {
        let mut p = Pilot::new(0.0, 5.0, 0.4, "GP on");
        let out = run(&mut p, 0.0, 3.0, |p, t| {
            if t < 1.0 {
                p.estimate(t, &[]);
            }
            p.sent(true, t);
        });
        assert_eq!(
            out.last().unwrap().1.text,
            "tetherloc stopped: no tether data"
        );
        assert_eq!(out.last().unwrap().1.severity, Severity::Critical);
        for (c, words) in [
            (Counter::StaleGimbal, "stale sensor (stale_gimbal)"),
            (Counter::Impossible, "impossible angles"),
            (Counter::HeldTension, "held (held_tension)"),
            (Counter::BadLength, "bad_length"),
        ] {
            assert_eq!(Reason::Rejected(c).words(), words);
        }
    }

    #[test]
    fn flapping_says_each_kind_at_most_once_per_interval_and_ends_on_the_truth() {
        let mut p = Pilot::new(0.0, 5.0, 0.4, "GP off");
        // Estimates for 0.5 s of every 1.5 s until 12 s, then steady.
        let out = run(&mut p, 0.0, 20.0, |p, t| {
            if t >= 12.0 || (t % 1.5) < 0.5 {
                p.estimate(t, &[]);
            } else {
                p.rejected(Counter::StaleBase, t);
            }
            p.sent(true, t);
        });
        let mut last: BTreeMap<String, f64> = BTreeMap::new();
        for (t, n) in &out {
            let key = n.text.split(" after ").next().unwrap().to_string();
            if let Some(prev) = last.insert(key.clone(), *t) {
                assert!(
                    t - prev >= 5.0 - 1e-9,
                    "{key} at {prev} and {t}: {:#?}",
                    texts(&out)
                );
            }
        }
        assert!(out.len() <= 1 + 2 * 3 + 2, "{:#?}", texts(&out));
        // The last thing said is the truth: flowing again.
        assert!(
            out.last().unwrap().1.text.starts_with("tetherloc resumed"),
            "{:#?}",
            texts(&out)
        );
    }

    #[test]
    fn nothing_is_lost_while_the_link_is_down_and_the_link_is_a_reason() {
        let mut p = Pilot::new(0.0, 5.0, 0.4, "GP off");
        // The start notice waits until it is confirmed sent.
        assert!(p.poll(0.0).is_some());
        assert!(p.poll(1.0).unwrap().text.contains("started"));
        let n = p.poll(1.0).unwrap();
        p.said(&n, 1.0);
        // Estimates flow, then every send fails from 2 s.
        let out = run(&mut p, 1.1, 4.0, |p, t| {
            p.estimate(t, &[]);
            p.sent(t < 2.0, t);
        });
        assert_eq!(
            texts(&out)[1..],
            ["2.5 Critical tetherloc stopped: link to autopilot"]
        );
        let out = run(&mut p, 4.1, 5.0, |p, t| {
            p.estimate(t, &[]);
            p.sent(true, t);
        });
        assert_eq!(texts(&out), ["4.1 Notice tetherloc resumed after 2.1 s"]);
    }

    #[test]
    fn a_link_outage_nobody_could_hear_of_is_said_when_the_link_is_back() {
        let mut p = Pilot::new(0.0, 5.0, 0.4, "GP off");
        // Estimates all along; sends fail from 2 s to 4 s, and so does every notice then.
        let mut out = vec![];
        for k in 0..=60 {
            let t = k as f64 / 10.0;
            let up = !(2.0..4.0).contains(&t);
            p.estimate(t, &[]);
            p.sent(up, t);
            while let Some(n) = p.poll(t) {
                if !up {
                    break;
                }
                p.said(&n, t);
                out.push((t, n));
            }
        }
        assert_eq!(
            texts(&out),
            [
                "0.0 Info tetherloc started, GP off",
                "0.0 Info tetherloc: estimates flowing",
                "4.0 Notice tetherloc link to autopilot back after 2.0 s",
            ]
        );
    }

    #[test]
    fn grown_covariance_is_a_warning_rate_limited_per_check_and_zero_turns_it_all_off() {
        let mut p = Pilot::new(0.0, 5.0, 0.4, "GP off");
        let out = run(&mut p, 0.0, 10.9, |p, t| {
            p.estimate(t, &[Counter::InflatedPlane]);
            p.sent(true, t);
        });
        let grown: Vec<f64> = out
            .iter()
            .filter(|(_, n)| n.severity == Severity::Warning)
            .map(|(t, n)| {
                assert_eq!(n.text, "tetherloc covariance grown: inflated_plane");
                *t
            })
            .collect();
        assert_eq!(grown, [0.9, 5.9, 10.9], "{:#?}", texts(&out));
        // A check that grows single estimates (nine in a row at most) is not said.
        let mut p = Pilot::new(0.0, 5.0, 0.4, "GP off");
        let out = run(&mut p, 0.0, 10.9, |p, t| {
            let k = (t * 10.0).round() as u32;
            let g: &[Counter] = if k % 10 == 9 {
                &[]
            } else {
                &[Counter::InflatedPlane]
            };
            p.estimate(t, g);
            p.sent(true, t);
        });
        assert!(
            out.iter().all(|(_, n)| n.severity != Severity::Warning),
            "{:#?}",
            texts(&out)
        );
        let mut off = Pilot::new(0.0, 0.0, 0.4, "GP off");
        assert!(run(&mut off, 0.0, 3.0, |p, t| p.rejected(Counter::Slack, t)).is_empty());
    }

    #[test]
    fn texts_fit_one_statustext() {
        let n = notice(Severity::Info, "é".repeat(40), Kind::Start);
        assert!(n.text.len() <= MAX_TEXT_BYTES && n.text.chars().all(|c| c == 'é'));
        assert_eq!(n.text.len(), 50);
    }
}
