//! The record of a flight: a top view (true and EKF tracks), the flow over time (ours as the
//! autopilot forwarded it against the true body flow, the ideal sensor's), and the track as CSV.

use std::fmt::Write as _;
use std::path::Path;

use plotters::prelude::*;

use super::{FlyError, World};

fn err(e: impl std::fmt::Display) -> FlyError {
    FlyError::Plot(e.to_string())
}

/// The series' legend, on a white box with a black border.
fn draw_legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    c: &mut ChartContext<'a, DB, CT>,
) -> Result<(), FlyError> {
    c.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)
}

/// Writes `NAME-top.png`, `NAME-flow.png` and `NAME.csv` into `dir`.
pub fn write(dir: &Path, name: &str, w: &World) -> Result<(), FlyError> {
    std::fs::create_dir_all(dir).map_err(err)?;
    crate::report::register_font();
    let t = &w.track;
    let mut csv = String::from(
        "t_s,north_m,east_m,height_m,ekf_north_m,ekf_east_m,true_flow_x,true_flow_y,our_flow_x,our_flow_y,our_quality\n",
    );
    for p in t {
        let _ = writeln!(
            csv,
            "{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.4},{:.4},{:.4},{:.4},{}",
            p.t_s,
            p.north_m,
            p.east_m,
            p.height_m,
            p.ekf_north_m,
            p.ekf_east_m,
            p.true_flow.0,
            p.true_flow.1,
            p.our_flow.0,
            p.our_flow.1,
            p.our_quality
        );
    }
    std::fs::write(dir.join(format!("{name}.csv")), csv).map_err(err)?;
    let mut poses = format!(
        "# {name}: the true poses the retinas were rendered from (totflow-hil sim --poses)\n{}\n",
        crate::pose::POSE_CSV_HEADER
    );
    for p in &w.poses {
        poses.push_str(&p.csv_row());
        poses.push('\n');
    }
    std::fs::write(dir.join(format!("{name}-poses.csv")), poses).map_err(err)?;
    if t.is_empty() {
        return Ok(());
    }
    // Top view: east right, north up, equal scales.
    let pts = |f: &dyn Fn(&super::TrackPoint) -> (f64, f64)| -> Vec<(f64, f64)> {
        t.iter()
            .map(f)
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .collect()
    };
    let truth = pts(&|p| (p.east_m, p.north_m));
    // The EKF's frame starts where it initialised: shift it onto the truth's first point.
    let ekf_raw = pts(&|p| (p.ekf_east_m, p.ekf_north_m));
    let first = t.iter().find(|p| p.ekf_north_m.is_finite());
    let ekf: Vec<(f64, f64)> = match first {
        Some(f) => ekf_raw
            .iter()
            .map(|e| {
                (
                    e.0 - f.ekf_east_m + f.east_m,
                    e.1 - f.ekf_north_m + f.north_m,
                )
            })
            .collect(),
        None => Vec::new(),
    };
    let all: Vec<&(f64, f64)> = truth.iter().chain(&ekf).collect();
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in &all {
        x0 = x0.min(p.0);
        x1 = x1.max(p.0);
        y0 = y0.min(p.1);
        y1 = y1.max(p.1);
    }
    let half = ((x1 - x0).max(y1 - y0) / 2.0 + 0.5).max(1.0);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let path = dir.join(format!("{name}-top.png"));
    {
        let root = BitMapBackend::new(&path, (700, 700)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let mut c = ChartBuilder::on(&root)
            .caption(format!("{name}: top view (m)"), ("sans-serif", 20))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(cx - half..cx + half, cy - half..cy + half)
            .map_err(err)?;
        c.configure_mesh()
            .x_desc("east (m)")
            .y_desc("north (m)")
            .draw()
            .map_err(err)?;
        c.draw_series(LineSeries::new(truth.iter().copied(), BLUE.stroke_width(2)))
            .map_err(err)?
            .label(match w.autopilot {
                super::Autopilot::ArduPilot => "true track (SIM_STATE)",
                super::Autopilot::Px4 => "true track (HIL_STATE_QUATERNION)",
            })
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLUE));
        c.draw_series(LineSeries::new(ekf.iter().copied(), RED))
            .map_err(err)?
            .label("EKF track (LOCAL_POSITION_NED)")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RED));
        draw_legend(&mut c)?;
        root.present().map_err(err)?;
    }
    let path = dir.join(format!("{name}-flow.png"));
    let t_end = t.last().map_or(1.0, |p| p.t_s);
    let series = |f: &dyn Fn(&super::TrackPoint) -> f64| -> Vec<(f64, f64)> {
        t.iter()
            .map(|p| (p.t_s, f(p)))
            .filter(|p| p.1.is_finite())
            .collect()
    };
    let root = BitMapBackend::new(&path, (1000, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let panels = root.split_evenly((2, 1));
    for (k, (area, axis)) in panels.iter().zip(["x", "y"]).enumerate() {
        let tr = series(&|p| if k == 0 { p.true_flow.0 } else { p.true_flow.1 });
        let ours = series(&|p| {
            if p.our_quality == 0 {
                f64::NAN
            } else if k == 0 {
                p.our_flow.0
            } else {
                p.our_flow.1
            }
        });
        let lim = tr
            .iter()
            .chain(&ours)
            .map(|p| p.1.abs())
            .fold(0.2, f64::max)
            .min(5.0);
        let mut c = ChartBuilder::on(area)
            .caption(
                format!("{name}: flow_rate_{axis} (rad/s)"),
                ("sans-serif", 16),
            )
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(45)
            .build_cartesian_2d(0.0..t_end, -lim..lim)
            .map_err(err)?;
        c.configure_mesh().x_desc("t (s)").draw().map_err(err)?;
        c.draw_series(LineSeries::new(tr, BLUE))
            .map_err(err)?
            .label("ideal (true body flow)")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLUE));
        c.draw_series(ours.into_iter().map(|p| Circle::new(p, 1, RED.filled())))
            .map_err(err)?
            .label(match w.autopilot {
                super::Autopilot::ArduPilot => {
                    "totflow (as the autopilot forwarded it, quality > 0)"
                }
                super::Autopilot::Px4 => {
                    "totflow (as PX4 took it: its OPTICAL_FLOW_RAD, quality > 0)"
                }
            })
            .legend(|(x, y)| Circle::new((x + 10, y), 2, RED.filled()));
        draw_legend(&mut c)?;
    }
    root.present().map_err(err)?;
    Ok(())
}
