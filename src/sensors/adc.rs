//! The ADS1115 16-bit ADC, reading the potentiometers of the drone's tether gimbal (and,
//! if wired there, the base angles). The register maths is pure ([`config_word`],
//! [`decode_conversion`], [`AdcScan::calibrate`]); the scan talks to any [`I2cBus`], so it
//! is tested without hardware. The Linux i2c-dev device (`open` + `ioctl(I2C_SLAVE)` +
//! `write`/`read`) is `crate::daemon::i2c::I2cDev`.
//!
//! Single-shot conversions: for each mapped channel the config register (0x01) is written
//! with OS=1, the channel's single-ended MUX, the gain (PGA) and the data rate; after one
//! conversion time the conversion register (0x00) is read (big-endian two's complement).

use crate::sensors::calib::{LinearCal, OutOfRange};
use std::time::Duration;

/// Full-scale ranges of the PGA (V), index = register code.
pub const FULL_SCALE_V: [f64; 6] = [6.144, 4.096, 2.048, 1.024, 0.512, 0.256];
/// Data rates (samples/s), index = register code.
pub const RATES_SPS: [u32; 8] = [8, 16, 32, 64, 128, 250, 475, 860];

/// Register pointer: conversion result.
pub const REG_CONVERSION: u8 = 0x00;
/// Register pointer: configuration.
pub const REG_CONFIG: u8 = 0x01;

/// Why an ADC setting is not one the chip has.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AdcSettingError {
    /// Not one of the PGA full-scale ranges.
    #[error("full scale {0} V is not one of 6.144, 4.096, 2.048, 1.024, 0.512, 0.256")]
    Gain(f64),
    /// Not one of the data rates.
    #[error("rate {0} SPS is not one of 8, 16, 32, 64, 128, 250, 475, 860")]
    Rate(u32),
    /// Channel beyond AIN3.
    #[error("channel {0} is not 0..=3")]
    Channel(u8),
}

/// The config register value starting a single-shot conversion of single-ended channel
/// `channel` (0..=3) at full-scale `full_scale_v` and `rate_sps`, comparator disabled.
pub fn config_word(channel: u8, full_scale_v: f64, rate_sps: u32) -> Result<u16, AdcSettingError> {
    if channel > 3 {
        return Err(AdcSettingError::Channel(channel));
    }
    let pga = FULL_SCALE_V
        .iter()
        .position(|&v| v == full_scale_v)
        .ok_or(AdcSettingError::Gain(full_scale_v))? as u16;
    let dr = RATES_SPS
        .iter()
        .position(|&r| r == rate_sps)
        .ok_or(AdcSettingError::Rate(rate_sps))? as u16;
    let os = 1 << 15;
    let mux = (4 + channel as u16) << 12;
    let mode_single = 1 << 8;
    let comp_disable = 0b11;
    Ok(os | mux | pga << 9 | mode_single | dr << 5 | comp_disable)
}

/// The conversion register's two bytes (big-endian) as signed counts.
pub fn decode_conversion(bytes: [u8; 2]) -> i16 {
    i16::from_be_bytes(bytes)
}

/// Time one conversion takes at `rate_sps`, with a 10 % + 100 µs margin.
pub fn conversion_time(rate_sps: u32) -> Duration {
    Duration::from_secs_f64(1.1 / f64::from(rate_sps.max(1)) + 100e-6)
}

/// Which channel feeds which axis, and each axis' calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct AdcScan {
    /// `(channel, calibration)` per axis; the axis name is in the calibration.
    pub axes: Vec<(u8, LinearCal)>,
}

/// Calibrated angles of one scan (rad), by axis name.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AdcAngles {
    /// Drone gimbal angle `a` (rad).
    pub gimbal_a_rad: Option<f64>,
    /// Drone gimbal angle `b` (rad).
    pub gimbal_b_rad: Option<f64>,
    /// Base azimuth (rad), when the base potentiometers are on this ADC.
    pub alpha_o_rad: Option<f64>,
    /// Base elevation (rad).
    pub beta_o_rad: Option<f64>,
}

