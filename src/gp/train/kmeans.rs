//! k-means++ and Lloyd iterations ([`kmeans`]): the inducing points' initial positions and
//! the centres of the coverage map of the training inputs ([`coverage_map`], `gp` module
//! docs, "Coverage").

use crate::gp::model::INPUT_DIM as D;
use nalgebra::DMatrix;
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
        for (p, (j, _)) in x.iter().zip(nearest_all(&centres, x)) {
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
    for (j, d2) in nearest_all(&centres, x) {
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

/// The nearest centre of each point in `pts` (index and squared distance), exactly as
/// [`nearest`] finds it, by blocks of points: the scores `|c|² − 2 p·c` of a block against
/// all centres are one `gemm`; the centres whose score is within a bound of the rounding
/// error of the best one (almost always only the best) are then compared by
/// [`nearest`]'s own formula, first of equals, so the result is the plain search's.
pub(super) fn nearest_all(centres: &[[f64; D]], pts: &[[f64; D]]) -> Vec<(usize, f64)> {
    const BLOCK: usize = 1024;
    let k = centres.len();
    if k == 0 {
        return vec![(0, f64::INFINITY); pts.len()];
    }
    let c = DMatrix::from_fn(k, D, |j, d| centres[j][d]);
    let cc: Vec<f64> = centres
        .iter()
        .map(|c| c.iter().map(|v| v * v).sum())
        .collect();
    let cmax = cc.iter().fold(0.0f64, |a, v| a.max(*v));
    let mut out = Vec::with_capacity(pts.len());
    let mut scores = DMatrix::zeros(k, BLOCK.min(pts.len()));
    for block in pts.chunks(BLOCK) {
        let pt = DMatrix::from_fn(D, block.len(), |d, i| block[i][d]);
        if scores.ncols() != block.len() {
            scores = DMatrix::zeros(k, block.len());
        }
        // scores = C Pᵀ (k × block), one column per point.
        scores.gemm(1.0, &c, &pt, 0.0);
        for (i, p) in block.iter().enumerate() {
            let col = &scores.as_slice()[i * k..(i + 1) * k];
            let mut best = f64::INFINITY;
            for (s, q) in col.iter().zip(&cc) {
                best = best.min(q - 2.0 * s);
            }
            let pp: f64 = p.iter().map(|v| v * v).sum();
            // Rounding of the 7-term dot products and squared norms, and of the plain
            // formula itself: far below 1e-12 of the magnitudes involved.
            let tol = 1e-12 * (pp + cmax) + 1e-300;
            if !best.is_finite() {
                out.push(nearest(centres, p));
                continue;
            }
            let mut pick = (0, f64::INFINITY);
            for (j, (s, q)) in col.iter().zip(&cc).enumerate() {
                if q - 2.0 * s <= best + tol {
                    let mut d2 = 0.0;
                    for d in 0..D {
                        d2 += (p[d] - centres[j][d]).powi(2);
                    }
                    if d2 < pick.1 {
                        pick = (j, d2);
                    }
                }
            }
            out.push(pick);
        }
    }
    out
}

/// Index and squared distance of the nearest centre (the first of equals).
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
    fn blocked_nearest_equals_the_plain_search() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // More points than one block; centres at a large offset (rounding of |c|²), a
        // duplicate centre (a tie: the first wins) and points on centres (distance 0).
        let mut pts: Vec<[f64; D]> = (0..2500)
            .map(|_| std::array::from_fn(|_| 40.0 + rng.random_range(-2.0..2.0)))
            .collect();
        let mut centres: Vec<[f64; D]> = pts[..37].to_vec();
        centres.push(centres[5]);
        pts.push(centres[5]);
        let fast = nearest_all(&centres, &pts);
        assert_eq!(fast.len(), pts.len());
        for (p, got) in pts.iter().zip(&fast) {
            assert_eq!(*got, nearest(&centres, p));
        }
        assert_eq!(fast[2500], (5, 0.0));
        assert!(nearest_all(&[], &pts[..3])
            .iter()
            .all(|r| r.1.is_infinite()));
    }
}
