//! What `check` prints and writes: the one-row-per-scenario tables — one-axis ([`header`],
//! [`row`]) and rig, two-axis ([`rig_header`], [`rig_row`]) — each scenario's limits, notes and
//! broken limits below them, and the `--report` CSV files. Formatting only: every number comes
//! from [`super::ScenarioResult`] / [`super::RigResult`].

use std::fmt::Write as _;
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::Path;

use super::rig_stats::{AxisStats, FAST_DPS, RigStats};
use super::stats::StreamStats;
use super::tolerances::{LIGHT_RECOVERY_TARGET_S, MIN_REL_DPS, RigTolerances, Tolerances};
use super::{CheckError, Mode, RigResult, ScenarioResult, io_err};

fn opt(v: Option<f64>, prec: usize) -> String {
    v.map_or("-".into(), |x| format!("{x:.prec$}"))
}

fn opt_pct(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{:.1}", x * 100.0))
}

/// The table header.
pub fn header() -> String {
    format!(
        "{:<12} {:<9} {:>5} {:>5} {:>6} {:>7} {:>7} {:>6} {:>6} {:>6} {:>6} {:>7} {:>6} {:>7} {:>6}  result",
        "scenario",
        "method",
        "fe",
        "n",
        "valid%",
        "rawbias",
        "bias",
        "sigma",
        "CV",
        "out%",
        "sign%",
        "rate",
        "gap",
        "invalid",
        "lat"
    )
}

/// One row.
pub fn row(r: &ScenarioResult) -> String {
    let f = &r.flow;
    format!(
        "{:<12} {:<9} {:>5.0} {:>5} {:>6.1} {:>7} {:>7} {:>6} {:>6} {:>6} {:>6} {:>7.2} {:>6.1} {:>7.0} {:>6}  {}",
        r.name,
        r.method,
        r.fe_hz,
        f.n,
        f.valid * 100.0,
        opt(f.raw_bias_dps, 1),
        opt(f.bias_dps, 1),
        opt(f.sigma_dps, 1),
        opt(f.cv, 3),
        opt_pct(f.outliers),
        opt_pct(f.sign),
        f.rate_hz,
        f.max_gap_ms,
        f.invalid_run_ms,
        opt(f.latency_ms, 0),
        r.verdict()
    )
}

/// The rig (two-axis) table's header. Columns, all from OPTICAL_FLOW (`rig_stats.rs` defines
/// them; OPTICAL_FLOW_RAD is in the details): `rig` mount yaws; `n` messages; `valid%` over
/// |flow| ≥ 25 °/s and `vall%` over all; `ex%`/`ey%` median |error| / |flow| per axis (raw);
/// `dir°`/`dir95` direction error median and 95th percentile (raw); `mag%` median relative
/// magnitude error (signed) and `mag95` its 95th percentile of |·|; `|e|` median |error vector|,
/// °/s; `bias_x`/`sd_x`/`bias_y`/`sd_y` per axis at its latency, °/s; `rate` Hz, `gap` ms,
/// `invalid` ms as the one-axis table; `lat_x`/`lat_y` ms; then the verdict.
pub fn rig_header() -> String {
    format!(
        "{:<12} {:<6} {:>5} {:>5} {:>6} {:>6} {:>6} {:>6} {:>5} {:>6} {:>6} {:>6} {:>5} {:>7} {:>6} {:>7} {:>6} {:>7} {:>6} {:>7} {:>5} {:>5}  result",
        "scenario",
        "rig",
        "fe",
        "n",
        "valid%",
        "vall%",
        "ex%",
        "ey%",
        "dir°",
        "dir95",
        "mag%",
        "mag95",
        "|e|",
        "bias_x",
        "sd_x",
        "bias_y",
        "sd_y",
        "rate",
        "gap",
        "invalid",
        "lat_x",
        "lat_y"
    )
}

/// The rig as `0,90`.
fn yaws(v: &[f64]) -> String {
    v.iter()
        .map(|y| format!("{y}"))
        .collect::<Vec<_>>()
        .join(",")
}

