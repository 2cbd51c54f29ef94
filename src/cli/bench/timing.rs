//! Timing helpers shared by the benchmarks.

use std::time::{Duration, Instant};

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

/// This thread's CPU time, `CLOCK_THREAD_CPUTIME_ID`: what a benchmark on a shared machine
/// reads instead of the wall clock, so that the time the scheduler gives to other
/// processes is not counted (caches and memory bandwidth shared with them still are).
pub fn thread_cpu() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid timespec to write to; the clock id is a constant of Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_THREAD_CPUTIME_ID) failed");
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// The median of `repeat` timings of `f` in this thread's CPU time ([`thread_cpu`]), after
/// one warm-up call.
pub fn cpu_time<F: FnMut()>(repeat: usize, mut f: F) -> Duration {
    f(); // warm-up
    median(
        (0..repeat.max(1))
            .map(|_| {
                let t = thread_cpu();
                f();
                thread_cpu().saturating_sub(t)
            })
            .collect(),
    )
}

/// The median of `repeat` timings of `f`, after one warm-up call.
pub fn time<F: FnMut()>(repeat: usize, mut f: F) -> Duration {
    f(); // warm-up
    median(
        (0..repeat.max(1))
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed()
            })
            .collect(),
    )
}
