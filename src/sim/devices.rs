//! Simulated sensor devices at the byte level, for tests and the worked example without
//! hardware: an ADS1115 behind the [`I2cBus`] trait the daemon's ADC scan talks to, whose
//! four analogue inputs the caller sets ([`SimAds1115::inputs`]), the inverse of a
//! [`LinearCal`] to turn a wanted angle into the counts a potentiometer would give, a
//! TMS sending its line from a shared frame ([`SimTms`]), and a calibration rig
//! ([`SimRig`]) for `tetherloc calibrate --sim` / `check --sim`: sensors whose true
//! calibration differs from the configured one, held at the angles and lengths asked for.
//! Pure: no clock, no files (the inputs are shared with the caller through a mutex, the
//! way a test moves a knob while the daemon reads it).

use crate::config::daemon::AdcConfig;
use crate::estimator::frames::{gimbal_from_tangent, tangent_from_angles};
use crate::sensors::adc::{I2cBus, REG_CONFIG, REG_CONVERSION};
use crate::sensors::calib::{LinearCal, TetherCal};
use crate::sensors::tms::{encode, TmsFrame};
use nalgebra::{UnitQuaternion, Vector3};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

/// The four single-ended inputs of a simulated ADS1115 (counts at the configured PGA).
pub type AdcInputs = Arc<Mutex<[i16; 4]>>;

/// A simulated ADS1115: a config-register write selects the channel (single-ended MUX
/// 4..=7, OS = 1), a pointer write to the conversion register then a two-byte read
/// returns that channel's input, big-endian. Anything else is an I/O error, as the real
/// bus would NACK it.
#[derive(Debug, Clone)]
pub struct SimAds1115 {
    /// The analogue inputs, shared with whoever moves them.
    pub inputs: AdcInputs,
    /// The channel of the last conversion started.
    channel: Option<usize>,
    /// The register pointer.
    pointer: u8,
}

impl SimAds1115 {
    /// A device reading `inputs`.
    pub fn new(inputs: AdcInputs) -> Self {
        Self {
            inputs,
            channel: None,
            pointer: REG_CONFIG,
        }
    }
}

fn nack(what: &str) -> std::io::Error {
    std::io::Error::new(
        std::io::ErrorKind::InvalidInput,
        format!("sim ads1115: {what}"),
    )
}

impl I2cBus for SimAds1115 {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        match bytes {
            [REG_CONFIG, hi, lo] => {
                let w = u16::from_be_bytes([*hi, *lo]);
                let mux = (w >> 12) & 0b111;
                if w & 0x8000 == 0 || mux < 4 {
                    return Err(nack("not a single-shot single-ended conversion"));
                }
                self.channel = Some(usize::from(mux as u8 - 4));
                self.pointer = REG_CONFIG;
                Ok(())
            }
            [REG_CONVERSION] => {
                self.pointer = REG_CONVERSION;
                Ok(())
            }
            _ => Err(nack("unexpected write")),
        }
    }
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<()> {
        let ch = self.channel.ok_or_else(|| nack("no conversion started"))?;
        if self.pointer != REG_CONVERSION || buf.len() != 2 {
            return Err(nack("read of another register"));
        }
        let v = self.inputs.lock().map_err(|_| nack("inputs poisoned"))?[ch];
        buf.copy_from_slice(&v.to_be_bytes());
        Ok(())
    }
}

/// The raw counts at which `cal` reads `angle_rad` (rounded to the nearest count; the
/// inverse of [`LinearCal::apply`]).
pub fn counts_for(cal: &LinearCal, angle_rad: f64) -> f64 {
    ((angle_rad - cal.offset_rad) / cal.rad_per_count).round()
}

/// The frame a simulated TMS sends, shared with whoever moves the winch.
pub type TmsState = Arc<Mutex<TmsFrame>>;

/// A simulated tether management system: each [`SimTms::line`] is the shared frame as
/// one protocol line, with the next sequence number.
#[derive(Debug, Clone)]
pub struct SimTms {
    /// The frame sent (its `seq` is replaced).
    pub state: TmsState,
    /// Sequence number of the next line.
    seq: u32,
}

impl SimTms {
    /// A TMS sending `state`.
    pub fn new(state: TmsState) -> Self {
        Self { state, seq: 0 }
    }

    /// The next line (`$TMS,…*CS\r\n`).
    pub fn line(&mut self) -> String {
        let f = self.state.lock().map(|f| *f).unwrap_or(TmsFrame {
            seq: 0,
            length_counts: 0,
            tension_raw: 0,
            base_angles_raw: None,
        });
        self.seq = self.seq.wrapping_add(1);
        encode(&TmsFrame { seq: self.seq, ..f })
    }
}

/// The raw counts of `value` on a linear map `value = c0 + c1·raw`, rounded.
fn raw_for(c0: f64, c1: f64, value: f64) -> f64 {
    ((value - c0) / c1).round()
}