/// One rig row; an informational scenario says so after its verdict.
pub fn rig_row(r: &RigResult) -> String {
    let f = &r.flow;
    let note = if r.tol.informational {
        format!(" (informational: {})", r.tol.note)
    } else {
        String::new()
    };
    format!(
        "{:<12} {:<6} {:>5.0} {:>5} {:>6} {:>6.1} {:>6} {:>6} {:>5} {:>6} {:>6} {:>6} {:>5} {:>7} {:>6} {:>7} {:>6} {:>7.2} {:>6.1} {:>7.0} {:>5} {:>5}  {}{note}",
        r.name,
        yaws(&r.mount_yaws_deg),
        r.fe_hz,
        f.n,
        opt_pct(f.valid),
        f.valid_all * 100.0,
        opt_pct(f.x.median_rel_err),
        opt_pct(f.y.median_rel_err),
        opt(f.dir_err_median_deg, 1),
        opt(f.dir_err_p95_deg, 1),
        opt_pct(f.mag_err_median),
        opt_pct(f.mag_err_p95),
        opt(f.err_median_dps, 1),
        opt(f.x.bias_dps, 1),
        opt(f.x.sigma_dps, 1),
        opt(f.y.bias_dps, 1),
        opt(f.y.sigma_dps, 1),
        f.rate_hz,
        f.max_gap_ms,
        f.invalid_run_ms,
        opt(f.x.latency_ms, 0),
        opt(f.y.latency_ms, 0),
        r.verdict()
    )
}

/// An informational scenario's note, under its limits line.
fn write_informational(out: &mut dyn Write, informational: bool, note: &str) -> io::Result<()> {
    if informational && !note.is_empty() {
        writeln!(out, "  informational: {note}")?;
    }
    Ok(())
}

/// A scenario's notes, then its broken limits, at the end of its details.
fn write_remarks(out: &mut dyn Write, notes: &[String], failures: &[String]) -> io::Result<()> {
    for n in notes {
        writeln!(out, "  {n}")?;
    }
    for f in failures {
        writeln!(out, "  ✗ {f}")?;
    }
    Ok(())
}

fn rig_limits(t: &RigTolerances) -> String {
    let mut s = String::new();
    let mut add = |v: String| {
        let _ = write!(s, "{}{v}", if s.is_empty() { "" } else { ", " });
    };
    if let Some(v) = t.max_axis_rel_err {
        add(format!(
            "per-axis median |error| ≤ {:.0} % of |flow| (raw, |flow| ≥ {MIN_REL_DPS:.0} °/s)",
            v * 100.0
        ));
    }
    if let Some(v) = t.max_dir_err_deg {
        add(format!("direction error median ≤ {v:.0}°"));
    }
    if let Some(v) = t.min_valid {
        add(format!(
            "valid ≥ {:.0} % (|flow| ≥ {MIN_REL_DPS:.0} °/s)",
            v * 100.0
        ));
    }
    if let Some(v) = t.max_err_median_dps {
        add(format!("|error| median ≤ {v:.0} °/s"));
    }
    if let Some(v) = t.min_valid_all {
        add(format!("valid ≥ {:.0} % of all messages", v * 100.0));
    }
    if let Some(v) = t.max_valid_all {
        add(format!("valid ≤ {:.0} % of all messages", v * 100.0));
    }
    add(format!("rate ±{:.1} %", t.max_rate_dev * 100.0));
    add(format!("gap ≤ {:.1} ms", t.max_gap_ms));
    s
}

fn axis_line(name: &str, a: &AxisStats) -> String {
    format!(
        "{name}: raw bias {} σ {}, at {} ms bias {} σ {} °/s",
        opt(a.raw_bias_dps, 1),
        opt(a.raw_sigma_dps, 1),
        opt(a.latency_ms, 0),
        opt(a.bias_dps, 1),
        opt(a.sigma_dps, 1)
    )
}

