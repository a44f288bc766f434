//! Figures (PNG, plotters): the paper's Figures 1-5 from a sweep, drawn with
//! a bundled font so no system font library is needed.

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::algorithm::Method;
use crate::sweep::{Summary, SweepError, SweepResult};

static FONT: Once = Once::new();

/// Registers the bundled DejaVu Sans as plotters' "sans-serif".
pub fn ensure_font() {
    FONT.call_once(|| {
        // The bytes are a valid TrueType font shipped with the crate.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            include_bytes!("../assets/DejaVuSans.ttf"),
        );
    });
}

/// Colours of the paper's figures: k = 2 blue, 3 red, 4 green, 5 black.
pub fn k_color(k: usize) -> RGBColor {
    match k {
        2 => RGBColor(31, 90, 220),
        3 => RGBColor(220, 30, 30),
        4 => RGBColor(20, 150, 40),
        5 => BLACK,
        other => {
            let (r, g, b) = Palette99::pick(other).to_rgba().rgb();
            RGBColor(r, g, b)
        }
    }
}

fn plot_err<E: std::fmt::Display>(path: &Path) -> impl Fn(E) -> SweepError + '_ {
    move |e| SweepError::Plot {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Writes the five figures into `dir`; returns their paths.
pub fn write_figures(result: &SweepResult, dir: &Path) -> Result<Vec<PathBuf>, SweepError> {
    ensure_font();
    std::fs::create_dir_all(dir).map_err(|source| SweepError::Io {
        path: dir.display().to_string(),
        source,
    })?;
    let mut out = Vec::new();
    let p = dir.join("fig1_rho_vs_error.png");
    fig1(result, &p)?;
    out.push(p);
    let figs = [
        (Method::Sf, "fig2_sf_error.png", "fig3_sf_stabilized.png"),
        (Method::Sp, "fig4_sp_error.png", "fig5_sp_stabilized.png"),
    ];
    let p = dir.join("fig6_peak_norm.png");
    peak_vs_t(result, &p)?;
    out.push(p);
    for (method, err_name, stab_name) in figs {
        if !result.config.methods.contains(&method) {
            continue;
        }
        let p = dir.join(err_name);
        error_vs_t(result, method, &p)?;
        out.push(p);
        let p = dir.join(stab_name);
        stabilized_vs_t(result, method, &p)?;
        out.push(p);
    }
    Ok(out)
}

/// Figures 2-5 draw the sweep's first strategy (the paper's by default);
/// fig. 6 compares them all.
fn primary(result: &SweepResult, s: &Summary) -> bool {
    result.config.strategies.first() == Some(&s.combo.strategy)
}

fn panels<'a>(
    root: &DrawingArea<BitMapBackend<'a>, Shift>,
    n: usize,
) -> Vec<DrawingArea<BitMapBackend<'a>, Shift>> {
    root.split_evenly((1, n.max(1)))
}

/// Tick labels for log axes: plain numbers in [0.01, 1e4), otherwise `1e-5`.
fn log_label(v: &f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if (0.01..1e4).contains(&a) {
        let s = format!("{v:.2}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        let e = a.log10().round() as i32;
        let m = v / 10f64.powi(e);
        if (m.abs() - 1.0).abs() < 1e-6 {
            format!("1e{e}")
        } else {
            format!("{m:.1}e{e}")
        }
    }
}

fn horizon_range(result: &SweepResult) -> (f64, f64) {
    let lo = *result.config.horizons.iter().min().unwrap_or(&1) as f64;
    let hi = *result.config.horizons.iter().max().unwrap_or(&10) as f64;
    (lo.max(1.0) * 0.9, hi.max(lo + 1.0) * 1.1)
}

/// A solid line with a dot at each point, named in the legend.
fn marked_line<'a, CT>(
    chart: &mut ChartContext<'a, BitMapBackend<'a>, CT>,
    points: Vec<(f64, f64)>,
    color: RGBColor,
    label: String,
    path: &Path,
) -> Result<(), SweepError>
where
    CT: CoordTranslate<From = (f64, f64)>,
{
    let err = plot_err(path);
    chart
        .draw_series(
            points
                .iter()
                .map(|&(x, y)| Circle::new((x, y), 3, color.filled())),
        )
        .map_err(&err)?;
    chart
        .draw_series(LineSeries::new(points, color.stroke_width(2)))
        .map_err(&err)?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
    Ok(())
}

