//! Configuration fragments: the TOML `tetherloc calibrate` writes (the calibrated
//! sections `[adc.*]`, `[tms]` length and tension keys, `[tms.alpha_o]`, `[tms.beta_o]`),
//! and [`merge`], which sets a fragment's keys in a configuration file's text keeping
//! everything else of it (comments, order, other keys). Pure: text in, text out; the
//! result is checked by the ordinary loader ([`crate::config::Config::parse`]).

use crate::sensors::fit::{AxisFit, LengthFit, TensionFit};
use std::fmt::Write;

/// Why a fragment cannot be merged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FragmentError {
    /// The configuration or the fragment is not TOML.
    #[error("{what} is not TOML: {message}")]
    Toml {
        /// `the configuration` or `the fragment`.
        what: &'static str,
        /// The parser's message.
        message: String,
    },
    /// A key is a table in one and a value in the other.
    #[error("key `{key}` is a table in one of them and a value in the other")]
    Shape {
        /// Dotted key.
        key: String,
    },
}

/// One calibrated angle axis, with the section it goes to.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisSection {
    /// Dotted section name: `adc.gimbal_a`, `adc.alpha_o`, `tms.beta_o`, ….
    pub section: String,
    /// ADC channel (`[adc.*]` only).
    pub channel: Option<u8>,
    /// The fit.
    pub fit: AxisFit,
}

/// Everything one calibration session produced.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Fragment {
    /// Calibrated angle axes.
    pub axes: Vec<AxisSection>,
    /// The length encoder.
    pub length: Option<LengthFit>,
    /// The load cell.
    pub tension: Option<TensionFit>,
}

/// `{:?}` of an f64: always a TOML float (`1.0`, `2e-5`), and read back bit for bit.
fn num(x: f64) -> String {
    format!("{x:?}")
}

/// Residuals as a comment, in the unit given (`scale` converts from SI). Written right
/// under the section header, so a merge keeps it with the section's first key.
fn residuals(out: &mut String, r: &[f64], scale: f64, unit: &str) {
    let list: Vec<String> = r.iter().map(|x| format!("{:+.4}", x * scale)).collect();
    let _ = writeln!(
        out,
        "# residual of each point ({unit}): {}",
        list.join(", ")
    );
}

impl Fragment {
    /// Whether nothing was calibrated.
    pub fn is_empty(&self) -> bool {
        self.axes.is_empty() && self.length.is_none() && self.tension.is_none()
    }

    /// The fragment as TOML, one section per calibrated sensor, the residuals as comments.
    pub fn to_toml(&self) -> String {
        let mut out = String::new();
        if self.length.is_some() || self.tension.is_some() {
            out.push_str("[tms]\n");
            if let Some(l) = &self.length {
                residuals(&mut out, &l.residuals_m, 1e3, "mm, length");
                let _ = writeln!(out, "length_zero_counts = {}", num(l.length_zero_counts));
                let _ = writeln!(out, "counts_per_m = {}", num(l.counts_per_m));
            }
            if let Some(t) = &self.tension {
                residuals(&mut out, &t.residuals_n, 1.0, "N, tension");
                let [c0, c1, c2] = t.coeffs;
                let _ = writeln!(
                    out,
                    "tension_coeffs = [{}, {}, {}]",
                    num(c0),
                    num(c1),
                    num(c2)
                );
            }
            out.push('\n');
        }
        for a in &self.axes {
            let c = &a.fit.cal;
            let _ = writeln!(out, "[{}]", a.section);
            residuals(
                &mut out,
                &a.fit.residuals_rad,
                180.0 / std::f64::consts::PI,
                "deg",
            );
            if let Some(ch) = a.channel {
                let _ = writeln!(out, "channel = {ch}");
            }
            let _ = writeln!(out, "offset_rad = {}", num(c.offset_rad));
            let _ = writeln!(out, "rad_per_count = {}", num(c.rad_per_count));
            let _ = writeln!(out, "min_counts = {}", num(c.min_counts));
            let _ = writeln!(out, "max_counts = {}", num(c.max_counts));
            out.push('\n');
        }
        out
    }
}

/// Sets every key of `fragment` in `config` (both TOML text): values replace the file's
/// (keeping their trailing comments), missing tables are added; the rest of the file is
/// kept as written.
pub fn merge(config: &str, fragment: &str) -> Result<String, FragmentError> {
    let parse = |text: &str, what| {
        text.parse::<toml_edit::DocumentMut>()
            .map_err(|e| FragmentError::Toml {
                what,
                message: e.to_string().trim_end().to_string(),
            })
    };
    let mut doc = parse(config, "the configuration")?;
    let frag = parse(fragment, "the fragment")?;
    // New tables go after the file's own, in the fragment's order.
    let after = last_position(doc.as_table()).map_or(0, |p| p + 1);
    merge_table(doc.as_table_mut(), frag.as_table(), "", after)?;
    Ok(doc.to_string())
}

/// The largest document position of `t` and its nested tables.
fn last_position(t: &toml_edit::Table) -> Option<isize> {
    t.iter()
        .filter_map(|(_, i)| i.as_table().and_then(last_position))
        .chain(t.position())
        .max()
}

