//! The table on stdout, the CSV and the CDF figure.

use std::io::Write;
use std::path::Path;

use plotters::prelude::*;

use super::common::{Row, fmt_ratio, fmt_us};

/// First and last line of the table (the integration test parses between).
pub const TABLE_BEGIN: &str = "== latency table ==";
pub const TABLE_END: &str = "== end of latency table ==";

/// p50 / floor p50 of the same pinning.
pub fn ratio(row: &Row, floors: (f64, f64)) -> f64 {
    let f = if row.pinned { floors.0 } else { floors.1 };
    row.q[0] / f
}

/// A titled block of lines after a blank line; nothing when `lines` is empty.
pub fn print_section(title: &str, lines: &[String]) {
    if lines.is_empty() {
        return;
    }
    println!();
    println!("{title}");
    for l in lines {
        println!("{l}");
    }
}

pub fn print_table(rows: &[Row], floors: (f64, f64)) {
    let w = rows
        .iter()
        .map(|r| r.name.len())
        .max()
        .unwrap_or(10)
        .max(10);
    println!("{TABLE_BEGIN}");
    println!(
        "(microseconds; round trips unless named otherwise; ratio = p50 / p50 of the shm floor paced at 1 kHz with the same pinning (the back-to-back floor when the paced one was not measured))"
    );
    println!(
        "{:<w$}  {:>6}  {:>5}  {:>10}  {:>10}  {:>10}  {:>10}  {:>10}  {:>8}",
        "row", "pinned", "p", "p50", "p90", "p99", "p99.9", "max", "ratio"
    );
    for r in rows {
        println!(
            "{:<w$}  {:>6}  {:>5}  {:>10}  {:>10}  {:>10}  {:>10}  {:>10}  {:>8}",
            r.name,
            if r.pinned { "yes" } else { "no" },
            r.p,
            fmt_us(r.q[0]),
            fmt_us(r.q[1]),
            fmt_us(r.q[2]),
            fmt_us(r.q[3]),
            fmt_us(r.q[4]),
            fmt_ratio(ratio(r, floors))
        );
    }
    println!("{TABLE_END}");
}

pub fn write_csv(path: &Path, rows: &[Row], floors: (f64, f64)) -> std::io::Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(
        f,
        "name,pinned,p,p50_ns,p90_ns,p99_ns,p999_ns,max_ns,ratio,samples"
    )?;
    for r in rows {
        writeln!(
            f,
            "\"{}\",{},{},{},{},{},{},{},{},{}",
            r.name,
            r.pinned,
            r.p,
            r.q[0],
            r.q[1],
            r.q[2],
            r.q[3],
            r.q[4],
            ratio(r, floors),
            r.samples
        )?;
    }
    f.flush()
}

/// CDF of every transport (microseconds, log x).
pub fn plot_cdf(
    path: &Path,
    title: &str,
    curves: &[(String, Vec<(f64, f64)>)],
) -> Result<(), String> {
    stabilizer::plots::ensure_font();
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let pts = curves
        .iter()
        .flat_map(|(_, c)| c.iter().map(|p| p.0 / 1e3))
        .filter(|v| *v > 0.0);
    let (lo, hi) = pts.fold((f64::INFINITY, 0.0_f64), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if !lo.is_finite() {
        return Err("nothing to plot".into());
    }
    let root = BitMapBackend::new(path, (1200, 720)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(50)
        .y_label_area_size(60)
        .build_cartesian_2d((lo * 0.8..hi * 1.25).log_scale(), 0.0..1.0)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("round trip (microseconds, log scale)")
        .y_desc("fraction of round trips <= x")
        .x_label_formatter(&|v| {
            if *v >= 1.0 {
                format!("{v:.0}")
            } else {
                format!("{v:.2}")
            }
        })
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| err(&e))?;
    let palette = [
        RGBColor(0, 0, 0),
        RGBColor(31, 90, 220),
        RGBColor(220, 50, 40),
        RGBColor(40, 160, 60),
        RGBColor(150, 60, 200),
        RGBColor(230, 140, 0),
        RGBColor(0, 160, 170),
        RGBColor(120, 120, 120),
    ];
    for (i, (label, c)) in curves.iter().enumerate() {
        let color = palette[i % palette.len()];
        // A step CDF: each recorded value moves the fraction up.
        let mut line = Vec::with_capacity(2 * c.len());
        let mut prev = 0.0;
        for &(v, frac) in c {
            let x = (v / 1e3).max(lo);
            line.push((x, prev));
            line.push((x, frac));
            prev = frac;
        }
        chart
            .draw_series(LineSeries::new(line, color.stroke_width(2)))
            .map_err(|e| err(&e))?
            .label(label.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(3))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