/// A bench rig of simulated sensors for `calibrate --sim` and `check --sim`: the
/// ADS1115s (by I²C address) and the TMS of the layout the configuration names, whose
/// potentiometers, encoders and load cell have a *true* calibration of their own, the
/// data sheet's with an error (offset +0.05 rad and scale +3 % per angle axis; length
/// zero +250 counts and scale −2 %; load-cell gain +5 %), as a new sensor differs from its
/// data sheet. The truth does not depend on the calibration configured, so a calibration
/// made on the rig is checked on it. The rig holds each sensor at the value asked for
/// ([`SimRig::hold`]) or at a whole tether pose ([`SimRig::pose`]).
#[derive(Debug, Clone)]
pub struct SimRig {
    /// The ADS1115 inputs by 7-bit address.
    pub adcs: BTreeMap<u8, AdcInputs>,
    /// The TMS's frame.
    pub tms: TmsState,
    /// True calibration of each ADC axis: `(address, channel, map)`, by axis name.
    adc_axes: BTreeMap<&'static str, (u8, usize, LinearCal)>,
    /// True calibration of the TMS base encoders (when not on the ADC).
    tms_axes: Option<(LinearCal, LinearCal)>,
    /// True length encoder and load cell.
    tether: TetherCal,
}

/// The data sheet's map with the rig's error: offset +0.05 rad, slope +3 %.
fn with_error(axis: &'static str, offset_rad: f64, rad_per_count: f64) -> LinearCal {
    LinearCal {
        axis,
        offset_rad: offset_rad + 0.05,
        rad_per_count: rad_per_count * 1.03,
        min_counts: f64::NEG_INFINITY,
        max_counts: f64::INFINITY,
    }
}

/// A 300° potentiometer on 3.3 V read at ±4.096 V: 26 400 counts, centred at 13 200
/// (the shipped `[adc.gimbal_a]`), with the rig's error.
fn true_pot(axis: &'static str) -> LinearCal {
    let k = 300f64.to_radians() / 26_400.0;
    with_error(axis, -13_200.0 * k, k)
}

/// A 16-bit encoder, zero at count 0 (the shipped `[tms.alpha_o]`), with the rig's error.
fn true_encoder(axis: &'static str) -> LinearCal {
    with_error(axis, 0.0, std::f64::consts::TAU / 65_536.0)
}

impl SimRig {
    /// The rig for the layout `adc` describes (which axes on which address and channel;
    /// the base encoders on the TMS line unless `[adc.alpha_o]` is mapped), every angle
    /// at 0 rad and the tether at 1 m.
    pub fn new(adc: &AdcConfig) -> Self {
        let mut adcs = BTreeMap::new();
        let mut adc_axes = BTreeMap::new();
        for (ch, cal) in &adc.scan.axes {
            let base = matches!(cal.axis, "alpha_o" | "beta_o");
            let addr = match adc.base_address {
                Some(b) if base => b,
                _ => adc.address,
            };
            adcs.entry(addr)
                .or_insert_with(|| Arc::new(Mutex::new([0i16; 4])));
            adc_axes.insert(cal.axis, (addr, usize::from(*ch), true_pot(cal.axis)));
        }
        let on_adc = adc_axes.contains_key("alpha_o");
        let tether = TetherCal {
            length_zero_counts: 250.0,
            counts_per_m: 1000.0 * 0.98,
            length_range_m: (0.0, f64::INFINITY),
            tension_coeffs: [0.0, 0.01 * 1.05, 0.0],
            tension_raw_range: (f64::NEG_INFINITY, f64::INFINITY),
        };
        let rig = Self {
            adcs,
            tms: Arc::new(Mutex::new(TmsFrame {
                seq: 0,
                length_counts: 0,
                tension_raw: 0,
                base_angles_raw: (!on_adc).then_some((0, 0)),
            })),
            adc_axes,
            tms_axes: (!on_adc).then(|| (true_encoder("alpha_o"), true_encoder("beta_o"))),
            tether,
        };
        for what in ["gimbal_a", "gimbal_b", "alpha_o", "beta_o"] {
            rig.hold(what, 0.0);
        }
        rig.hold("length", 1.0);
        rig
    }