/// Moves `t` and its nested tables `by` positions on.
fn shift_positions(t: &mut toml_edit::Table, by: isize) {
    if let Some(p) = t.position() {
        t.set_position(Some(p + by));
    }
    for (_, i) in t.iter_mut() {
        if let Some(n) = i.as_table_mut() {
            shift_positions(n, by);
        }
    }
}

fn merge_table(
    dst: &mut toml_edit::Table,
    src: &toml_edit::Table,
    prefix: &str,
    after: isize,
) -> Result<(), FragmentError> {
    use toml_edit::Item;
    for (k, item) in src.iter() {
        let key = format!("{prefix}{k}");
        match (dst.get_mut(k), item) {
            (None, _) => {
                let mut item = item.clone();
                if let Item::Table(t) = &mut item {
                    shift_positions(t, after);
                }
                dst.insert(k, item);
            }
            (Some(Item::Table(d)), Item::Table(s)) => merge_table(d, s, &format!("{key}."), after)?,
            (Some(Item::Value(d)), Item::Value(s)) => {
                let decor = d.decor().clone();
                *d = s.clone();
                *d.decor_mut() = decor;
            }
            _ => return Err(FragmentError::Shape { key }),
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::sensors::calib::LinearCal;
    use std::path::Path;

    fn fragment() -> Fragment {
        let cal = LinearCal {
            axis: "gimbal_a",
            offset_rad: -2.5,
            rad_per_count: 2.0e-4,
            min_counts: 1000.0,
            max_counts: 25000.0,
        };
        Fragment {
            axes: vec![
                AxisSection {
                    section: "adc.gimbal_a".into(),
                    channel: Some(0),
                    fit: AxisFit {
                        cal,
                        residuals_rad: vec![0.001, -0.002, 0.001],
                    },
                },
                AxisSection {
                    section: "tms.alpha_o".into(),
                    channel: None,
                    fit: AxisFit {
                        cal: LinearCal {
                            axis: "alpha_o",
                            min_counts: -30000.0,
                            max_counts: 30000.0,
                            rad_per_count: 1e-4,
                            ..cal
                        },
                        residuals_rad: vec![0.0, 0.0],
                    },
                },
            ],
            length: Some(LengthFit {
                length_zero_counts: 12.5,
                counts_per_m: -4096.0,
                residuals_m: vec![0.0, 0.0],
            }),
            tension: None,
        }
    }

    #[test]
    fn a_fragment_parses_with_the_loader_alone_and_merged_into_the_shipped_file() {
        let frag = fragment().to_toml();
        let alone = Config::parse(&frag, Path::new("fragment.toml")).unwrap();
        let a = alone.daemon.adc.scan.axes[0];
        assert_eq!(a, (0, fragment().axes[0].fit.cal));
        assert_eq!(alone.daemon.tms.alpha_o, fragment().axes[1].fit.cal);
        assert_eq!(alone.daemon.tms.tether.counts_per_m, -4096.0);
        assert_eq!(alone.daemon.tms.tether.length_zero_counts, 12.5);

        let shipped = include_str!("../../config.toml");
        let merged = merge(shipped, &frag).unwrap();
        let cfg = Config::parse(&merged, Path::new("merged.toml")).unwrap();
        assert_eq!(cfg.daemon.adc.scan.axes[0], a);
        assert_eq!(cfg.daemon.tms.alpha_o, alone.daemon.tms.alpha_o);
        assert_eq!(cfg.daemon.tms.tether.counts_per_m, -4096.0);
        // Everything else as shipped, comments kept.
        let mut want = Config::default().daemon;
        want.adc.scan.axes[0] = a;
        want.tms.alpha_o = alone.daemon.tms.alpha_o;
        want.tms.tether.counts_per_m = -4096.0;
        want.tms.tether.length_zero_counts = 12.5;
        assert_eq!(cfg.daemon, want);
        assert!(
            merged.contains("# encoder counts per metre of tether"),
            "{merged}"
        );
        assert!(merged.contains("counts_per_m = -4096.0"), "{merged}");
        assert_eq!(merged.lines().count(), shipped.lines().count());
    }

    #[test]
    fn new_sections_are_added_and_bad_text_named() {
        let frag = "[adc.alpha_o]\nchannel = 2\noffset_rad = 0.0\nrad_per_count = 1e-4\nmin_counts = 0.0\nmax_counts = 100.0\n[adc.beta_o]\nchannel = 3\noffset_rad = 0.0\nrad_per_count = 1e-4\nmin_counts = 0.0\nmax_counts = 100.0\n";
        let merged = merge("[sources]\nadc = true # the gimbal\n", frag).unwrap();
        let cfg = Config::parse(&merged, Path::new("m.toml")).unwrap();
        assert_eq!(cfg.daemon.adc.scan.axes.len(), 4);
        assert!(cfg.daemon.adc_enabled && merged.contains("# the gimbal"));
        assert!(matches!(
            merge("[adc\n", frag),
            Err(FragmentError::Toml {
                what: "the configuration",
                ..
            })
        ));
        assert!(matches!(
            merge("", "x = ["),
            Err(FragmentError::Toml {
                what: "the fragment",
                ..
            })
        ));
        assert_eq!(
            merge("adc = 3\n", frag),
            Err(FragmentError::Shape { key: "adc".into() })
        );
    }
}
