//! The paper replica: `totflow-hil report --out DIR`.
//!
//! Replays the paper's experiments through our estimator and fusion
//! (`totflow-core`, the code the bridge runs) on the simulated retina and
//! writes, beside the paper's numbers:
//! - Fig. 5 (`fig5.png`, `fig5.csv`): OF vs truth and refresh rate of both
//!   methods at the five irradiance levels of `paper-sine` (thresholding at
//!   1 kHz, cross-correlation at 500 Hz, as in the paper), error spreads;
//! - Fig. 6 (`fig6.png`, `fig6.csv`): μ, σ and CV per OF step of
//!   `paper-steps`, both methods;
//! - Table 1 (`table1.csv`): `paper-flight` at Fe = 1000/500/250/100 Hz
//!   (the simulated flight sampled at each rate, as the paper down-sampled its
//!   1 kHz recording): σ, refresh rate (measurements/s over 10 LMSs) and our
//!   measured compute cost per method, plus the hybrid method and the fused
//!   output (what the bridge sends at 100 Hz);
//! - the flight (`flight.png`, `errors.png`): OF vs truth over time with the
//!   hover/yaw phases shaded, error histograms of each method and of the
//!   fused output;
//! - `summary.md`: every table with the paper's figures beside ours.
//!
//! Nothing is tuned to the paper: the simulator and the estimator run with
//! their defaults; where we differ, the summary says so.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use plotters::prelude::*;
use totflow_core::{Estimator, EstimatorConfig, Fusion, FusionConfig, Method, MethodKind, TimeUs};

use crate::scenario::{Scenario, SimOptions};
use crate::sim::SimError;

