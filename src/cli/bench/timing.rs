//! Timing helpers shared by the benchmarks.

use std::time::{Duration, Instant};

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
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
