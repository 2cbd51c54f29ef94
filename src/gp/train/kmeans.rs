//! k-means++ and Lloyd iterations ([`kmeans`]): the inducing points' initial positions and
//! the centres of the coverage map of the training inputs ([`coverage_map`], `gp` module
//! docs, "Coverage").

use crate::gp::model::INPUT_DIM as D;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// k-means++ seeding followed by Lloyd iterations; returns `k` centres (row-major).
pub fn kmeans(x: &[[f64; D]], k: usize, iters: usize, rng: &mut ChaCha8Rng) -> Vec<[f64; D]> {
    let d2 = |a: &[f64; D], b: &[f64; D]| -> f64 { (0..D).map(|i| (a[i] - b[i]).powi(2)).sum() };
    let mut centres = vec![x[rng.random_range(0..x.len())]];
    let mut best: Vec<f64> = x.iter().map(|p| d2(p, &centres[0])).collect();
    while centres.len() < k {
        let total: f64 = best.iter().sum();
        let next = if total > 0.0 {
            let mut t = rng.random::<f64>() * total;
            let mut idx = x.len() - 1;
            for (i, b) in best.iter().enumerate() {
                t -= b;
                if t <= 0.0 {
                    idx = i;
                    break;
                }
            }
            idx
        } else {
            rng.random_range(0..x.len())
        };
        let c = x[next];
        for (b, p) in best.iter_mut().zip(x) {
            *b = b.min(d2(p, &c));
        }
        centres.push(c);
    }
    for _ in 0..iters {
        let mut sum = vec![[0.0; D]; k];
        let mut cnt = vec![0usize; k];
        let mut fast = Centres::new(&centres);
        for p in x {
            let j = fast.nearest(p).0;
            cnt[j] += 1;
            for d in 0..D {
                sum[j][d] += p[d];
            }
        }
        for j in 0..k {
            if cnt[j] > 0 {
                centres[j] = sum[j].map(|s| s / cnt[j] as f64);
            }
        }
    }
    centres
}

/// Quantile of the distances to its centre that defines a coverage cluster's radius: a
/// maximum would let a few transit samples (take-off, landing) inflate a cluster over
/// space the training never flew.
pub const COVERAGE_QUANTILE: f64 = 0.9;
/// Largest coverage radius, in medians of all radii.
pub const COVERAGE_RADIUS_CAP: f64 = 2.0;

/// Coverage map (`gp` module docs): `k` k-means centres of the subsample `xs`, and for
/// each the [`COVERAGE_QUANTILE`] of the distances of all inputs `x` assigned to it.
pub fn coverage_map(
    xs: &[[f64; D]],
    x: &[[f64; D]],
    k: usize,
    rng: &mut ChaCha8Rng,
) -> (Vec<[f64; D]>, Vec<f64>) {
    let centres = kmeans(xs, k.min(xs.len()), 20, rng);
    let mut dist: Vec<Vec<f64>> = vec![Vec::new(); centres.len()];
    let mut fast = Centres::new(&centres);
    for p in x {
        let (j, d2) = fast.nearest(p);
        dist[j].push(d2.sqrt());
    }
    let mut keep_c = Vec::new();
    let mut radii = Vec::new();
    for (c, mut d) in centres.into_iter().zip(dist) {
        if d.len() < 5 {
            continue; // an outlier's own cluster covers nothing
        }
        d.sort_by(f64::total_cmp);
        let r = d[((COVERAGE_QUANTILE * (d.len() - 1) as f64).round()) as usize];
        keep_c.push(c);
        radii.push(r.max(1e-3));
    }
    // A sparse cluster (transits, the azimuth wrap) can still have a huge radius, and one
    // such cluster would cover everything: cap the radii at COVERAGE_RADIUS_CAP medians.
    let mut sorted = radii.clone();
    sorted.sort_by(f64::total_cmp);
    let cap = COVERAGE_RADIUS_CAP * sorted.get(sorted.len() / 2).copied().unwrap_or(1.0);
    let radii = radii.into_iter().map(|r| r.min(cap)).collect();
    (keep_c, radii)
}

/// The centres transposed (column-major `D × k`) for [`Centres::nearest`]: the distances
/// of one point to all centres are then contiguous loops the compiler vectorises.
pub(super) struct Centres {
    t: Vec<f64>,
    k: usize,
    /// Squared distances of the last query (scratch).
    dist: Vec<f64>,
}

impl Centres {
    pub(super) fn new(centres: &[[f64; D]]) -> Centres {
        let k = centres.len();
        let mut t = vec![0.0; D * k];
        for (j, c) in centres.iter().enumerate() {
            for d in 0..D {
                t[d * k + j] = c[d];
            }
        }
        Centres {
            t,
            k,
            dist: vec![0.0; k],
        }
    }

    /// Index and squared distance of the nearest centre (the first of equals), with the
    /// squared distance summed over `d` in order, as [`nearest`] does.
    pub(super) fn nearest(&mut self, p: &[f64; D]) -> (usize, f64) {
        self.dist.fill(0.0);
        for d in 0..D {
            for (s, c) in self.dist.iter_mut().zip(&self.t[d * self.k..(d + 1) * self.k]) {
                let t = p[d] - c;
                *s += t * t;
            }
        }
        let mut best = (0, f64::INFINITY);
        for (j, s) in self.dist.iter().enumerate() {
            if *s < best.1 {
                best = (j, *s);
            }
        }
        best
    }
}

/// Index and squared distance of the nearest centre.
#[cfg(test)]
pub(super) fn nearest(centres: &[[f64; D]], p: &[f64; D]) -> (usize, f64) {
    let mut best = (0, f64::INFINITY);
    for (j, c) in centres.iter().enumerate() {
        let mut s = 0.0;
        for d in 0..D {
            s += (p[d] - c[d]).powi(2);
        }
        if s < best.1 {
            best = (j, s);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn transposed_nearest_equals_the_plain_search() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pts: Vec<[f64; D]> = (0..500)
            .map(|_| std::array::from_fn(|_| rng.random_range(-2.0..2.0)))
            .collect();
        let mut centres: Vec<[f64; D]> = pts[..37].to_vec();
        centres.push(centres[5]); // a tie: the first of equals wins in both
        let mut fast = Centres::new(&centres);
        for p in &pts {
            assert_eq!(fast.nearest(p), nearest(&centres, p));
        }
    }
}