    /// Holds sensor `what` (`gimbal_a`, `gimbal_b`, `alpha_o`, `beta_o` in rad,
    /// `length` in m, `tension` in N) at `value`; `false` if the rig has no such sensor.
    pub fn hold(&self, what: &str, value: f64) -> bool {
        if let Some((addr, ch, cal)) = self.adc_axes.get(what) {
            let raw = raw_for(cal.offset_rad, cal.rad_per_count, value);
            if let Some(Ok(mut i)) = self.adcs.get(addr).map(|a| a.lock()) {
                i[*ch] = raw.clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16;
            }
            return true;
        }
        let Ok(mut f) = self.tms.lock() else {
            return false;
        };
        let t = &self.tether;
        let angle = |cal: &LinearCal| raw_for(cal.offset_rad, cal.rad_per_count, value) as i32;
        match (what, &self.tms_axes, &mut f.base_angles_raw) {
            ("alpha_o", Some((a, _)), Some(raw)) => raw.0 = angle(a),
            ("beta_o", Some((_, b)), Some(raw)) => raw.1 = angle(b),
            ("length", ..) => {
                f.length_counts = (t.length_zero_counts + t.counts_per_m * value).round() as i64
            }
            ("tension", ..) => {
                // The load cell's inverse on its rising branch (c2 is small).
                let [c0, c1, c2] = t.tension_coeffs;
                let raw = if c2 == 0.0 {
                    (value - c0) / c1
                } else {
                    (-c1 + (c1 * c1 - 4.0 * c2 * (c0 - value)).sqrt()) / (2.0 * c2)
                };
                f.tension_raw = raw.round() as i32;
            }
            _ => return false,
        }
        true
    }

    /// Holds a whole tether pose: base angles, length, the drone-side elevation
    /// `beta_d_rad` as the gimbal of a drone with attitude `q_body_to_base` sees it, and
    /// the tension a hanging tether of `weight_n` (μ·g·L) has at the base for those
    /// angles (`H = T cos βo`, `tan βd − tan βo = W/H`, paper section III-A).
    pub fn pose(
        &self,
        alpha_o_rad: f64,
        beta_o_rad: f64,
        beta_d_rad: f64,
        length_m: f64,
        weight_n: f64,
        q_body_to_base: &UnitQuaternion<f64>,
    ) {
        let t: Vector3<f64> = tangent_from_angles(alpha_o_rad, beta_d_rad);
        let (a, b) = gimbal_from_tangent(&t, q_body_to_base);
        self.hold("gimbal_a", a);
        self.hold("gimbal_b", b);
        self.hold("alpha_o", alpha_o_rad);
        self.hold("beta_o", beta_o_rad);
        self.hold("length", length_m);
        let d = beta_d_rad.tan() - beta_o_rad.tan();
        self.hold("tension", weight_n / (d * beta_o_rad.cos()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensors::adc::read_channel;

    #[test]
    fn the_simulated_chip_answers_the_daemon_scan_per_channel() {
        let inputs: AdcInputs = Arc::new(Mutex::new([10, -20, 300, 4000]));
        let mut dev = SimAds1115::new(inputs.clone());
        for (ch, want) in [(0u8, 10i16), (3, 4000), (1, -20), (2, 300)] {
            let got = read_channel(&mut dev, ch, 4.096, 860, &mut |_| {}).unwrap();
            assert_eq!(got, want, "channel {ch}");
        }
        inputs.lock().unwrap()[2] = -7;
        assert_eq!(
            read_channel(&mut dev, 2, 4.096, 860, &mut |_| {}).unwrap(),
            -7
        );
        // A read without a conversion pointer is refused, as the chip would NACK it.
        let mut fresh = SimAds1115::new(inputs);
        assert!(fresh.read(&mut [0, 0]).is_err());
        assert!(fresh.write(&[0x02, 0, 0]).is_err());
    }

    #[test]
    fn counts_for_inverts_the_calibration() {
        let cal = LinearCal {
            axis: "alpha_o",
            offset_rad: -2.618,
            rad_per_count: 1.9833e-4,
            min_counts: 0.0,
            max_counts: 26_400.0,
        };
        let c = counts_for(&cal, 0.3);
        assert!((cal.apply(c).unwrap() - 0.3).abs() <= cal.rad_per_count / 2.0);
    }

    #[test]
    fn the_rig_holds_each_sensor_on_its_true_calibration_not_the_configured_one() {
        let cfg = crate::config::Config::default().daemon;
        let rig = SimRig::new(&cfg.adc);
        assert!(rig.hold("gimbal_a", 0.2));
        let counts = f64::from(rig.adcs[&0x48].lock().unwrap()[0]);
        let nominal = cfg.adc.scan.axes[0].1;
        // The configured map reads it wrong by the rig's error...
        let wrong = nominal.apply(counts).unwrap();
        assert!((wrong - 0.2).abs() > 0.03, "{wrong}");
        // ...the true one reads it right.
        let truth = true_pot("gimbal_a");
        assert!((truth.apply(counts).unwrap() - 0.2).abs() <= truth.rad_per_count);
        assert!(rig.hold("length", 4.284) && rig.hold("tension", 3.5) && rig.hold("beta_o", 0.8));
        let mut tms = SimTms::new(rig.tms.clone());
        let (f, _) = crate::sensors::tms::decode(tms.line().as_bytes())
            .unwrap()
            .unwrap();
        assert_eq!(f.seq, 1);
        assert_eq!(f.length_counts, (250.0 + 980.0 * 4.284f64).round() as i64);
        assert_eq!(f.tension_raw, (3.5 / 0.0105f64).round() as i32);
        assert!(f.base_angles_raw.is_some());
        assert!(!rig.hold("nonsense", 1.0));
    }
}
