//! `totflow-hil report`: the paper replica regenerates from one command.
use std::process::Command;

#[test]
fn report_writes_plots_data_and_a_summary_beside_the_papers_numbers() {
    let dir = std::env::temp_dir().join(format!("totflow-report-{}", std::process::id()));
    let out = Command::new(env!("CARGO_BIN_EXE_totflow-hil"))
        .args(["report", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in ["fig5.png", "fig6.png", "flight.png", "errors.png"] {
        let b = std::fs::read(dir.join(f)).unwrap();
        assert!(b.len() > 10_000 && b.starts_with(b"\x89PNG"), "{f}");
    }
    let md = std::fs::read_to_string(dir.join("summary.md")).unwrap();
    for needle in [
        "## Fig. 5",
        "## Fig. 6",
        "## Table 1",
        "| 43 |",
        "| 1195 |",
        "6e-7",
        "fused",
    ] {
        assert!(md.contains(needle), "summary lacks {needle}");
    }
    // Table 1: 4 rates × 3 methods; Fig. 6: 21 steps × 3 series.
    let t1 = std::fs::read_to_string(dir.join("table1.csv")).unwrap();
    assert_eq!(t1.lines().count(), 1 + 12);
    let f6 = std::fs::read_to_string(dir.join("fig6.csv")).unwrap();
    assert_eq!(f6.lines().count(), 1 + 21 * 3);
    // Cross-correlation at 500 Hz on the steps: the fused output within 3 % of every step ≥ 50 °/s.
    for l in f6.lines().filter(|l| l.starts_with("fused,")) {
        let v: Vec<f64> = l
            .split(',')
            .skip(1)
            .map(|x| x.parse().unwrap_or(f64::NAN))
            .collect();
        let (truth, mean) = (v[0], v[2]);
        if truth >= 50.0 {
            assert!((mean / truth - 1.0).abs() < 0.03, "{l}");
        }
    }
}