/// Why a report could not be written.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The simulator refused a setting.
    #[error("simulator: {0}")]
    Sim(#[from] SimError),
    /// The estimator refused its configuration.
    #[error("estimator: {0}")]
    Config(#[from] totflow_core::ConfigError),
    /// A file could not be written (the I/O error is the source).
    #[error("cannot write {}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A plot could not be drawn.
    #[error("plot {path}: {why}")]
    Plot {
        /// The file.
        path: PathBuf,
        /// Why.
        why: String,
    },
}

/// Output rate of the fused estimate (the bridge's default), Hz.
const FUSED_RATE_HZ: f64 = 100.0;

/// One run of a scenario through the estimator and the fusion.
pub struct Run {
    /// Sampling rate, Hz.
    pub fe_hz: f64,
    /// Method.
    pub method: Method,
    /// Per-LMS measurements: (t_s, of_dps, method).
    pub meas: Vec<(f64, f64, MethodKind)>,
    /// Fused estimates at 100 Hz: (t_s, of_dps, quality).
    pub fused: Vec<(f64, f64, u8)>,
    /// Truth per sample: (of_dps, irradiance, phase).
    pub truth: Vec<(f64, f64, &'static str)>,
    /// Estimator wall time per sample, ns (this machine).
    pub ns_per_sample: f64,
}

impl Run {
    fn truth_at(&self, t_s: f64) -> Option<(f64, f64, &'static str)> {
        let i = (t_s * self.fe_hz).round();
        (i >= 0.0)
            .then(|| self.truth.get(i as usize).copied())
            .flatten()
    }
}

/// Runs `scenario` at `fe_hz` with `method`.
pub fn run(scenario: &str, fe_hz: f64, method: Method) -> Result<Run, ReportError> {
    let mut sim = Scenario::by_name(scenario)?.simulator(&SimOptions {
        fe_hz: Some(fe_hz),
        seed: 1,
        ..Default::default()
    })?;
    let mut est = Estimator::new(EstimatorConfig {
        method,
        fe_hz: Some(fe_hz),
        ..Default::default()
    })?;
    let mut fusion = Fusion::new(FusionConfig::default())?;
    let mut r = Run {
        fe_hz,
        method,
        meas: Vec::new(),
        fused: Vec::new(),
        truth: Vec::new(),
        ns_per_sample: 0.0,
    };
    let mut busy = std::time::Duration::ZERO;
    let period_us = (1e6 / FUSED_RATE_HZ) as i64;
    let mut next_fused = 0i64;
    while let Some(s) = sim.next_sample() {
        r.truth
            .push((s.truth.of_dps, s.truth.irradiance_w_cm2, s.truth.phase));
        let sample = s.sample;
        let t0 = Instant::now();
        est.handle_sample(&sample);
        busy += t0.elapsed();
        if let Some(t) = est.poll_light_change() {
            fusion.light_changed(t);
        }
        if let Some(t) = est.poll_energy_transient() {
            fusion.energy_transient(t);
        }
        while let Some(m) = est.poll_measurement() {
            r.meas.push((m.t.as_secs_f64(), m.of_dps as f64, m.method));
            fusion.push(&m);
        }
        while sample.t.0 >= next_fused {
            let e = fusion.estimate(TimeUs(next_fused));
            r.fused.push((
                next_fused as f64 * 1e-6,
                e.of_dps as f64,
                if e.valid { e.quality } else { 0 },
            ));
            next_fused += period_us;
        }
    }
    r.ns_per_sample = busy.as_nanos() as f64 / r.truth.len().max(1) as f64;
    Ok(r)
}

/// Error statistics of a set of (estimate, truth) pairs.
#[derive(Clone, Copy, Debug, Default)]
pub struct Stats {
    /// Pairs.
    pub n: usize,
    /// Mean of the estimates, °/s.
    pub mean: f64,
    /// Mean error, °/s.
    pub bias: f64,
    /// Standard deviation of the error, °/s.
    pub sigma: f64,
    /// Share with |error| > 30 % of |truth|.
    pub outliers: f64,
    /// Median of |error|, °/s (robust to the outliers σ is sensitive to).
    pub median_abs: f64,
}

impl Stats {
    fn of(pairs: &[(f64, f64)]) -> Stats {
        let n = pairs.len();
        if n == 0 {
            return Stats::default();
        }
        let nf = n as f64;
        let mean = pairs.iter().map(|p| p.0).sum::<f64>() / nf;
        let bias = pairs.iter().map(|p| p.0 - p.1).sum::<f64>() / nf;
        let var = pairs
            .iter()
            .map(|p| (p.0 - p.1 - bias).powi(2))
            .sum::<f64>()
            / nf;
        let out = pairs
            .iter()
            .filter(|p| (p.0 - p.1).abs() > 0.3 * p.1.abs())
            .count() as f64
            / nf;
        let mut abs: Vec<f64> = pairs.iter().map(|p| (p.0 - p.1).abs()).collect();
        abs.sort_by(f64::total_cmp);
        Stats {
            n,
            mean,
            bias,
            sigma: var.sqrt(),
            outliers: out,
            median_abs: abs[n / 2],
        }
    }
}

fn write_file(path: &Path, text: &str) -> Result<(), ReportError> {
    std::fs::File::create(path)
        .and_then(|mut f| f.write_all(text.as_bytes()))
        .map_err(|source| ReportError::Io {
            path: path.to_path_buf(),
            source,
        })
}

fn plot_err(path: &Path) -> impl Fn(String) -> ReportError + '_ {
    move |why| ReportError::Plot {
        path: path.to_path_buf(),
        why,
    }
}

/// Registers the vendored font (plotters' bitmap text needs one).
pub(crate) fn register_font() {
    // Registering twice is harmless; an invalid font only means no text.
    let _ = plotters::style::register_font(
        "sans-serif",
        FontStyle::Normal,
        include_bytes!("../data/fonts/DejaVuSans.ttf"),
    );
}

/// Every `step`-th element (for scatter plots of hundreds of thousands of points).
fn thin<T: Copy>(v: &[T], max: usize) -> Vec<T> {
    let step = (v.len() / max.max(1)).max(1);
    v.iter().step_by(step).copied().collect()
}

fn name(m: Method) -> &'static str {
    match m {
        Method::Threshold => "thresholding",
        Method::Xcorr => "cross-correlation",
        Method::Hybrid => "hybrid",
    }
}

