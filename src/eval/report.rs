//! Figures and tables of `tetherloc evaluate` (`--plot DIR`, `--markdown FILE`), like the
//! paper's: error magnitude over time, catenary vs GP (Fig. 5); a top-down map of the mean
//! error in 10 cm cells around the base (Fig. 6); flight paths coloured by error over the
//! ground truth (Fig. 7); predicted vs observed error distributions per axis (Fig. 4).
//!
//! The figures are plain SVG written by hand (no plotting dependency): every function
//! returns the document as a `String`; only [`write_plots`] touches the file system.

use crate::eval::metrics::{FlightEval, TracePoint};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

const W: f64 = 760.0;
const H: f64 = 420.0;
const ML: f64 = 64.0; // left margin
const MR: f64 = 24.0;
const MT: f64 = 40.0;
const MB: f64 = 48.0;
const CAT_COLOR: &str = "#d95f02";
const GP_COLOR: &str = "#1b9e77";

/// Escapes text for SVG.
fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// A "nice" tick step for a range.
fn tick_step(span: f64) -> f64 {
    if span.is_nan() || span <= 0.0 {
        return 1.0;
    }
    let raw = span / 6.0;
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    mag * if f < 1.5 {
        1.0
    } else if f < 3.5 {
        2.0
    } else if f < 7.5 {
        5.0
    } else {
        10.0
    }
}

/// Linear map of a data range onto pixels.
#[derive(Clone, Copy)]
struct Axis {
    lo: f64,
    hi: f64,
    p0: f64,
    p1: f64,
}

impl Axis {
    fn new(lo: f64, hi: f64, p0: f64, p1: f64) -> Self {
        let (lo, hi) = if hi > lo {
            (lo, hi)
        } else {
            (lo - 0.5, lo + 0.5)
        };
        Self { lo, hi, p0, p1 }
    }
    fn px(&self, v: f64) -> f64 {
        self.p0 + (v - self.lo) / (self.hi - self.lo) * (self.p1 - self.p0)
    }
}

/// SVG header, title, frame, ticks and labels for a plot area.
fn frame(svg: &mut String, title: &str, xl: &str, yl: &str, x: &Axis, y: &Axis) {
    let _ = write!(
        svg,
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12"><rect width="100%" height="100%" fill="white"/><text x="{}" y="22" text-anchor="middle" font-size="15">{}</text>"##,
        W / 2.0,
        esc(title)
    );
    let _ = write!(
        svg,
        r##"<rect x="{ML}" y="{MT}" width="{}" height="{}" fill="none" stroke="#444"/>"##,
        W - ML - MR,
        H - MT - MB
    );
    for (ax, horizontal) in [(x, true), (y, false)] {
        let step = tick_step(ax.hi - ax.lo);
        let mut v = (ax.lo / step).ceil() * step;
        while v <= ax.hi + 1e-9 * step {
            let p = ax.px(v);
            let label = if step >= 1.0 {
                format!("{v:.0}")
            } else {
                format!("{v:.*}", (-step.log10().floor()) as usize)
            };
            if horizontal {
                let _ = write!(
                    svg,
                    r##"<line x1="{p:.1}" y1="{}" x2="{p:.1}" y2="{}" stroke="#ddd"/><text x="{p:.1}" y="{}" text-anchor="middle">{label}</text>"##,
                    MT,
                    H - MB,
                    H - MB + 16.0
                );
            } else {
                let _ = write!(
                    svg,
                    r##"<line x1="{ML}" y1="{p:.1}" x2="{}" y2="{p:.1}" stroke="#ddd"/><text x="{}" y="{:.1}" text-anchor="end">{label}</text>"##,
                    W - MR,
                    ML - 6.0,
                    p + 4.0
                );
            }
            v += step;
        }
    }
    let _ = write!(
        svg,
        r##"<text x="{}" y="{}" text-anchor="middle">{}</text><text x="16" y="{}" text-anchor="middle" transform="rotate(-90 16 {})">{}</text>"##,
        (ML + W - MR) / 2.0,
        H - 10.0,
        esc(xl),
        (MT + H - MB) / 2.0,
        (MT + H - MB) / 2.0,
        esc(yl)
    );
}