fn rig_stream_line(what: &str, s: &RigStats) -> String {
    format!(
        "{what}: n {} ({} at |flow| ≥ {MIN_REL_DPS:.0} °/s), valid {} % / {:.1} % of all, ex {} % ey {} %, direction {}° (p95 {}°, {}° lagged), magnitude {} % (p95 {} %), |error| {} °/s (p95 {}), {}; {}, {:.2} Hz, gap {:.1} ms",
        s.n,
        s.n_moving,
        opt_pct(s.valid),
        s.valid_all * 100.0,
        opt_pct(s.x.median_rel_err),
        opt_pct(s.y.median_rel_err),
        opt(s.dir_err_median_deg, 1),
        opt(s.dir_err_p95_deg, 1),
        opt(s.dir_err_median_lagged_deg, 1),
        opt_pct(s.mag_err_median),
        opt_pct(s.mag_err_p95),
        opt(s.err_median_dps, 2),
        opt(s.err_p95_dps, 1),
        axis_line("x", &s.x),
        axis_line("y", &s.y),
        s.rate_hz,
        s.max_gap_ms
    )
}

/// Below the rig table: each rig scenario's limits, both streams' figures, the latency against the
/// issue's (informational) target, notes and broken limits.
pub(super) fn write_rig_details(out: &mut dyn Write, results: &[RigResult]) -> io::Result<()> {
    for r in results {
        writeln!(
            out,
            "{} [{}] (rig {}): {}",
            r.name,
            r.verdict(),
            yaws(&r.mount_yaws_deg),
            rig_limits(&r.tol)
        )?;
        write_informational(out, r.tol.informational, r.tol.note)?;
        writeln!(out, "  {}", rig_stream_line("OPTICAL_FLOW", &r.flow))?;
        writeln!(out, "  {}", rig_stream_line("OPTICAL_FLOW_RAD", &r.rad))?;
        let f = &r.flow;
        let fast = if f.x.latency_fast_ms.is_some() || f.y.latency_fast_ms.is_some() {
            format!(
                "at |flow| ≥ {FAST_DPS:.0} °/s x {} ms, y {} ms ({} messages)",
                opt(f.x.latency_fast_ms, 0),
                opt(f.y.latency_fast_ms, 0),
                f.n_fast
            )
        } else {
            format!(
                "not measurable at |flow| ≥ {FAST_DPS:.0} °/s ({} valid messages there; |flow| ≤ {:.0} °/s in this run)",
                f.n_fast, f.max_flow_dps
            )
        };
        writeln!(
            out,
            "  latency (informational, target ≤ {:.0} ms at |flow| ≥ {FAST_DPS:.0} °/s): OPTICAL_FLOW x {} ms, y {} ms over all valid messages; {fast}",
            r.tol.latency_target_ms,
            opt(f.x.latency_ms, 0),
            opt(f.y.latency_ms, 0)
        )?;
        write_remarks(out, &r.notes, &r.failures)?;
    }
    Ok(())
}

fn limits(t: &Tolerances) -> String {
    let mut s = String::new();
    let mut add = |k: &str, v: String| {
        let _ = write!(s, "{}{k} {v}", if s.is_empty() { "" } else { ", " });
    };
    if let Some(v) = t.min_valid {
        add("valid ≥", format!("{:.1} %", v * 100.0));
    }
    if let Some(v) = t.max_valid {
        add("valid reading > 2 °/s ≤", format!("{:.1} %", v * 100.0));
    }
    if let Some(v) = t.max_rel_bias {
        add("|bias| ≤", format!("{:.0} % of |truth|", v * 100.0));
    }
    if let Some(v) = t.max_sigma_dps {
        add("σ ≤", format!("{v:.0} °/s"));
    }
    if let Some(v) = t.max_cv {
        add("CV ≤", format!("{v:.2} (|truth| ≥ {:.0})", t.cv_min_dps));
    }
    if let Some(v) = t.max_outliers {
        add("out ≤", format!("{:.1} %", v * 100.0));
    }
    if let Some(v) = t.min_sign {
        add("sign ≥", format!("{:.1} %", v * 100.0));
    }
    add("rate", format!("±{:.1} %", t.max_rate_dev * 100.0));
    add("gap ≤", format!("{:.1} ms", t.max_gap_ms));
    if let Some(v) = t.max_latency_ms {
        add("lat ≤", format!("{v:.0} ms"));
    }
    s
}

