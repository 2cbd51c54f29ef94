//! How the binary's log lines look where they go. On a terminal: coloured, with a
//! timestamp. Into the systemd journal (stderr is the stream journald handed the service,
//! as `$JOURNAL_STREAM` says): plain, without a timestamp (journald stamps each line), and
//! with the syslog priority prefix `<N>` journald reads, so that `journalctl -p warning`
//! shows the warnings and errors alone (without it every line is "info"). Anywhere else
//! (a pipe, a file): plain, with a timestamp.

use std::fmt;
use std::os::unix::fs::MetadataExt;
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields};
use tracing_subscriber::registry::LookupSpan;

/// Whether `journal_stream` (the value of `$JOURNAL_STREAM`, "DEVICE:INODE" in decimal)
/// names the file whose `st_dev` and `st_ino` are `dev` and `ino`. systemd sets it for a
/// service whose stderr is the journal; a child that redirected its stderr inherits the
/// variable but no longer matches.
pub fn journal_stream_is(journal_stream: &str, dev: u64, ino: u64) -> bool {
    let Some((d, i)) = journal_stream.split_once(':') else {
        return false;
    };
    matches!((d.parse::<u64>(), i.parse::<u64>()), (Ok(d), Ok(i)) if d == dev && i == ino)
}

/// Whether this process's stderr is the journal stream systemd gave it.
pub fn stderr_is_journal() -> bool {
    let Some(value) = std::env::var_os("JOURNAL_STREAM") else {
        return false;
    };
    let Some(value) = value.to_str() else {
        return false;
    };
    let Ok(fd) = std::os::fd::AsFd::as_fd(&std::io::stderr()).try_clone_to_owned() else {
        return false;
    };
    match std::fs::File::from(fd).metadata() {
        Ok(m) => journal_stream_is(value, m.dev(), m.ino()),
        Err(_) => false,
    }
}

/// The syslog priority of a tracing level (sd-daemon(3) `SD_ERR` .. `SD_DEBUG`).
pub fn syslog_priority(level: &Level) -> u8 {
    match *level {
        Level::ERROR => 3,
        Level::WARN => 4,
        Level::INFO => 6,
        _ => 7,
    }
}

/// The prefix of a line of the binary's own (not tracing) output at `level`: `<N>` into
/// the journal, nothing elsewhere.
pub fn line_prefix(journal: bool, level: &Level) -> String {
    if journal {
        format!("<{}>", syslog_priority(level))
    } else {
        String::new()
    }
}

/// An event format that writes the syslog priority prefix before the line `inner` makes.
pub struct JournalFormat<F>(pub F);

impl<S, N, F> FormatEvent<S, N> for JournalFormat<F>
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
    F: FormatEvent<S, N>,
{
    fn format_event(
        &self,
        ctx: &FmtContext<'_, S, N>,
        mut writer: Writer<'_>,
        event: &Event<'_>,
    ) -> fmt::Result {
        write!(writer, "<{}>", syslog_priority(event.metadata().level()))?;
        self.0.format_event(ctx, writer, event)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;
    use std::sync::{Arc, Mutex};

    #[test]
    fn journal_stream_matches_only_its_own_device_and_inode() {
        assert!(journal_stream_is("8:123456", 8, 123456));
        assert!(!journal_stream_is("8:123456", 8, 123457));
        assert!(!journal_stream_is("9:123456", 8, 123456));
        for bad in ["", "8", "8:", ":1", "x:1", "8:1:2", "-8:1"] {
            assert!(!journal_stream_is(bad, 8, 1), "{bad:?}");
        }
    }

    #[test]
    fn priorities_are_the_syslog_ones() {
        assert_eq!(syslog_priority(&Level::ERROR), 3);
        assert_eq!(syslog_priority(&Level::WARN), 4);
        assert_eq!(syslog_priority(&Level::INFO), 6);
        assert_eq!(syslog_priority(&Level::DEBUG), 7);
        assert_eq!(syslog_priority(&Level::TRACE), 7);
        assert_eq!(line_prefix(true, &Level::ERROR), "<3>");
        assert_eq!(line_prefix(false, &Level::ERROR), "");
    }

    #[derive(Clone, Default)]
    struct Buffer(Arc<Mutex<Vec<u8>>>);
    impl Write for Buffer {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn journal_lines_carry_the_priority_and_no_timestamp() {
        let buffer = Buffer::default();
        let out = buffer.clone();
        let subscriber = tracing_subscriber::fmt()
            .with_writer(move || out.clone())
            .with_ansi(false)
            .with_max_level(Level::INFO)
            .event_format(JournalFormat(
                tracing_subscriber::fmt::format().without_time(),
            ))
            .finish();
        tracing::subscriber::with_default(subscriber, || {
            tracing::warn!("port gone");
            tracing::info!("status: t=5 s");
            tracing::error!("stopped");
        });
        let text = String::from_utf8(buffer.0.lock().unwrap().clone()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3, "{text}");
        assert!(lines[0].starts_with("<4> WARN ") && lines[0].ends_with("port gone"));
        assert!(lines[1].starts_with("<6> INFO ") && lines[1].ends_with("status: t=5 s"));
        assert!(lines[2].starts_with("<3>ERROR ") && lines[2].ends_with("stopped"));
        // No timestamp: the year is nowhere.
        assert!(!text.contains("20"), "{text}");
    }
}
