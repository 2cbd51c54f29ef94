//! The I²C side of the ADS1115: a Linux i2c-dev character device (`/dev/i2c-N`) bound
//! to one slave address, implementing the pure scan's [`I2cBus`]. The only file that
//! opens the device; the decoding and calibration stay in `crate::sensors`.

use crate::sensors::adc::I2cBus;

/// A Linux i2c-dev device (`/dev/i2c-N`) bound to one slave address.
pub struct I2cDev {
    /// The open character device.
    file: std::fs::File,
}

impl I2cDev {
    /// Opens `path` and selects the slave `address` (7-bit).
    pub fn open(path: &std::path::Path, address: u8) -> std::io::Result<Self> {
        use std::os::unix::io::AsRawFd;
        const I2C_SLAVE: libc::c_ulong = 0x0703;
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)?;
        // SAFETY: plain ioctl on a file descriptor we own, integer argument.
        let rc = unsafe {
            libc::ioctl(
                file.as_raw_fd(),
                I2C_SLAVE as _,
                libc::c_ulong::from(address),
            )
        };
        if rc < 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(Self { file })
    }
}

impl I2cBus for I2cDev {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        std::io::Write::write_all(&mut self.file, bytes)
    }
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<()> {
        std::io::Read::read_exact(&mut self.file, buf)
    }
}
