//! systemd's notification protocol (`sd_notify(3)`) over `$NOTIFY_SOCKET`, without a
//! crate: one datagram per state change (`READY=1`, `STATUS=…`, `WATCHDOG=1`,
//! `STOPPING=1`). A no-op when not started by systemd.

use std::os::unix::net::UnixDatagram;
use std::time::Duration;

/// The notification socket, if systemd gave us one.
pub struct Notifier {
    /// Unbound datagram socket used to send.
    sock: Option<(UnixDatagram, std::path::PathBuf, bool)>,
}

impl Notifier {
    /// From `$NOTIFY_SOCKET` (an abstract socket when it starts with `@`).
    pub fn from_env() -> Self {
        let sock = std::env::var_os("NOTIFY_SOCKET").and_then(|p| {
            let s = UnixDatagram::unbound().ok()?;
            let p = std::path::PathBuf::from(p);
            let abstract_ns = p.to_string_lossy().starts_with('@');
            Some((s, p, abstract_ns))
        });
        Self { sock }
    }

    /// Whether a socket is present.
    pub fn enabled(&self) -> bool {
        self.sock.is_some()
    }

    /// Sends one notification (errors are ignored: systemd may be gone at shutdown).
    pub fn notify(&self, state: &str) {
        let Some((s, p, abstract_ns)) = &self.sock else {
            return;
        };
        if *abstract_ns {
            use std::os::linux::net::SocketAddrExt;
            let name = &p.to_string_lossy()[1..];
            if let Ok(addr) = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()) {
                let _ = s.send_to_addr(state.as_bytes(), &addr);
            }
        } else {
            let _ = s.send_to(state.as_bytes(), p);
        }
    }

    /// Half the watchdog interval systemd asked for (`$WATCHDOG_USEC`), if any.
    pub fn watchdog_interval() -> Option<Duration> {
        let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.parse().ok()?;
        if let Some(pid) = std::env::var("WATCHDOG_PID")
            .ok()
            .and_then(|p| p.parse::<u32>().ok())
        {
            if pid != std::process::id() {
                return None;
            }
        }
        (usec > 0).then(|| Duration::from_micros(usec / 2))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sends_datagrams_to_the_socket() {
        let dir = std::env::temp_dir().join(format!("tetherloc-notify-{}", std::process::id()));
        let _ = std::fs::create_dir_all(&dir);
        let path = dir.join("notify.sock");
        let _ = std::fs::remove_file(&path);
        let server = UnixDatagram::bind(&path).unwrap();
        let n = Notifier {
            sock: Some((UnixDatagram::unbound().unwrap(), path.clone(), false)),
        };
        n.notify("READY=1");
        let mut b = [0u8; 64];
        let k = server.recv(&mut b).unwrap();
        assert_eq!(&b[..k], b"READY=1");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