impl AdcScan {
    /// Raw counts of one scan (same order as `axes`) → calibrated angles.
    pub fn calibrate(&self, counts: &[i16]) -> Result<AdcAngles, OutOfRange> {
        let mut out = AdcAngles::default();
        for ((_, cal), &c) in self.axes.iter().zip(counts) {
            let v = Some(cal.apply(f64::from(c))?);
            match cal.axis {
                "gimbal_a" => out.gimbal_a_rad = v,
                "gimbal_b" => out.gimbal_b_rad = v,
                "alpha_o" => out.alpha_o_rad = v,
                _ => out.beta_o_rad = v,
            }
        }
        Ok(out)
    }
}

/// The byte-level I²C operations the scan needs.
pub trait I2cBus {
    /// Writes bytes to the device.
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<()>;
    /// Reads exactly `buf.len()` bytes from the device.
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<()>;
}

impl<B: I2cBus + ?Sized> I2cBus for Box<B> {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        (**self).write(bytes)
    }
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<()> {
        (**self).read(buf)
    }
}

/// Reads one channel: start the conversion, wait, read the result.
pub fn read_channel(
    bus: &mut dyn I2cBus,
    channel: u8,
    full_scale_v: f64,
    rate_sps: u32,
    sleep: &mut dyn FnMut(Duration),
) -> std::io::Result<i16> {
    let w = config_word(channel, full_scale_v, rate_sps)
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?;
    let [hi, lo] = w.to_be_bytes();
    bus.write(&[REG_CONFIG, hi, lo])?;
    sleep(conversion_time(rate_sps));
    bus.write(&[REG_CONVERSION])?;
    let mut b = [0u8; 2];
    bus.read(&mut b)?;
    Ok(decode_conversion(b))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_word_matches_datasheet() {
        // AIN0, ±4.096 V, 128 SPS, single-shot, comparator off: 0xC383 (datasheet default
        // apart from OS/MUX/PGA/mode).
        assert_eq!(config_word(0, 4.096, 128).unwrap(), 0xC383);
        assert_eq!(config_word(3, 6.144, 860).unwrap(), 0xF1E3);
        assert!(config_word(4, 4.096, 128).is_err());
        assert!(config_word(0, 3.3, 128).is_err());
        assert!(config_word(0, 4.096, 100).is_err());
        assert_eq!(decode_conversion([0x80, 0x00]), i16::MIN);
        assert_eq!(decode_conversion([0x12, 0x34]), 0x1234);
    }

    struct FakeBus {
        writes: Vec<Vec<u8>>,
        reply: [u8; 2],
    }
    impl I2cBus for FakeBus {
        fn write(&mut self, b: &[u8]) -> std::io::Result<()> {
            self.writes.push(b.to_vec());
            Ok(())
        }
        fn read(&mut self, b: &mut [u8]) -> std::io::Result<()> {
            b.copy_from_slice(&self.reply);
            Ok(())
        }
    }

    #[test]
    fn channel_read_sequence_and_calibration() {
        let mut bus = FakeBus {
            writes: vec![],
            reply: 1500i16.to_be_bytes(),
        };
        let mut slept = Duration::ZERO;
        let c = read_channel(&mut bus, 1, 4.096, 860, &mut |d| slept += d).unwrap();
        assert_eq!(c, 1500);
        assert_eq!(bus.writes, vec![vec![0x01, 0xD3, 0xE3], vec![0x00]]);
        assert!(slept > Duration::from_micros(1163));
        let cal = |axis| LinearCal {
            axis,
            offset_rad: -1.0,
            rad_per_count: 1e-3,
            min_counts: 0.0,
            max_counts: 2000.0,
        };
        let scan = AdcScan {
            axes: vec![(0, cal("gimbal_a")), (1, cal("gimbal_b"))],
        };
        let a = scan.calibrate(&[1500, 1000]).unwrap();
        assert!((a.gimbal_a_rad.unwrap() - 0.5).abs() < 1e-12);
        assert!(a.gimbal_b_rad.unwrap().abs() < 1e-12);
        assert_eq!(scan.calibrate(&[1500, -3]).unwrap_err().axis, "gimbal_b");
    }
}
