//! What `check` prints and writes: the one-row-per-scenario table ([`header`], [`row`]), each
//! scenario's limits, notes and broken limits below it, and the `--report` CSV files. Formatting
//! only: every number comes from [`super::ScenarioResult`].

use std::fmt::Write as _;
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::Path;

use super::stats::StreamStats;
use super::tolerances::Tolerances;
use super::{CheckError, Mode, ScenarioResult, io_err};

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
    add("rate", format!("±{:.0} %", t.max_rate_dev * 100.0));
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
        if r.tol.informational && !r.tol.note.is_empty() {
            writeln!(out, "  informational: {}", r.tol.note)?;
        }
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
        for n in &r.notes {
            writeln!(out, "  {n}")?;
        }
        for f in &r.failures {
            writeln!(out, "  ✗ {f}")?;
        }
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
        let mut s = String::from("t_s,truth_dps,truth_lagged_dps,flow_dps,quality,phase,used\n");
        for x in &r.series {
            let o = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:.3}"));
            let _ = writeln!(
                s,
                "{:.6},{},{},{:.3},{},{},{}",
                x.t,
                o(x.truth),
                o(x.truth_lagged),
                x.flow,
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