fn polyline(svg: &mut String, pts: impl Iterator<Item = (f64, f64)>, color: &str, width: f64) {
    svg.push_str(r#"<polyline fill="none" stroke=""#);
    svg.push_str(color);
    let _ = write!(svg, r#"" stroke-width="{width}" points=""#);
    for (x, y) in pts {
        let _ = write!(svg, "{x:.1},{y:.1} ");
    }
    svg.push_str(r#""/>"#);
}

fn legend(svg: &mut String, items: &[(&str, &str)]) {
    for (i, (label, color)) in items.iter().enumerate() {
        let y = MT + 16.0 + 18.0 * i as f64;
        let x = W - MR - 190.0;
        let _ = write!(
            svg,
            r#"<line x1="{x}" y1="{y}" x2="{}" y2="{y}" stroke="{color}" stroke-width="3"/><text x="{}" y="{}">{}</text>"#,
            x + 24.0,
            x + 30.0,
            y + 4.0,
            esc(label)
        );
    }
}

/// Viridis-like colour for `v ∈ [0, 1]`.
fn color(v: f64) -> String {
    const STOPS: [(f64, [f64; 3]); 5] = [
        (0.0, [68.0, 1.0, 84.0]),
        (0.25, [59.0, 82.0, 139.0]),
        (0.5, [33.0, 145.0, 140.0]),
        (0.75, [94.0, 201.0, 98.0]),
        (1.0, [253.0, 231.0, 37.0]),
    ];
    let v = if v.is_finite() {
        v.clamp(0.0, 1.0)
    } else {
        1.0
    };
    let k = STOPS.iter().position(|s| s.0 >= v).unwrap_or(4).max(1);
    let (a, b) = (STOPS[k - 1], STOPS[k]);
    let t = (v - a.0) / (b.0 - a.0);
    let c: Vec<u8> = (0..3)
        .map(|i| (a.1[i] + t * (b.1[i] - a.1[i])).round() as u8)
        .collect();
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

fn colorbar(svg: &mut String, max_m: f64, x: f64) {
    let (y0, y1) = (MT, H - MB);
    for i in 0..50 {
        let v = 1.0 - i as f64 / 50.0;
        let y = y0 + (y1 - y0) * i as f64 / 50.0;
        let _ = write!(
            svg,
            r#"<rect x="{x}" y="{y:.1}" width="14" height="{:.1}" fill="{}"/>"#,
            (y1 - y0) / 50.0 + 0.5,
            color(v)
        );
    }
    let _ = write!(
        svg,
        r#"<text x="{}" y="{}">{:.0} cm</text><text x="{}" y="{}">0</text>"#,
        x + 18.0,
        y0 + 10.0,
        max_m * 100.0,
        x + 18.0,
        y1
    );
}

fn err(p: &nalgebra::Vector3<f64>, t: &TracePoint) -> f64 {
    (p - t.truth_m).norm()
}

/// Fig. 5: error magnitude over time, catenary and (if present) GP-corrected.
pub fn error_over_time(name: &str, trace: &[TracePoint]) -> String {
    let mut svg = String::new();
    let t0 = trace.first().map_or(0.0, |p| p.t_s);
    let t1 = trace.last().map_or(1.0, |p| p.t_s);
    let emax = trace
        .iter()
        .map(|p| err(&p.catenary_m, p).max(p.corrected_m.map_or(0.0, |c| err(&c, p))))
        .fold(0.0, f64::max);
    let x = Axis::new(0.0, t1 - t0, ML, W - MR);
    let y = Axis::new(0.0, emax * 100.0 * 1.05, H - MB, MT);
    frame(
        &mut svg,
        &format!("Position error over time: {name}"),
        "time (s)",
        "3-D error (cm)",
        &x,
        &y,
    );
    polyline(
        &mut svg,
        trace
            .iter()
            .map(|p| (x.px(p.t_s - t0), y.px(100.0 * err(&p.catenary_m, p)))),
        CAT_COLOR,
        1.2,
    );
    let mut items = vec![("catenary", CAT_COLOR)];
    if trace.iter().any(|p| p.corrected_m.is_some()) {
        polyline(
            &mut svg,
            trace.iter().filter_map(|p| {
                p.corrected_m
                    .map(|c| (x.px(p.t_s - t0), y.px(100.0 * err(&c, p))))
            }),
            GP_COLOR,
            1.2,
        );
        items.push(("GP-corrected", GP_COLOR));
    }
    legend(&mut svg, &items);
    svg.push_str("</svg>\n");
    svg
}

/// Mean 3-D error per `cell_m` cell of the ground truth's horizontal position: the grid's
/// half-width (m), cells per side, and the means (row-major from −y, `None` where empty).
fn cell_means(
    trace: &[TracePoint],
    cell_m: f64,
    corrected: bool,
) -> (f64, usize, Vec<Option<f64>>) {
    let pick = |p: &TracePoint| {
        if corrected {
            p.corrected_m.unwrap_or(p.catenary_m)
        } else {
            p.catenary_m
        }
    };
    let reach = trace
        .iter()
        .map(|p| p.truth_m.x.abs().max(p.truth_m.y.abs()))
        .fold(0.5f64, f64::max);
    let half = (reach / cell_m).ceil() * cell_m + cell_m;
    let n = (2.0 * half / cell_m).round() as usize;
    let mut sum = vec![0.0; n * n];
    let mut cnt = vec![0usize; n * n];
    for p in trace {
        let i = ((p.truth_m.x + half) / cell_m).floor();
        let j = ((p.truth_m.y + half) / cell_m).floor();
        if i >= 0.0 && j >= 0.0 && (i as usize) < n && (j as usize) < n {
            let k = j as usize * n + i as usize;
            sum[k] += err(&pick(p), p);
            cnt[k] += 1;
        }
    }
    let means = sum
        .iter()
        .zip(&cnt)
        .map(|(s, c)| (*c > 0).then(|| s / *c as f64))
        .collect();
    (half, n, means)
}

/// The largest cell mean of the catenary and (if present) the corrected map.
fn max_cell_mean(trace: &[TracePoint], cell_m: f64) -> f64 {
    [false, true]
        .iter()
        .flat_map(|c| cell_means(trace, cell_m, *c).2)
        .flatten()
        .fold(0.0, f64::max)
}

/// Fig. 6: top-down map of the mean error in `cell_m` cells around the base (cells
/// without samples stay grey), of the catenary or of the corrected estimate; the colour
/// scale tops out at `scale_max_m` (default: the largest cell mean).
pub fn error_map(
    title: &str,
    trace: &[TracePoint],
    cell_m: f64,
    corrected: bool,
    scale_max_m: Option<f64>,
) -> String {
    let mut svg = String::new();
    let (half, n, means) = cell_means(trace, cell_m, corrected);
    let vmax = scale_max_m
        .unwrap_or_else(|| means.iter().flatten().copied().fold(0.0, f64::max))
        .max(1e-3);
    // Square plot area.
    let side = H - MT - MB;
    let x = Axis::new(-half, half, ML, ML + side);
    let y = Axis::new(-half, half, H - MB, MT);
    let _ = write!(
        svg,
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12"><rect width="100%" height="100%" fill="white"/><text x="{}" y="22" text-anchor="middle" font-size="15">{}</text>"##,
        W / 2.0,
        esc(title)
    );
    let px = side / n as f64;
    for j in 0..n {
        for i in 0..n {
            let fill = match means[j * n + i] {
                Some(m) => color(m / vmax),
                None => "#cccccc".to_string(),
            };
            let _ = write!(
                svg,
                r#"<rect x="{:.2}" y="{:.2}" width="{:.2}" height="{:.2}" fill="{fill}"/>"#,
                x.px(-half + i as f64 * cell_m),
                y.px(-half + (j + 1) as f64 * cell_m),
                px + 0.3,
                px + 0.3
            );
        }
    }
    let _ = write!(
        svg,
        r##"<circle cx="{:.1}" cy="{:.1}" r="4" fill="black"/><rect x="{ML}" y="{MT}" width="{side}" height="{side}" fill="none" stroke="#444"/>"##,
        x.px(0.0),
        y.px(0.0)
    );
    for (ax, horiz) in [(&x, true), (&y, false)] {
        let step = tick_step(2.0 * half);
        let mut v = (-half / step).ceil() * step;
        while v <= half {
            let p = ax.px(v);
            if horiz {
                let _ = write!(
                    svg,
                    r#"<text x="{p:.1}" y="{}" text-anchor="middle">{v:.1}</text>"#,
                    H - MB + 16.0
                );
            } else {
                let _ = write!(
                    svg,
                    r#"<text x="{}" y="{:.1}" text-anchor="end">{v:.1}</text>"#,
                    ML - 6.0,
                    p + 4.0
                );
            }
            v += step;
        }
    }
    let _ = write!(
        svg,
        r#"<text x="{}" y="{}" text-anchor="middle">x (m, base frame)</text><text x="16" y="{}" text-anchor="middle" transform="rotate(-90 16 {})">y (m)</text><text x="{}" y="{}">{} cm cells, mean 3-D error; grey: no samples</text>"#,
        ML + side / 2.0,
        H - 10.0,
        MT + side / 2.0,
        MT + side / 2.0,
        ML + side + 70.0,
        H - MB,
        (cell_m * 100.0).round()
    );
    colorbar(&mut svg, vmax, ML + side + 20.0);
    svg.push_str("</svg>\n");
    svg
}

/// Fig. 7: top-down flight path, estimate coloured by its error, ground truth in black.
pub fn path_by_error(name: &str, trace: &[TracePoint]) -> String {
    let mut svg = String::new();
    let reach = trace
        .iter()
        .flat_map(|p| {
            [
                p.truth_m.x.abs(),
                p.truth_m.y.abs(),
                p.catenary_m.x.abs(),
                p.catenary_m.y.abs(),
            ]
        })
        .fold(0.5f64, f64::max)
        * 1.1;
    let side = H - MT - MB;
    let x = Axis::new(-reach, reach, ML, ML + side);
    let y = Axis::new(-reach, reach, H - MB, MT);
    let emax = trace
        .iter()
        .map(|p| err(&p.catenary_m, p))
        .fold(1e-3, f64::max);
    let _ = write!(
        svg,
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12"><rect width="100%" height="100%" fill="white"/><text x="{}" y="22" text-anchor="middle" font-size="15">{}</text><rect x="{ML}" y="{MT}" width="{side}" height="{side}" fill="none" stroke="#444"/>"##,
        W / 2.0,
        esc(&format!("Catenary estimate coloured by error: {name}"))
    );
    for p in trace.iter().step_by((trace.len() / 3000).max(1)) {
        let _ = write!(
            svg,
            r#"<circle cx="{:.1}" cy="{:.1}" r="1.6" fill="{}"/>"#,
            x.px(p.catenary_m.x),
            y.px(p.catenary_m.y),
            color(err(&p.catenary_m, p) / emax)
        );
    }
    polyline(
        &mut svg,
        trace.iter().map(|p| (x.px(p.truth_m.x), y.px(p.truth_m.y))),
        "black",
        1.0,
    );
    let _ = write!(
        svg,
        r#"<circle cx="{:.1}" cy="{:.1}" r="4" fill="black"/>"#,
        x.px(0.0),
        y.px(0.0)
    );
    let step = tick_step(2.0 * reach);
    let mut v = (-reach / step).ceil() * step;
    while v <= reach {
        let _ = write!(
            svg,
            r#"<text x="{:.1}" y="{}" text-anchor="middle">{v:.1}</text><text x="{}" y="{:.1}" text-anchor="end">{v:.1}</text>"#,
            x.px(v),
            H - MB + 16.0,
            ML - 6.0,
            y.px(v) + 4.0
        );
        v += step;
    }
    let _ = write!(
        svg,
        r#"<text x="{}" y="{}" text-anchor="middle">x (m, base frame)</text><text x="16" y="{}" text-anchor="middle" transform="rotate(-90 16 {})">y (m)</text><text x="{}" y="{}">black: ground truth</text>"#,
        ML + side / 2.0,
        H - 10.0,
        MT + side / 2.0,
        MT + side / 2.0,
        ML + side + 70.0,
        H - MB
    );
    colorbar(&mut svg, emax, ML + side + 20.0);
    svg.push_str("</svg>\n");
    svg
}

/// Fig. 4: per axis, the histogram of observed catenary errors against the distribution the
/// covariance predicts (the mixture of the per-sample Gaussians `N(0, σᵢ²)`).
pub fn error_distributions(trace: &[TracePoint]) -> String {
    let mut svg = String::new();
    let _ = write!(
        svg,
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12"><rect width="100%" height="100%" fill="white"/><text x="{}" y="22" text-anchor="middle" font-size="15">Observed (bars) vs predicted (line) catenary error per axis, {} samples</text>"##,
        W / 2.0,
        trace.len()
    );
    let pw = (W - 40.0) / 3.0;
    for (axis, name) in ["x", "y", "z"].iter().enumerate() {
        let errs: Vec<f64> = trace
            .iter()
            .map(|p| p.catenary_m[axis] - p.truth_m[axis])
            .collect();
        let sds: Vec<f64> = trace.iter().map(|p| p.catenary_sd_m[axis]).collect();
        let mut sorted = errs.clone();
        sorted.sort_by(f64::total_cmp);
        let q = |f: f64| {
            sorted
                .get(((f * sorted.len() as f64) as usize).min(sorted.len().saturating_sub(1)))
                .copied()
                .unwrap_or(0.0)
        };
        let lim = q(0.005).abs().max(q(0.995).abs()).max(1e-3) * 1.2;
        let bins = 41;
        let bw = 2.0 * lim / bins as f64;
        let mut hist = vec![0.0; bins];
        for e in &errs {
            let b = ((e + lim) / bw).floor();
            if b >= 0.0 && (b as usize) < bins {
                hist[b as usize] += 1.0;
            }
        }
        let n = errs.len().max(1) as f64;
        let dens: Vec<f64> = hist.iter().map(|h| h / (n * bw)).collect();
        let pred = |e: f64| {
            let step = (sds.len() / 2000).max(1);
            let used: Vec<f64> = sds
                .iter()
                .step_by(step)
                .copied()
                .filter(|s| *s > 0.0)
                .collect();
            used.iter()
                .map(|s| (-0.5 * (e / s).powi(2)).exp() / (s * (2.0 * std::f64::consts::PI).sqrt()))
                .sum::<f64>()
                / used.len().max(1) as f64
        };
        let curve: Vec<(f64, f64)> = (0..=120)
            .map(|i| -lim + 2.0 * lim * i as f64 / 120.0)
            .map(|e| (e, pred(e)))
            .collect();
        let ymax = dens
            .iter()
            .copied()
            .chain(curve.iter().map(|c| c.1))
            .fold(0.0, f64::max)
            .max(1e-9)
            * 1.1;
        let x0 = 30.0 + axis as f64 * pw;
        let xa = Axis::new(-lim * 100.0, lim * 100.0, x0 + 10.0, x0 + pw - 10.0);
        let ya = Axis::new(0.0, ymax, H - MB, MT + 10.0);
        for (i, d) in dens.iter().enumerate() {
            let e0 = -lim + i as f64 * bw;
            let (px0, px1) = (xa.px(e0 * 100.0), xa.px((e0 + bw) * 100.0));
            let _ = write!(
                svg,
                r##"<rect x="{px0:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="#7570b3" opacity="0.6"/>"##,
                ya.px(*d),
                (px1 - px0).max(0.5),
                ya.px(0.0) - ya.px(*d)
            );
        }
        polyline(
            &mut svg,
            curve.iter().map(|(e, d)| (xa.px(e * 100.0), ya.px(*d))),
            "black",
            1.5,
        );
        let _ = write!(
            svg,
            r##"<line x1="{}" y1="{}" x2="{}" y2="{}" stroke="#444"/><text x="{}" y="{}" text-anchor="middle">{name} error (cm)</text><text x="{:.1}" y="{}" text-anchor="middle">{:.1}</text><text x="{:.1}" y="{}" text-anchor="middle">0</text><text x="{:.1}" y="{}" text-anchor="middle">{:.1}</text>"##,
            x0 + 10.0,
            H - MB,
            x0 + pw - 10.0,
            H - MB,
            x0 + pw / 2.0,
            H - 10.0,
            xa.px(-lim * 100.0 * 0.8),
            H - MB + 16.0,
            -lim * 80.0,
            xa.px(0.0),
            H - MB + 16.0,
            xa.px(lim * 100.0 * 0.8),
            H - MB + 16.0,
            lim * 80.0
        );
    }
    svg.push_str("</svg>\n");
    svg
}

/// A file-name stem for a flight path.
fn stem(name: &str) -> String {
    Path::new(name)
        .file_stem()
        .map_or_else(
            || "flight".to_string(),
            |s| s.to_string_lossy().into_owned(),
        )
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// Writes every figure for the flights into `dir`; returns the files written.
pub fn write_plots(
    dir: &Path,
    flights: &[(String, FlightEval)],
    overall: &FlightEval,
) -> std::io::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir)?;
    let mut files = Vec::new();
    let mut put = |name: String, body: String| -> std::io::Result<()> {
        let p = dir.join(name);
        std::fs::write(&p, body)?;
        files.push(p);
        Ok(())
    };
    for (name, f) in flights {
        let s = stem(name);
        put(format!("{s}_error_time.svg"), error_over_time(&s, &f.trace))?;
        put(format!("{s}_path.svg"), path_by_error(&s, &f.trace))?;
    }
    // Catenary and corrected maps share one colour scale so that they can be compared.
    let scale = Some(max_cell_mean(&overall.trace, 0.1));
    let title = "Mean catenary error per 10 cm cell (all flights)";
    put(
        "error_map.svg".into(),
        error_map(title, &overall.trace, 0.1, false, scale),
    )?;
    if overall.corrected.is_some() {
        let title = "Mean GP-corrected error per 10 cm cell (all flights)";
        put(
            "error_map_gp.svg".into(),
            error_map(title, &overall.trace, 0.1, true, scale),
        )?;
    }
    put(
        "error_distributions.svg".into(),
        error_distributions(&overall.trace),
    )?;
    Ok(files)
}

/// The summary table as Markdown (one row per flight plus the pooled overall row).
pub fn markdown(
    flights: &[(String, FlightEval)],
    overall: &FlightEval,
    mean_flight_rmse_m: f64,
) -> String {
    let gp = overall.corrected.is_some();
    let mut md = String::from("| flight | duration (s) | samples | RMSE (m) | mean (m) | p95 (m) | max (m) | NEES | in 95 % |");
    if gp {
        md.push_str(" RMSE GP (m) | λ mean | NEES GP | in 95 % GP |");
    }
    md.push_str("\n|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    if gp {
        md.push_str("---:|---:|---:|---:|");
    }
    md.push('\n');
    let row = |md: &mut String, name: &str, f: &FlightEval, dur: f64| {
        let s = f.catenary.stats();
        let _ = write!(
            md,
            "| {} | {:.1} | {} | {:.4} | {:.4} | {:.4} | {:.4} | {:.2} | {:.1} % |",
            name,
            dur,
            s.n,
            s.rmse_m,
            s.mean_m,
            s.p95_m,
            s.max_m,
            s.nees_mean,
            100.0 * s.nees_in95
        );
        if let Some(c) = &f.corrected {
            let g = c.stats();
            let _ = write!(
                md,
                " {:.4} | {:.3} | {:.2} | {:.1} % |",
                g.rmse_m,
                f.lambda_mean().unwrap_or(0.0),
                g.nees_mean,
                100.0 * g.nees_in95
            );
        }
        md.push('\n');
    };
    for (name, f) in flights {
        row(&mut md, &stem(name), f, f.duration_s());
    }
    let total: f64 = flights.iter().map(|(_, f)| f.duration_s()).sum();
    row(&mut md, "**overall (pooled)**", overall, total);
    let _ = writeln!(md, "\nMean of the flight RMSEs: {mean_flight_rmse_m:.4} m.");
    md
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn trace() -> Vec<TracePoint> {
        (0..200)
            .map(|i| {
                let t = i as f64 * 0.1;
                let truth = Vector3::new(t.cos(), t.sin(), 2.0);
                TracePoint {
                    t_s: t,
                    truth_m: truth,
                    catenary_m: truth + Vector3::new(0.05, 0.0, 0.0),
                    catenary_sd_m: Vector3::new(0.05, 0.05, 0.05),
                    corrected_m: Some(truth + Vector3::new(0.01, 0.0, 0.0)),
                }
            })
            .collect()
    }

    #[test]
    fn figures_are_well_formed_svg() {
        let t = trace();
        for svg in [
            error_over_time("f", &t),
            error_map("m", &t, 0.1, false, None),
            path_by_error("f", &t),
            error_distributions(&t),
        ] {
            assert!(svg.starts_with("<svg ") && svg.trim_end().ends_with("</svg>"));
            assert!(
                !svg.contains("NaN") && !svg.contains("inf"),
                "{}",
                &svg[..200]
            );
            assert_eq!(svg.matches("<svg").count(), 1);
        }
        // Both series are drawn when a correction exists.
        assert!(error_over_time("f", &t).contains("GP-corrected"));
        // The whole circle's cells are coloured, the far corners stay grey.
        let map = error_map("m", &t, 0.1, false, None);
        assert!(map.contains("#cccccc"));
        assert!(map.contains(&color(1.0)));
    }

    #[test]
    fn empty_trace_does_not_panic() {
        let _ = error_over_time("e", &[]);
        let _ = error_map("e", &[], 0.1, true, Some(0.1));
        let _ = path_by_error("e", &[]);
        let _ = error_distributions(&[]);
    }

    #[test]
    fn colour_scale_ends() {
        assert_eq!(color(0.0), "#440154");
        assert_eq!(color(1.0), "#fde725");
        assert_eq!(color(f64::NAN), "#fde725");
    }
}