/// Scatter of measurements and the truth line over time, one panel per run.
fn plot_time(
    path: &Path,
    title: &str,
    runs: &[(&Run, &str)],
    shade_phase: Option<&str>,
) -> Result<(), ReportError> {
    let e = plot_err(path);
    let root = BitMapBackend::new(path, (1400, 420 * runs.len() as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let panels = root.split_evenly((runs.len(), 1));
    for (area, (r, label)) in panels.iter().zip(runs) {
        let t_end = r.truth.len() as f64 / r.fe_hz;
        let tmax = r.truth.iter().map(|t| t.0.abs()).fold(50.0, f64::max);
        let (lo, hi) = (-1.4 * tmax, 1.4 * tmax);
        let mut ch = ChartBuilder::on(area)
            .caption(format!("{title} — {label}"), ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..t_end, lo..hi)
            .map_err(|x| e(x.to_string()))?;
        ch.configure_mesh()
            .x_desc("t (s)")
            .y_desc("OF (°/s)")
            .draw()
            .map_err(|x| e(x.to_string()))?;
        if let Some(phase) = shade_phase {
            // Shade the excluded phases (the paper's grey zones).
            let mut start = None;
            let mut spans = Vec::new();
            for (i, t) in r.truth.iter().enumerate() {
                let ts = i as f64 / r.fe_hz;
                match (t.2 == phase, start) {
                    (true, None) => start = Some(ts),
                    (false, Some(s0)) => {
                        spans.push((s0, ts));
                        start = None;
                    }
                    _ => {}
                }
            }
            if let Some(s0) = start {
                spans.push((s0, t_end));
            }
            ch.draw_series(spans.iter().map(|&(a, b)| {
                Rectangle::new([(a, lo), (b, hi)], RGBColor(220, 220, 220).filled())
            }))
            .map_err(|x| e(x.to_string()))?;
        }
        let pts = thin(&r.meas, 40_000);
        ch.draw_series(
            pts.iter()
                .map(|&(t, of, _)| Circle::new((t, of.clamp(lo, hi)), 1, BLUE.mix(0.25).filled())),
        )
        .map_err(|x| e(x.to_string()))?
        .label("per-LMS measurements")
        .legend(|(x, y)| Circle::new((x, y), 3, BLUE.filled()));
        let fused: Vec<(f64, f64)> = r
            .fused
            .iter()
            .filter(|f| f.2 > 0)
            .map(|f| (f.0, f.1))
            .collect();
        ch.draw_series(
            fused
                .iter()
                .map(|&(t, of)| Circle::new((t, of.clamp(lo, hi)), 1, RED.filled())),
        )
        .map_err(|x| e(x.to_string()))?
        .label("fused (100 Hz, quality > 0)")
        .legend(|(x, y)| Circle::new((x, y), 3, RED.filled()));
        let truth: Vec<(f64, f64)> = thin(&r.truth, 20_000)
            .iter()
            .enumerate()
            .map(|(i, t)| {
                (
                    i as f64 * (r.truth.len() as f64 / thin(&r.truth, 20_000).len() as f64)
                        / r.fe_hz,
                    t.0,
                )
            })
            .collect();
        ch.draw_series(LineSeries::new(truth, GREEN.stroke_width(2)))
            .map_err(|x| e(x.to_string()))?
            .label("truth")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], GREEN.stroke_width(2)));
        ch.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|x| e(x.to_string()))?;
    }
    root.present().map_err(|x| e(x.to_string()))
}

