//! Signal helpers shared by the simulator's tests: mean, standard deviation, lagged correlation,
//! the lag of best correlation and the paper's band-pass.

pub fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

pub fn std(x: &[f64]) -> f64 {
    let m = mean(x);
    (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / x.len() as f64).sqrt()
}

/// Pearson correlation of x[t] with y[t + lag].
pub fn corr_at(x: &[f64], y: &[f64], lag: usize) -> f64 {
    let n = x.len() - lag;
    let (a, b) = (&x[..n], &y[lag..lag + n]);
    let (ma, mb) = (mean(a), mean(b));
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for i in 0..n {
        let (da, db) = (a[i] - ma, b[i] - mb);
        sab += da * db;
        saa += da * da;
        sbb += db * db;
    }
    sab / (saa * sbb).sqrt()
}

/// Lag (samples, refined by a parabola through the peak and its neighbours) of the best correlation
/// of y behind x, in 0..=max_lag, and the peak correlation.
pub fn best_lag(x: &[f64], y: &[f64], max_lag: usize) -> (f64, f64) {
    let rho: Vec<f64> = (0..=max_lag).map(|l| corr_at(x, y, l)).collect();
    let (i, &peak) =
        rho.iter().enumerate().fold(
            (0, &f64::MIN),
            |best, c| if c.1 > best.1 { c } else { best },
        );
    if i == 0 || i == max_lag {
        return (i as f64, peak);
    }
    let (a, b, c) = (rho[i - 1], rho[i], rho[i + 1]);
    let den = a - 2.0 * b + c;
    let offset = if den < 0.0 { 0.5 * (a - c) / den } else { 0.0 };
    (i as f64 + offset, peak)
}

/// The paper's band-pass in its simplest form (first-order high-pass at 3 Hz, first-order low-pass at
/// 30 Hz), the same on every signal so it leaves the delays between them unchanged: without it the 1/f
/// texture's slow components make the correlation peak too flat to locate to the millisecond.
pub fn band_pass(x: &[f64], fe: f64) -> Vec<f64> {
    let a_hp = (-2.0 * std::f64::consts::PI * 3.0 / fe).exp();
    let a_lp = 1.0 - (-2.0 * std::f64::consts::PI * 30.0 / fe).exp();
    let (mut slow, mut y) = (x[0], 0.0);
    x.iter()
        .map(|&v| {
            slow = a_hp * slow + (1.0 - a_hp) * v;
            y += a_lp * ((v - slow) - y);
            y
        })
        .collect()
}
