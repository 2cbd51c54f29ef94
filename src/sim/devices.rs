//! Simulated sensor devices at the byte level, for tests and the worked example without
//! hardware: an ADS1115 behind the [`I2cBus`] trait the daemon's ADC scan talks to, whose
//! four analogue inputs the caller sets ([`SimAds1115::inputs`]), and the inverse of a
//! [`LinearCal`] to turn a wanted angle into the counts a potentiometer would give.
//! Pure: no clock, no files (the inputs are shared with the caller through a mutex, the
//! way a test moves a knob while the daemon reads it).

use crate::sensors::adc::{I2cBus, REG_CONFIG, REG_CONVERSION};
use crate::sensors::calib::LinearCal;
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
}