/// Below the table: each scenario's limits, its OPTICAL_FLOW_RAD figures, notes and broken limits.
pub(super) fn write_details(out: &mut dyn Write, results: &[ScenarioResult]) -> io::Result<()> {
    for r in results {
        writeln!(out, "{} [{}]: {}", r.name, r.verdict(), limits(&r.tol))?;
        write_informational(out, r.tol.informational, r.tol.note)?;
        let rad = &r.rad;
        writeln!(
            out,
            "  OPTICAL_FLOW_RAD: n {}, valid {:.1} %, bias {} °/s, σ {} °/s, CV {}, {:.2} Hz, latency {} ms",
            rad.n,
            rad.valid * 100.0,
            opt(rad.bias_dps, 1),
            opt(rad.sigma_dps, 1),
            opt(rad.cv, 3),
            rad.rate_hz,
            opt(rad.latency_ms, 0)
        )?;
        let back = &r.flow.light_recovery_s;
        if !back.is_empty() {
            let worst = back.iter().flatten().copied().fold(0.0, f64::max);
            let each: Vec<String> = back
                .iter()
                .map(|b| b.map_or("-".into(), |b| format!("{b:.2}")))
                .collect();
            writeln!(
                out,
                "  after a light step (informational, target ≤ {LIGHT_RECOVERY_TARGET_S} s): OPTICAL_FLOW valid again after {worst:.2} s at most ({} s; 0 = never lost, - = not valid before it){}",
                each.join(", "),
                if worst <= LIGHT_RECOVERY_TARGET_S {
                    ""
                } else {
                    ": target missed"
                }
            )?;
        }
        write_remarks(out, &r.notes, &r.failures)?;
    }
    Ok(())
}

fn csv_row(r: &ScenarioResult, stream: &str, s: &StreamStats, mode: Mode) -> String {
    let o = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:.6}"));
    format!(
        "{},{},{},{},{},{},{:.6},{},{},{},{},{},{},{},{:.4},{:.3},{:.1},{},{},\"{}\"",
        r.name,
        stream,
        r.method,
        mode.as_str(),
        r.fe_hz,
        s.n,
        s.valid,
        o(s.raw_bias_dps),
        o(s.bias_dps),
        o(s.sigma_dps),
        o(s.cv),
        o(s.outliers),
        o(s.sign),
        o(s.mean_truth_dps),
        s.rate_hz,
        s.max_gap_ms,
        s.invalid_run_ms,
        o(s.latency_ms),
        r.verdict(),
        r.failures.join("; ").replace('"', "'")
    )
}

fn rig_csv_row(r: &RigResult, stream: &str, s: &RigStats) -> String {
    let o = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:.6}"));
    let cols = [
        r.name.to_string(),
        stream.to_string(),
        r.method.clone(),
        format!("\"{}\"", yaws(&r.mount_yaws_deg)),
        format!("{}", r.fe_hz),
        s.n.to_string(),
        s.n_moving.to_string(),
        o(s.valid),
        format!("{:.6}", s.valid_all),
        o(s.x.median_rel_err),
        o(s.y.median_rel_err),
        o(s.dir_err_median_deg),
        o(s.dir_err_p95_deg),
        o(s.dir_err_median_lagged_deg),
        o(s.mag_err_median),
        o(s.mag_err_p95),
        o(s.err_median_dps),
        o(s.err_p95_dps),
        o(s.x.raw_bias_dps),
        o(s.x.raw_sigma_dps),
        o(s.x.bias_dps),
        o(s.x.sigma_dps),
        o(s.y.raw_bias_dps),
        o(s.y.raw_sigma_dps),
        o(s.y.bias_dps),
        o(s.y.sigma_dps),
        o(s.x.latency_ms),
        o(s.y.latency_ms),
        format!("{:.4}", s.rate_hz),
        format!("{:.3}", s.max_gap_ms),
        format!("{:.1}", s.invalid_run_ms),
        r.verdict().to_string(),
        format!("\"{}\"", r.failures.join("; ").replace('"', "'")),
    ];
    cols.join(",")
}