/// Histograms of errors (°/s), one colour per series.
fn plot_hist(path: &Path, title: &str, series: &[(&str, Vec<f64>)]) -> Result<(), ReportError> {
    let e = plot_err(path);
    let root = BitMapBackend::new(path, (1200, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let (lo, hi, bins) = (-300.0, 300.0, 120usize);
    let w = (hi - lo) / bins as f64;
    let hist = |v: &Vec<f64>| -> Vec<f64> {
        let mut h = vec![0.0; bins];
        for &x in v {
            let i = ((x - lo) / w).floor();
            if i >= 0.0 && (i as usize) < bins {
                h[i as usize] += 1.0;
            }
        }
        let n = v.len().max(1) as f64;
        h.iter().map(|c| c / n).collect()
    };
    let hs: Vec<Vec<f64>> = series.iter().map(|s| hist(&s.1)).collect();
    let ymax = hs.iter().flatten().copied().fold(0.01, f64::max) * 1.1;
    let mut ch = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(lo..hi, 0.0..ymax)
        .map_err(|x| e(x.to_string()))?;
    ch.configure_mesh()
        .x_desc("error (°/s)")
        .y_desc("share per 5 °/s bin")
        .draw()
        .map_err(|x| e(x.to_string()))?;
    let colours = [BLUE, RED, GREEN, MAGENTA, CYAN];
    for (k, ((label, _), h)) in series.iter().zip(&hs).enumerate() {
        let c = colours[k % colours.len()];
        let pts: Vec<(f64, f64)> = h
            .iter()
            .enumerate()
            .map(|(i, &y)| (lo + (i as f64 + 0.5) * w, y))
            .collect();
        ch.draw_series(LineSeries::new(pts, c.stroke_width(2)))
            .map_err(|x| e(x.to_string()))?
            .label(*label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    ch.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|x| e(x.to_string()))?;
    root.present().map_err(|x| e(x.to_string()))
}

/// Per-step statistics of `paper-steps`: (truth, stats) for the samples at
/// least 0.3 s into each step (the cross-correlation window and Δt settle).
fn steps(r: &Run, values: &[(f64, f64)]) -> Vec<(f64, Stats)> {
    let mut starts: Vec<(f64, f64)> = Vec::new(); // (t_start, truth)
    for (i, t) in r.truth.iter().enumerate() {
        if starts.last().is_none_or(|s| (s.1 - t.0).abs() > 1e-9) {
            starts.push((i as f64 / r.fe_hz, t.0));
        }
    }
    let mut out = Vec::new();
    for (k, &(t0, of)) in starts.iter().enumerate() {
        let t1 = starts.get(k + 1).map_or(f64::INFINITY, |s| s.0);
        let pairs: Vec<(f64, f64)> = values
            .iter()
            .filter(|m| m.0 >= t0 + 0.3 && m.0 < t1)
            .map(|m| (m.1, of))
            .collect();
        if of.abs() > 1.0 {
            out.push((of, Stats::of(&pairs)));
        }
    }
    out
}

fn plot_steps(path: &Path, rows: &[(&str, Vec<(f64, Stats)>)]) -> Result<(), ReportError> {
    let e = plot_err(path);
    let root = BitMapBackend::new(path, (1200, 900)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let (top, bottom) = root.split_vertically(600);
    let mut ch = ChartBuilder::on(&top)
        .caption(
            "Fig. 6 replica: mean ± σ per OF step (paper-steps, 7e-4 W/cm²)",
            ("sans-serif", 22),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..1050.0, 0.0..1300.0)
        .map_err(|x| e(x.to_string()))?;
    ch.configure_mesh()
        .x_desc("truth (°/s)")
        .y_desc("measured (°/s)")
        .draw()
        .map_err(|x| e(x.to_string()))?;
    ch.draw_series(LineSeries::new(vec![(0.0, 0.0), (1050.0, 1050.0)], BLACK))
        .map_err(|x| e(x.to_string()))?;
    let colours = [BLUE, RED];
    for (k, (label, st)) in rows.iter().enumerate() {
        let c = colours[k % 2];
        let dx = if k == 0 { -6.0 } else { 6.0 };
        ch.draw_series(st.iter().filter(|s| s.1.n > 0).map(|(of, s)| {
            ErrorBar::new_vertical(
                of + dx,
                s.mean - s.sigma,
                s.mean,
                s.mean + s.sigma,
                c.filled(),
                6,
            )
        }))
        .map_err(|x| e(x.to_string()))?
        .label(*label)
        .legend(move |(x, y)| Circle::new((x, y), 4, c.filled()));
    }
    ch.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|x| e(x.to_string()))?;
    let mut cv = ChartBuilder::on(&bottom)
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..1050.0, 0.0..0.5)
        .map_err(|x| e(x.to_string()))?;
    cv.configure_mesh()
        .x_desc("truth (°/s)")
        .y_desc("CV = σ/μ")
        .draw()
        .map_err(|x| e(x.to_string()))?;
    cv.draw_series(LineSeries::new(
        vec![(0.0, 0.1), (1050.0, 0.1)],
        BLACK.mix(0.5),
    ))
    .map_err(|x| e(x.to_string()))?;
    for (k, (_, st)) in rows.iter().enumerate() {
        let c = colours[k % 2];
        let pts: Vec<(f64, f64)> = st
            .iter()
            .filter(|s| s.1.n > 0 && s.1.mean.abs() > 0.0)
            .map(|(of, s)| (*of, (s.sigma / s.mean.abs()).min(0.5)))
            .collect();
        cv.draw_series(LineSeries::new(pts, c.stroke_width(2)))
            .map_err(|x| e(x.to_string()))?;
    }
    root.present().map_err(|x| e(x.to_string()))
}

/// What the report found, for the caller and the tests.
#[derive(Debug, Default)]
pub struct ReportSummary {
    /// Files written.
    pub files: Vec<PathBuf>,
    /// The Markdown summary.
    pub markdown: String,
}

/// Writes the whole report into `dir`; `progress` is called with (done, total, label).
pub fn report(
    dir: &Path,
    mut progress: impl FnMut(usize, usize, &str),
) -> Result<ReportSummary, ReportError> {
    std::fs::create_dir_all(dir).map_err(|source| ReportError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    register_font();
    let mut md = String::new();
    let mut files = Vec::new();
    let total = 2 + 2 + 4 * 3;
    let mut done = 0;
    let mut step = |label: &str| {
        progress(done, total, label);
        done += 1;
    };

    // ---- Fig. 5: paper-sine.
    step("paper-sine, thresholding at 1 kHz");
    let th = run("paper-sine", 1000.0, Method::Threshold)?;
    step("paper-sine, cross-correlation at 500 Hz");
    let xc = run("paper-sine", 500.0, Method::Xcorr)?;
    let p = dir.join("fig5.png");
    plot_time(
        &p,
        "Fig. 5 replica (paper-sine)",
        &[
            (&th, "thresholding, 1 kHz"),
            (&xc, "cross-correlation, 500 Hz"),
        ],
        None,
    )?;
    files.push(p);
    let mut csv =
        String::from("method,irradiance_w_cm2,n,refresh_hz,bias_dps,sigma_dps,outliers\n");
    let _ = writeln!(
        md,
        "# totflow — the paper's experiments through our estimator\n"
    );
    let _ = writeln!(
        md,
        "Generated by `totflow-hil report`: the simulator and the estimator with their defaults, nothing tuned to the paper.\n"
    );
    let _ = writeln!(
        md,
        "## Fig. 5 — moving pattern, Eq. 2 sinusoid (25…175 °/s), five irradiance levels\n"
    );
    let _ = writeln!(md, "![fig5](fig5.png)\n");
    let _ = writeln!(
        md,
        "| method | irradiance (W/cm²) | refresh (Hz, 10 LMSs) | bias (°/s) | σ (°/s) | outliers > 30 % |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|");
    for (r, label) in [
        (&th, "thresholding 1 kHz"),
        (&xc, "cross-correlation 500 Hz"),
    ] {
        let mut levels: Vec<f64> = r.truth.iter().map(|t| t.1).collect();
        levels.sort_by(f64::total_cmp);
        levels.dedup_by(|a, b| (*a / *b - 1.0).abs() < 1e-6);
        for lev in levels {
            let secs = r
                .truth
                .iter()
                .filter(|t| (t.1 / lev - 1.0).abs() < 1e-6)
                .count() as f64
                / r.fe_hz;
            let pairs: Vec<(f64, f64)> = r
                .meas
                .iter()
                .filter_map(|m| {
                    r.truth_at(m.0)
                        .filter(|t| (t.1 / lev - 1.0).abs() < 1e-6)
                        .map(|t| (m.1, t.0))
                })
                .collect();
            let s = Stats::of(&pairs);
            let refresh = s.n as f64 / secs.max(1e-9);
            let _ = writeln!(
                csv,
                "{},{lev:e},{},{refresh:.1},{:.2},{:.2},{:.4}",
                name(r.method),
                s.n,
                s.bias,
                s.sigma,
                s.outliers
            );
            let _ = writeln!(
                md,
                "| {label} | {lev:.0e} | {refresh:.0} | {:+.1} | {:.1} | {:.1} % |",
                s.bias,
                s.sigma,
                100.0 * s.outliers
            );
        }
    }
    let _ = writeln!(
        md,
        "\nPaper (§4.2): thresholding 97 Hz mean refresh (max 607 Hz), cross-correlation 2326 Hz mean (max 5000 Hz); both degrade strongly at 6e-7 W·cm⁻²; more outliers with thresholding.\n"
    );
    let p = dir.join("fig5.csv");
    write_file(&p, &csv)?;
    files.push(p);

    // ---- Fig. 6: paper-steps.
    step("paper-steps, thresholding at 1 kHz");
    let th = run("paper-steps", 1000.0, Method::Threshold)?;
    step("paper-steps, cross-correlation at 500 Hz");
    let xc = run("paper-steps", 500.0, Method::Xcorr)?;
    let per_lms = |r: &Run| -> Vec<(f64, f64)> { r.meas.iter().map(|m| (m.0, m.1)).collect() };
    let fused_of = |r: &Run| -> Vec<(f64, f64)> {
        r.fused
            .iter()
            .filter(|f| f.2 > 0)
            .map(|f| (f.0, f.1))
            .collect()
    };
    let (st_th, st_xc) = (steps(&th, &per_lms(&th)), steps(&xc, &per_lms(&xc)));
    let st_fused = steps(&xc, &fused_of(&xc));
    // Share of fused messages with quality > 0 while the scene moves faster than 25 °/s.
    let moving: Vec<u8> = xc
        .fused
        .iter()
        .filter(|f| xc.truth_at(f.0).is_some_and(|t| t.0.abs() > 25.0))
        .map(|f| f.2)
        .collect();
    let valid_moving =
        moving.iter().filter(|&&q| q > 0).count() as f64 / moving.len().max(1) as f64;
    let p = dir.join("fig6.png");
    plot_steps(
        &p,
        &[
            ("thresholding, 1 kHz", st_th.clone()),
            ("cross-correlation, 500 Hz", st_xc.clone()),
        ],
    )?;
    files.push(p);
    let mut csv = String::from("method,truth_dps,n,mean_dps,sigma_dps,cv,outliers\n");
    let _ = writeln!(md, "## Fig. 6 — OF steps 25…1000 °/s at 7e-4 W/cm²\n");
    let _ = writeln!(md, "![fig6](fig6.png)\n");
    let _ = writeln!(
        md,
        "| truth (°/s) | thr. μ | thr. σ | thr. CV | xcorr μ | xcorr σ | xcorr CV | fused μ | fused CV | fused bias |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|");
    for (((of, a), (_, b)), (_, fz)) in st_th.iter().zip(&st_xc).zip(&st_fused) {
        for (m, s) in [(Method::Threshold, a), (Method::Xcorr, b)] {
            let cv = if s.mean.abs() > 0.0 {
                s.sigma / s.mean.abs()
            } else {
                f64::NAN
            };
            let _ = writeln!(
                csv,
                "{},{of},{},{:.2},{:.2},{cv:.4},{:.4}",
                name(m),
                s.n,
                s.mean,
                s.sigma,
                s.outliers
            );
        }
        let cv = |s: &Stats| {
            if s.n > 0 {
                format!("{:.3}", s.sigma / s.mean.abs())
            } else {
                "–".into()
            }
        };
        let f = |s: &Stats, v: f64| {
            if s.n > 0 {
                format!("{v:.1}")
            } else {
                "–".into()
            }
        };
        let bias = if fz.n > 0 {
            format!("{:+.1} %", 100.0 * (fz.mean / of - 1.0))
        } else {
            "–".into()
        };
        let _ = writeln!(
            md,
            "| {of:.0} | {} | {} | {} | {} | {} | {} | {} | {} | {bias} |",
            f(a, a.mean),
            f(a, a.sigma),
            cv(a),
            f(b, b.mean),
            f(b, b.sigma),
            cv(b),
            f(fz, fz.mean),
            cv(fz)
        );
        let _ = writeln!(
            csv,
            "fused,{of},{},{:.2},{:.2},{:.4},{:.4}",
            fz.n,
            fz.mean,
            fz.sigma,
            if fz.mean.abs() > 0.0 {
                fz.sigma / fz.mean.abs()
            } else {
                f64::NAN
            },
            fz.outliers
        );
    }
    let _ = writeln!(
        md,
        "\nFused = what the bridge sends (cross-correlation at 500 Hz, fusion at 100 Hz, quality > 0). Fused messages with quality > 0 while |truth| > 25 °/s: {:.1} %.\n",
        100.0 * valid_moving
    );
    let _ = writeln!(
        md,
        "\nPaper (Fig. 6): μ close to the truth for both; thresholding CV > 0.1, cross-correlation CV < 0.1 over 25–1000 °/s except at 25 °/s where both lack precision.\n"
    );
    let p = dir.join("fig6.csv");
    write_file(&p, &csv)?;
    files.push(p);

    // ---- Table 1 and the flight.
    let _ = writeln!(
        md,
        "## Table 1 — flight (paper-flight), sampled at 1000/500/250/100 Hz\n"
    );
    let _ = writeln!(
        md,
        "σ of the error outside the hover/yaw phases; refresh = measurements per second over the 10 LMSs in those phases; CPU = our estimator's time per sample ÷ Te on this 2-core machine (the paper's is a 1 GHz Cortex-A8).\n"
    );
    let _ = writeln!(
        md,
        "| method | Fe (Hz) | σ (°/s) | paper σ | median \\|err\\| | refresh (Hz) | paper refresh | CPU here | paper CPU | fused σ | fused median \\|err\\| | fused valid |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    let paper = |m: Method, fe: u32| -> (&str, &str, &str) {
        match (m, fe) {
            (Method::Threshold, 1000) => ("43", "99", "2.2 %"),
            (Method::Threshold, 500) => ("44", "51", "1.1 %*"),
            (Method::Threshold, 250) => ("49", "48", "< 1 %*"),
            (Method::Threshold, 100) => ("47", "36", "< 1 %*"),
            (Method::Xcorr, 1000) => ("–", "–", "overload"),
            (Method::Xcorr, 500) => ("16", "1195", "52.5 %"),
            (Method::Xcorr, 250) => ("17", "701", "26.3 %*"),
            (Method::Xcorr, 100) => ("20", "264", "10.5 %*"),
            _ => ("–", "–", "–"),
        }
    };
    let mut csv = String::from(
        "method,fe_hz,n,sigma_dps,bias_dps,median_abs_dps,refresh_hz,cpu_share,fused_sigma_dps,fused_median_abs_dps,fused_valid\n",
    );
    let mut flight_runs = Vec::new();
    for fe in [1000u32, 500, 250, 100] {
        for m in [Method::Threshold, Method::Xcorr, Method::Hybrid] {
            step(&format!("paper-flight, {} at {fe} Hz", name(m)));
            let r = run("paper-flight", fe as f64, m)?;
            let fwd = |t: &(f64, f64, &str)| t.2 != "hover-yaw" && t.2 != "hover";
            let secs = r.truth.iter().filter(|t| fwd(t)).count() as f64 / r.fe_hz;
            let pairs: Vec<(f64, f64)> = r
                .meas
                .iter()
                .filter_map(|x| r.truth_at(x.0).filter(fwd).map(|t| (x.1, t.0)))
                .collect();
            let s = Stats::of(&pairs);
            let fused: Vec<(f64, f64)> = r
                .fused
                .iter()
                .filter(|f| f.2 > 0)
                .filter_map(|f| r.truth_at(f.0).filter(fwd).map(|t| (f.1, t.0)))
                .collect();
            let n_fwd = r
                .fused
                .iter()
                .filter(|f| r.truth_at(f.0).is_some_and(|t| fwd(&t)))
                .count()
                .max(1);
            let fs = Stats::of(&fused);
            let refresh = s.n as f64 / secs.max(1e-9);
            let cpu = r.ns_per_sample * 1e-9 * r.fe_hz;
            let (ps, pr, pc) = paper(m, fe);
            let _ = writeln!(
                csv,
                "{},{fe},{},{:.2},{:.2},{:.2},{refresh:.1},{cpu:.5},{:.2},{:.2},{:.4}",
                name(m),
                s.n,
                s.sigma,
                s.bias,
                s.median_abs,
                fs.sigma,
                fs.median_abs,
                fused.len() as f64 / n_fwd as f64
            );
            let _ = writeln!(
                md,
                "| {} | {fe} | {:.1} | {ps} | {:.1} | {refresh:.0} | {pr} | {:.3} % | {pc} | {:.1} | {:.1} | {:.0} % |",
                name(m),
                s.sigma,
                s.median_abs,
                100.0 * cpu,
                fs.sigma,
                fs.median_abs,
                100.0 * fused.len() as f64 / n_fwd as f64
            );
            if (m == Method::Threshold && fe == 1000) || (m != Method::Threshold && fe == 500) {
                flight_runs.push(r);
            }
        }
    }
    let _ = writeln!(
        md,
        "\n\\* the paper's theoretical values (offline tests).\n"
    );
    let p = dir.join("table1.csv");
    write_file(&p, &csv)?;
    files.push(p);
    let p = dir.join("flight.png");
    let labelled: Vec<(&Run, String)> = flight_runs
        .iter()
        .map(|r| (r, format!("{}, {} Hz", name(r.method), r.fe_hz)))
        .collect();
    let refs: Vec<(&Run, &str)> = labelled.iter().map(|(r, l)| (*r, l.as_str())).collect();
    plot_time(
        &p,
        "Flight replica (paper-flight), hover/yaw shaded",
        &refs,
        Some("hover-yaw"),
    )?;
    files.push(p);
    let mut series = Vec::new();
    for r in &flight_runs {
        let errs: Vec<f64> = r
            .meas
            .iter()
            .filter_map(|x| {
                r.truth_at(x.0)
                    .filter(|t| t.2 != "hover-yaw" && t.2 != "hover")
                    .map(|t| x.1 - t.0)
            })
            .collect();
        series.push((name(r.method), errs));
    }
    if let Some(r) = flight_runs.iter().find(|r| r.method == Method::Xcorr) {
        let errs: Vec<f64> = r
            .fused
            .iter()
            .filter(|f| f.2 > 0)
            .filter_map(|f| {
                r.truth_at(f.0)
                    .filter(|t| t.2 != "hover-yaw" && t.2 != "hover")
                    .map(|t| f.1 - t.0)
            })
            .collect();
        series.push(("fused (xcorr, 100 Hz)", errs));
    }
    let p = dir.join("errors.png");
    plot_hist(
        &p,
        "Flight errors outside the hover and hover/yaw phases (per-LMS and fused)",
        &series,
    )?;
    files.push(p);
    let _ = writeln!(md, "![flight](flight.png)\n\n![errors](errors.png)\n");
    let _ = writeln!(md, "## Beyond the paper\n");
    let _ = writeln!(
        md,
        "The hybrid rows run thresholding at Fe and cross-correlation decimated to ≥ 250 Hz (the paper's §6 proposal); the fused columns are what the bridge sends at 100 Hz (robust fusion of the 10 LMSs, quality > 0 only).\n"
    );
    step("done");
    let p = dir.join("summary.md");
    write_file(&p, &md)?;
    files.push(p);
    Ok(ReportSummary {
        files,
        markdown: md,
    })
}