/// A straight segment; with a label, also a legend entry drawn in `style`.
fn segment<'a, CT>(
    chart: &mut ChartContext<'a, BitMapBackend<'a>, CT>,
    ends: [(f64, f64); 2],
    style: ShapeStyle,
    label: Option<String>,
    path: &Path,
) -> Result<(), SweepError>
where
    CT: CoordTranslate<From = (f64, f64)>,
{
    let drawn = chart
        .draw_series(std::iter::once(PathElement::new(ends.to_vec(), style)))
        .map_err(plot_err(path))?;
    if let Some(label) = label {
        drawn
            .label(label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
    }
    Ok(())
}

/// The legend box every figure uses.
fn legend<'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, BitMapBackend<'a>, CT>,
    position: SeriesLabelPosition,
    font_size: u32,
    path: &Path,
) -> Result<(), SweepError> {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", font_size))
        .draw()
        .map_err(plot_err(path))
}

/// One figure of one panel per sigma, `draw` fills each panel.
fn per_sigma(
    result: &SweepResult,
    path: &Path,
    panel_size: (u32, u32),
    mut draw: impl FnMut(&Area<'_>, f64) -> Result<(), SweepError>,
) -> Result<(), SweepError> {
    let err = plot_err(path);
    let sigmas = &result.config.sigmas;
    let width = panel_size.0 * sigmas.len().max(1) as u32;
    let root = BitMapBackend::new(path, (width, panel_size.1)).into_drawing_area();
    root.fill(&WHITE).map_err(&err)?;
    for (panel, &sigma) in panels(&root, sigmas.len()).iter().zip(sigmas) {
        draw(panel, sigma)?;
    }
    root.present().map_err(&err)?;
    Ok(())
}

/// The summaries of one curve, in order of T.
fn curve(result: &SweepResult, keep: impl Fn(&Summary) -> bool) -> Vec<&Summary> {
    let mut rows: Vec<&Summary> = result.summaries.iter().filter(|s| keep(s)).collect();
    rows.sort_by_key(|s| s.combo.horizon);
    rows
}

/// Fig. 6: the median peak state norm against T, per learner (method and
/// strategy) and k, one panel per sigma; dotted: the largest peak.
fn peak_vs_t(result: &SweepResult, path: &Path) -> Result<(), SweepError> {
    let mut curves: Vec<(String, usize)> = Vec::new();
    for s in &result.summaries {
        let key = (s.combo.learner(), s.combo.k);
        if !curves.contains(&key) {
            curves.push(key);
        }
    }
    per_sigma(result, path, (560, 520), |panel, sigma| {
        peak_panel(panel, result, sigma, &curves, path)
    })
}

fn peak_panel(
    panel: &Area<'_>,
    result: &SweepResult,
    sigma: f64,
    curves: &[(String, usize)],
    path: &Path,
) -> Result<(), SweepError> {
    let err = plot_err(path);
    let (tmin, tmax) = horizon_range(result);
    let log10 = |l2: f64| l2 * std::f64::consts::LOG10_2;
    let vals: Vec<f64> = result
        .summaries
        .iter()
        .filter(|s| s.combo.sigma == sigma)
        .flat_map(|s| [log10(s.peak_log2_median), log10(s.peak_log2_max)])
        .filter(|v| v.is_finite())
        .collect();
    let ymax = vals.iter().copied().fold(1.0_f64, f64::max) * 1.08 + 0.5;
    let ymin = vals.iter().copied().fold(0.0_f64, f64::min).min(0.0);
    let mut chart = ChartBuilder::on(panel)
        .caption(
            format!("Fig. 6: peak ||x|| vs T, sigma = {sigma}"),
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d((tmin..tmax).log_scale(), ymin..ymax)
        .map_err(&err)?;
    chart
        .configure_mesh()
        .x_desc("T")
        .y_desc("log10 peak ||x|| (median; dotted: max)")
        .x_label_formatter(&log_label)
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(&err)?;
    let many_k = result.config.ks.len() > 1;
    for (i, (learner, k)) in curves.iter().enumerate() {
        let (r, g, b) = Palette99::pick(i).to_rgba().rgb();
        let color = RGBColor(r, g, b);
        let rows = curve(result, |s| {
            s.combo.sigma == sigma && s.combo.learner() == *learner && s.combo.k == *k
        });
        let points = |value: fn(&Summary) -> f64| -> Vec<(f64, f64)> {
            rows.iter()
                .map(|s| (s.combo.horizon as f64, log10(value(s))))
                .filter(|p| p.1.is_finite())
                .collect()
        };
        let name = if many_k {
            format!("{learner}, k = {k}")
        } else {
            learner.clone()
        };
        marked_line(
            &mut chart,
            points(|s| s.peak_log2_median),
            color,
            name,
            path,
        )?;
        let max = points(|s| s.peak_log2_max);
        chart
            .draw_series(
                max.iter()
                    .map(|&(x, y)| Circle::new((x, y), 2, color.mix(0.6).filled())),
            )
            .map_err(&err)?;
        chart
            .draw_series(DashedLineSeries::new(
                max,
                2,
                4,
                color.mix(0.6).stroke_width(1),
            ))
            .map_err(&err)?;
    }
    legend(&mut chart, SeriesLabelPosition::UpperLeft, 12, path)
}

/// Fig. 1: rho(A0 + B0 L(theta_hat)) against ||theta_hat - theta0||_2.
fn fig1(result: &SweepResult, path: &Path) -> Result<(), SweepError> {
    let err = plot_err(path);
    let root = BitMapBackend::new(path, (900, 650)).into_drawing_area();
    root.fill(&WHITE).map_err(&err)?;
    let pts: Vec<(f64, f64, Method)> = result
        .records
        .iter()
        .filter(|r| {
            r.outcome.error.is_finite()
                && r.outcome.spectral_radius.is_finite()
                && r.outcome.error > 0.0
        })
        .map(|r| (r.outcome.error, r.outcome.spectral_radius, r.combo.method))
        .collect();
    let (xmin, xmax) = pts.iter().fold((f64::INFINITY, 0.0_f64), |(a, b), p| {
        (a.min(p.0), b.max(p.0))
    });
    let (xmin, xmax) = if pts.is_empty() {
        (1e-3, 10.0)
    } else {
        (xmin * 0.8, xmax * 1.25)
    };
    let ymax = pts.iter().fold(1.2_f64, |a, p| a.max(p.1)).min(1e6) * 1.1;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Fig. 1: spectral radius vs estimation error",
            ("sans-serif", 24),
        )
        .margin(15)
        .x_label_area_size(50)
        .y_label_area_size(70)
        .build_cartesian_2d((xmin..xmax).log_scale(), (0.01..ymax).log_scale())
        .map_err(&err)?;
    chart
        .configure_mesh()
        .x_desc("||theta_hat - theta0||_2")
        .x_label_formatter(&log_label)
        .y_label_formatter(&log_label)
        .y_desc("rho(A0 + B0 L(theta_hat))")
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(&err)?;
    for (method, color) in [
        (Method::Sf, RGBColor(31, 90, 220)),
        (Method::Sp, RGBColor(220, 120, 20)),
    ] {
        let series: Vec<(f64, f64)> = pts
            .iter()
            .filter(|p| p.2 == method)
            .map(|p| (p.0, p.1))
            .collect();
        if series.is_empty() {
            continue;
        }
        chart
            .draw_series(
                series
                    .iter()
                    .map(|&(x, y)| Circle::new((x, y), 2, color.mix(0.45).filled())),
            )
            .map_err(&err)?
            .label(method.name().to_uppercase())
            .legend(move |(x, y)| Circle::new((x, y), 4, color.filled()));
    }
    chart
        .draw_series(LineSeries::new(
            vec![(xmin, 1.0), (xmax, 1.0)],
            RED.stroke_width(2),
        ))
        .map_err(&err)?
        .label("rho = 1 (stability boundary)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(2)));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()
        .map_err(&err)?;
    root.present().map_err(&err)?;
    Ok(())
}

/// Figs. 2 and 4: median error vs T for k = 3, 4, 5 (with the interquartile
/// band), one panel per sigma.
fn error_vs_t(result: &SweepResult, method: Method, path: &Path) -> Result<(), SweepError> {
    let big: Vec<usize> = result
        .config
        .ks
        .iter()
        .copied()
        .filter(|&k| k >= 3)
        .collect();
    let ks = if big.is_empty() {
        result.config.ks.clone()
    } else {
        big
    };
    per_sigma(result, path, (480, 480), |panel, sigma| {
        error_panel(panel, result, method, sigma, &ks, path)
    })
}

fn error_panel(
    panel: &Area<'_>,
    result: &SweepResult,
    method: Method,
    sigma: f64,
    ks: &[usize],
    path: &Path,
) -> Result<(), SweepError> {
    let err = plot_err(path);
    let (tmin, tmax) = horizon_range(result);
    let fig = if method == Method::Sf { 2 } else { 4 };
    let shown =
        |s: &Summary| s.combo.method == method && primary(result, s) && s.combo.sigma == sigma;
    let vals: Vec<f64> = result
        .summaries
        .iter()
        .filter(|s| shown(s) && ks.contains(&s.combo.k))
        .flat_map(|s| [s.error_q1, s.error_median, s.error_q3])
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    let ymin = vals.iter().copied().fold(f64::INFINITY, f64::min).min(1e3);
    let ymax = vals
        .iter()
        .copied()
        .fold(0.0_f64, f64::max)
        .max(ymin * 10.0);
    let (ymin, ymax) = if vals.is_empty() {
        (1e-3, 10.0)
    } else {
        (ymin * 0.7, ymax * 1.4)
    };
    let mut chart = ChartBuilder::on(panel)
        .caption(
            format!(
                "Fig. {fig}: {} error vs T, sigma = {sigma}",
                method.name().to_uppercase()
            ),
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(65)
        .build_cartesian_2d((tmin..tmax).log_scale(), (ymin..ymax).log_scale())
        .map_err(&err)?;
    chart
        .configure_mesh()
        .x_desc("T")
        .y_desc("||theta_hat - theta0||_2 (median, IQR)")
        .x_label_formatter(&log_label)
        .y_label_formatter(&log_label)
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(&err)?;
    for &k in ks {
        let color = k_color(k);
        let rows = curve(result, |s| shown(s) && s.combo.k == k);
        let quartiles = || {
            rows.iter()
                .filter(|s| s.error_q1.is_finite() && s.error_q3.is_finite())
        };
        let band: Vec<(f64, f64)> = quartiles()
            .map(|s| (s.combo.horizon as f64, s.error_q3))
            .chain(
                quartiles()
                    .rev()
                    .map(|s| (s.combo.horizon as f64, s.error_q1.max(ymin))),
            )
            .collect();
        if band.len() >= 3 {
            chart
                .draw_series(std::iter::once(Polygon::new(
                    band,
                    color.mix(0.12).filled(),
                )))
                .map_err(&err)?;
        }
        let line: Vec<(f64, f64)> = rows
            .iter()
            .filter(|s| s.error_median.is_finite())
            .map(|s| (s.combo.horizon as f64, s.error_median))
            .collect();
        marked_line(&mut chart, line, color, format!("k = {k}"), path)?;
    }
    legend(&mut chart, SeriesLabelPosition::UpperRight, 14, path)
}

/// Figs. 3 and 5: percentage stabilized vs T for every k (solid), and the
/// percentage whose state left f64's range during exploration (dashed),
/// one panel per sigma.
fn stabilized_vs_t(result: &SweepResult, method: Method, path: &Path) -> Result<(), SweepError> {
    per_sigma(result, path, (480, 480), |panel, sigma| {
        stabilized_panel(panel, result, method, sigma, path)
    })
}

fn stabilized_panel(
    panel: &Area<'_>,
    result: &SweepResult,
    method: Method,
    sigma: f64,
    path: &Path,
) -> Result<(), SweepError> {
    let err = plot_err(path);
    let (tmin, tmax) = horizon_range(result);
    let fig = if method == Method::Sf { 3 } else { 5 };
    let mut chart = ChartBuilder::on(panel)
        .caption(
            format!(
                "Fig. {fig}: {} % stabilized, sigma = {sigma}",
                method.name().to_uppercase()
            ),
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d((tmin..tmax).log_scale(), -2.0..102.0)
        .map_err(&err)?;
    chart
        .configure_mesh()
        .x_desc("T")
        .y_desc("% of replications")
        .x_label_formatter(&log_label)
        .y_label_formatter(&|v| format!("{v:.0}"))
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(&err)?;
    let mut any_exploded = false;
    for &k in &result.config.ks {
        let color = k_color(k);
        let rows = curve(result, |s| {
            s.combo.method == method
                && primary(result, s)
                && s.combo.sigma == sigma
                && s.combo.k == k
        });
        let percent = |frac: fn(&Summary) -> f64| -> Vec<(f64, f64)> {
            rows.iter()
                .map(|s| (s.combo.horizon as f64, 100.0 * frac(s)))
                .collect()
        };
        marked_line(
            &mut chart,
            percent(|s| s.frac_stabilized),
            color,
            format!("k = {k}"),
            path,
        )?;
        if rows.iter().any(|s| s.frac_exploded > 0.0) {
            any_exploded = true;
            chart
                .draw_series(DashedLineSeries::new(
                    percent(|s| s.frac_exploded),
                    6,
                    4,
                    color.stroke_width(1),
                ))
                .map_err(&err)?;
        }
    }
    if any_exploded {
        // Off the plotted range: only its legend entry shows.
        segment(
            &mut chart,
            [(tmin, -10.0), (tmin, -10.0)],
            BLACK.stroke_width(1),
            Some("dashed: % state left f64 range".into()),
            path,
        )?;
    }
    legend(&mut chart, SeriesLabelPosition::LowerRight, 14, path)
}

/// What the picture of a live run reads from the plant's record CSV:
/// `(step, ||x||)` and the latencies of the steps answered in time.
struct RunRecord {
    norms: Vec<(f64, f64)>,
    on_time_latencies: Vec<f64>,
}

fn read_record(record: &Path) -> Result<RunRecord, SweepError> {
    let text = std::fs::read_to_string(record).map_err(|source| SweepError::Io {
        path: record.display().to_string(),
        source,
    })?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name);
    let xs: Vec<usize> = (0..header.len())
        .filter(|&i| header[i].starts_with('x'))
        .collect();
    let (Some(c_step), Some(c_lat), Some(c_miss)) = (col("step"), col("latency_ns"), col("missed"))
    else {
        return Err(SweepError::Plot {
            path: record.display().to_string(),
            message: "not a plant record (missing step, latency_ns or missed columns)".into(),
        });
    };
    let mut out = RunRecord {
        norms: Vec::new(),
        on_time_latencies: Vec::new(),
    };
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        let get = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok());
        let Some(step) = get(c_step) else { continue };
        let n = xs
            .iter()
            .filter_map(|&i| get(i))
            .map(|v| v * v)
            .sum::<f64>()
            .sqrt();
        if n.is_finite() && n > 0.0 {
            out.norms.push((step, n));
        }
        if get(c_miss) == Some(0.0) {
            if let Some(l) = get(c_lat) {
                out.on_time_latencies.push(l.max(1.0));
            }
        }
    }
    out.on_time_latencies.sort_by(f64::total_cmp);
    Ok(out)
}

/// The picture of one live run: the state norm over time (log scale) with
/// the episode boundaries and the gain switch marked, and the distribution
/// of the step latency (CDF, log scale). Reads the plant's record CSV.
pub fn write_run_plot(
    report: &crate::run_report::RunReport,
    record: &Path,
    path: &Path,
) -> Result<(), SweepError> {
    ensure_font();
    let err = plot_err(path);
    let rec = read_record(record)?;
    // The distribution of every step (late and censored included) as the
    // plant's histogram has it; the record alone knows only the steps
    // answered in time.
    let points: Vec<(f64, f64)> = match report.plant.as_ref().map(|p| &p.latency_cdf) {
        Some(c) if !c.is_empty() => c.iter().map(|&(v, f)| (v.max(1) as f64, f)).collect(),
        _ => {
            let lats = &rec.on_time_latencies;
            let n = lats.len().max(1) as f64;
            lats.iter()
                .enumerate()
                .map(|(i, &v)| (v, (i + 1) as f64 / n))
                .collect()
        }
    };
    let root = BitMapBackend::new(path, (1400, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(&err)?;
    let (left, right) = root.split_horizontally(860);
    draw_run_norms(&left, report, &rec.norms, path)?;
    draw_latency_cdf(&right, &points, path)?;
    root.present().map_err(&err)?;
    Ok(())
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// The state norm over the run, episode boundaries, the switch.
fn draw_run_norms(
    area: &Area<'_>,
    report: &crate::run_report::RunReport,
    norms: &[(f64, f64)],
    path: &Path,
) -> Result<(), SweepError> {
    let err = plot_err(path);
    let smax = norms.last().map_or(1.0, |p| p.0).max(1.0);
    let nmin = norms
        .iter()
        .map(|p| p.1)
        .fold(f64::INFINITY, f64::min)
        .max(1e-6);
    let nmax = norms
        .iter()
        .map(|p| p.1)
        .fold(0.0_f64, f64::max)
        .max(nmin * 10.0);
    let (ylo, yhi) = (nmin * 0.5, nmax * 2.0);
    let mut chart = ChartBuilder::on(area)
        .caption(
            format!(
                "{} live run: state norm (k = {}, sigma = {}, T = {})",
                report.method.to_uppercase(),
                report.episodes,
                report.sigma,
                report.horizon
            ),
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..smax, (ylo..yhi).log_scale())
        .map_err(&err)?;
    chart
        .configure_mesh()
        .x_desc("step")
        .y_desc("||x(t)||")
        .y_label_formatter(&log_label)
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(&err)?;
    let blue = RGBColor(31, 90, 220);
    chart
        .draw_series(LineSeries::new(norms.iter().copied(), blue.stroke_width(1)))
        .map_err(&err)?
        .label("||x(t)||")
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], blue.stroke_width(2)));
    // Fixed episodes (the paper's schedule) only: bounded episodes end at
    // the peak bound, at steps the report does not list.
    if let Some(e) = report.estimator.as_ref().filter(|e| e.episode_len > 0) {
        let gray = RGBColor(120, 120, 120).stroke_width(1);
        for i in 0..=e.episodes {
            let b = (e.schedule_start + (i * e.episode_len) as u64) as f64;
            let label = (i == 0).then(|| "episode boundaries".to_string());
            segment(&mut chart, [(b, ylo), (b, yhi)], gray, label, path)?;
        }
    }
    if let Some(level) = report.settle.as_ref().and_then(|v| v.predicted_rms_norm) {
        let label = format!("predicted steady-state RMS {level:.2}");
        let orange = RGBColor(230, 140, 0).stroke_width(2);
        segment(
            &mut chart,
            [(0.0, level), (smax, level)],
            orange,
            Some(label),
            path,
        )?;
    }
    if let Some(sw) = report.learned_applied_step {
        let x = sw as f64;
        let label = format!("learned gain applied (step {sw})");
        segment(
            &mut chart,
            [(x, ylo), (x, yhi)],
            RED.stroke_width(2),
            Some(label),
            path,
        )?;
    }
    legend(&mut chart, SeriesLabelPosition::UpperRight, 14, path)
}

/// The CDF of the step latency, `points` = (nanoseconds, fraction).
fn draw_latency_cdf(area: &Area<'_>, points: &[(f64, f64)], path: &Path) -> Result<(), SweepError> {
    let err = plot_err(path);
    // From the 0.1 % point (a histogram's CDF starts at its lowest
    // bucket, 1 ns).
    let lmin = points
        .iter()
        .find(|p| p.1 >= 1e-3)
        .map_or(100.0, |p| p.0)
        .max(1.0);
    let lmax = points.last().map_or(1e4, |p| p.0).max(lmin * 10.0);
    let mut cdf = ChartBuilder::on(area)
        .caption(
            "step latency, every step (x published -> u received)",
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d((lmin / 1e3 * 0.8..lmax / 1e3 * 1.25).log_scale(), 0.0..1.0)
        .map_err(&err)?;
    cdf.configure_mesh()
        .x_desc("microseconds")
        .y_desc("fraction of steps <= x")
        .x_label_formatter(&log_label)
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(&err)?;
    cdf.draw_series(LineSeries::new(
        points.iter().map(|&(v, f)| (v / 1e3, f)),
        RGBColor(20, 150, 40).stroke_width(2),
    ))
    .map_err(&err)?;
    Ok(())
}