/// `--report DIR` for rig scenarios: `check_rig.csv` (one row per scenario and stream) and
/// `NAME.csv` per scenario (`t_s,truth_x_dps,truth_y_dps,flow_x_dps,flow_y_dps,quality`).
pub(super) fn write_rig_report(dir: &Path, results: &[RigResult]) -> Result<(), CheckError> {
    if results.is_empty() {
        return Ok(());
    }
    std::fs::create_dir_all(dir).map_err(io_err(format!("creating {}", dir.display())))?;
    let path = dir.join("check_rig.csv");
    let mut text = String::from(
        "scenario,stream,method,rig,fe_hz,n,n_moving,valid,valid_all,median_rel_err_x,median_rel_err_y,dir_err_median_deg,dir_err_p95_deg,dir_err_median_lagged_deg,mag_err_median,mag_err_p95,err_median_dps,err_p95_dps,raw_bias_x_dps,raw_sigma_x_dps,bias_x_dps,sigma_x_dps,raw_bias_y_dps,raw_sigma_y_dps,bias_y_dps,sigma_y_dps,latency_x_ms,latency_y_ms,rate_hz,max_gap_ms,invalid_run_ms,verdict,failures\n",
    );
    for r in results {
        text.push_str(&rig_csv_row(r, "OPTICAL_FLOW", &r.flow));
        text.push('\n');
        text.push_str(&rig_csv_row(r, "OPTICAL_FLOW_RAD", &r.rad));
        text.push('\n');
    }
    std::fs::write(&path, text).map_err(io_err(format!("writing {}", path.display())))?;
    for r in results {
        let p = dir.join(format!("{}.csv", r.name));
        let mut s = String::from("t_s,truth_x_dps,truth_y_dps,flow_x_dps,flow_y_dps,quality\n");
        for x in &r.series {
            let (tx, ty) = x.truth.map_or((String::new(), String::new()), |(a, b)| {
                (format!("{a:.3}"), format!("{b:.3}"))
            });
            let _ = writeln!(
                s,
                "{:.6},{tx},{ty},{:.3},{:.3},{}",
                x.t, x.flow.0, x.flow.1, x.quality
            );
        }
        std::fs::write(&p, s).map_err(io_err(format!("writing {}", p.display())))?;
    }
    Ok(())
}

/// `--report DIR`: `check.csv` (one row per scenario and stream) and `NAME.csv` per scenario.
pub(super) fn write_report(
    dir: &Path,
    results: &[ScenarioResult],
    mode: Mode,
) -> Result<(), CheckError> {
    std::fs::create_dir_all(dir).map_err(io_err(format!("creating {}", dir.display())))?;
    let path = dir.join("check.csv");
    let mut w = BufWriter::new(
        File::create(&path).map_err(io_err(format!("creating {}", path.display())))?,
    );
    let werr = io_err(format!("writing {}", path.display()));
    let mut text = String::from(
        "scenario,stream,method,speed,fe_hz,n,valid,raw_bias_dps,bias_dps,sigma_dps,cv,outliers,sign,mean_truth_dps,rate_hz,max_gap_ms,invalid_run_ms,latency_ms,verdict,failures\n",
    );
    for r in results {
        text.push_str(&csv_row(r, "OPTICAL_FLOW", &r.flow, mode));
        text.push('\n');
        text.push_str(&csv_row(r, "OPTICAL_FLOW_RAD", &r.rad, mode));
        text.push('\n');
    }
    w.write_all(text.as_bytes()).map_err(werr)?;
    w.flush()
        .map_err(io_err(format!("writing {}", path.display())))?;
    for r in results {
        let p = dir.join(format!("{}.csv", r.name));
        let mut w =
            BufWriter::new(File::create(&p).map_err(io_err(format!("creating {}", p.display())))?);
        let mut s =
            String::from("t_s,truth_dps,truth_lagged_dps,flow_dps,other_dps,quality,phase,used\n");
        for x in &r.series {
            let o = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:.3}"));
            let _ = writeln!(
                s,
                "{:.6},{},{},{:.3},{:.3},{},{},{}",
                x.t,
                o(x.truth),
                o(x.truth_lagged),
                x.flow,
                x.other,
                x.quality,
                x.phase,
                u8::from(x.used)
            );
        }
        w.write_all(s.as_bytes())
            .and_then(|_| w.flush())
            .map_err(io_err(format!("writing {}", p.display())))?;
    }
    Ok(())
}
