//! Replay v1: writer/reader round trip and the reader's handling of malformed rows.

use std::io::Cursor;

use totflow_core::TimeUs;
use totflow_core::wire::replay::RowError;
use totflow_hil::replay::{ReplayError, ReplayReader, ReplayWriter, RowReason};
use totflow_hil::scenario::{Scenario, SimOptions};
use totflow_hil::{Sample, SimSample};

fn reader(text: &str) -> ReplayReader<Cursor<Vec<u8>>> {
    ReplayReader::new(Cursor::new(text.as_bytes().to_vec()), "bad.csv").unwrap()
}

#[test]
fn round_trip_recovers_every_code_and_time() {
    let samples: Vec<SimSample> = Scenario::by_name("paper-flight")
        .unwrap()
        .simulator(&SimOptions {
            duration_s: Some(1.0),
            ..SimOptions::default()
        })
        .unwrap()
        .collect();
    let mut w = ReplayWriter::new(
        Vec::new(),
        &["a comment\nspanning two lines".to_string()],
        &["of_true_dps"],
    )
    .unwrap();
    for s in &samples {
        w.write(&s.sample, &[s.truth.of_dps]).unwrap();
    }
    let bytes = w.finish().unwrap();
    let text = String::from_utf8(bytes.clone()).unwrap();
    assert!(text.starts_with("# a comment\n# spanning two lines\nt_s,p0,"));
    let mut r = ReplayReader::new(Cursor::new(bytes), "mem.csv")
        .unwrap()
        .strict(true);
    assert_eq!(r.extra_columns(), ["of_true_dps".to_string()]);
    let mut n = 0;
    while let Some(row) = r.next_sample() {
        let got = row.unwrap();
        let want = &samples[n];
        // Bit for bit: the same sample a board's frame would give.
        assert_eq!(got, want.sample);
        for k in 0..12 {
            assert_eq!((got.px[k] * 1023.0).round() as u16, want.codes[k]);
        }
        let of: f64 = r.last_extras()[0].parse().unwrap();
        assert!((of - want.truth.of_dps).abs() < 1e-9);
        n += 1;
    }
    assert_eq!(n, samples.len());
    assert_eq!(r.rows_ok(), n as u64);
}

const HEADER: &str = "t_s,p0,p1,p2,p3,p4,p5,p6,p7,p8,p9,p10,p11,note";

fn row(t: f64, v: f64, note: &str) -> String {
    let mut s = format!("{t}");
    for _ in 0..12 {
        s.push_str(&format!(",{v}"));
    }
    s.push_str(&format!(",{note}"));
    s
}

fn bad_file() -> String {
    [
        "# recorded on the bench".to_string(),
        "# second comment".to_string(),
        HEADER.to_string(),                                      // line 3
        row(0.000, 0.5, "ok"),                                   // 4
        "0.001,0.5,0.5".to_string(),                             // 5: too few columns
        row(0.002, 0.5, "ok").replace("0.002,0.5", "0.002,abc"), // 6: not a number
        row(0.003, 0.5, "ok").replacen(",0.5", ",NaN", 1),       // 7: NaN
        row(0.004, 1.5, "ok"),                                   // 8: out of range
        row(-0.0005, 0.5, "ok"),                                 // 9: time going backwards
        String::new(),                                           // 10: blank, skipped
        row(0.005, 0.25, "ok"),                                  // 11
        row(0.005, 0.25, "ok"),                                  // 12: same time again
        "# late comment".to_string(),                            // 13
        row(0.006, -0.1, "x"),                                   // 14: below 0
        row(0.007, 0.75, "last"),                                // 15
    ]
    .join("\n")
        + "\n"
}

#[test]
fn lenient_reader_reports_each_bad_row_with_line_and_reason_and_goes_on() {
    let results: Vec<Result<Sample, ReplayError>> = reader(&bad_file()).collect();
    let mut good = Vec::new();
    let mut bad = Vec::new();
    for r in results {
        match r {
            Ok(s) => good.push(s.t.0),
            Err(ReplayError::Row(e)) => bad.push((e.line, e.reason.clone(), e.to_string())),
            Err(e) => panic!("unexpected {e}"),
        }
    }
    assert_eq!(good, vec![0, 5_000, 7_000]);
    let lines: Vec<u64> = bad.iter().map(|b| b.0).collect();
    assert_eq!(lines, vec![5, 6, 7, 8, 9, 12, 13, 14]);
    let codec = |r: &RowReason| match r {
        RowReason::Row { error, .. } => *error,
        RowReason::NotUtf8 => panic!("not utf-8"),
    };
    assert_eq!(
        codec(&bad[0].1),
        RowError::ColumnCount {
            found: 3,
            expected: 14
        }
    );
    assert_eq!(
        bad[1].1,
        RowReason::Row {
            error: RowError::NotANumber { column: 1 },
            text: Some("abc".into())
        }
    );
    assert_eq!(codec(&bad[2].1), RowError::NotFinite { column: 1 });
    assert_eq!(
        codec(&bad[3].1),
        RowError::OutOfRange {
            column: 1,
            value: 1.5
        }
    );
    assert_eq!(
        codec(&bad[4].1),
        RowError::TimeNotIncreasing {
            t: TimeUs(-500),
            previous: TimeUs(0)
        }
    );
    assert!(matches!(
        codec(&bad[5].1),
        RowError::TimeNotIncreasing { .. }
    ));
    assert_eq!(codec(&bad[6].1), RowError::CommentAfterHeader);
    assert!(matches!(codec(&bad[7].1), RowError::OutOfRange { value, .. } if value == -0.1));
    assert!(
        bad[1].2.ends_with("p0: not a number: \"abc\""),
        "{}",
        bad[1].2
    );
    // Messages name the file, the line and the reason.
    assert_eq!(
        bad[0].2,
        "bad.csv:5: wrong column count: 3 fields, header has 14"
    );
    assert!(
        bad[4].2.starts_with("bad.csv:9: time going backwards"),
        "{}",
        bad[4].2
    );
    assert!(bad[2].2.contains("NaN"));
}

#[test]
fn strict_reader_stops_at_the_first_bad_row() {
    let mut r = reader(&bad_file()).strict(true);
    assert!(r.next_sample().unwrap().is_ok());
    match r.next_sample() {
        Some(Err(ReplayError::Row(e))) => assert_eq!(e.line, 5),
        other => panic!("expected a row error, got {other:?}"),
    }
    assert!(r.next_sample().is_none());
    assert_eq!((r.rows_ok(), r.rows_bad()), (1, 1));
}

#[test]
fn header_problems_and_missing_files_are_errors_not_panics() {
    let err = |text: &str| match ReplayReader::new(Cursor::new(text.as_bytes().to_vec()), "h.csv") {
        Err(e) => e.to_string(),
        Ok(_) => panic!("accepted {text:?}"),
    };
    assert!(err("").contains("no header"));
    assert!(err("# only a comment\n").contains("no header"));
    assert!(err("t_s,p0,p1\n0,0,0\n").starts_with("h.csv:1: bad header"));
    assert!(
        err("# c\nt_s,p1,p0,p2,p3,p4,p5,p6,p7,p8,p9,p10,p11\n").starts_with("h.csv:2: bad header")
    );
    // Jitter of tens of µs is fine; whitespace and CRLF too.
    let ok = format!(
        "{}\r\n0.000013 , {}\r\n0.001041,{}\r\n",
        &HEADER[..HEADER.len() - 5],
        ["0.1"; 12].join(","),
        ["1"; 12].join(",")
    );
    let rows: Vec<_> = reader(&ok).collect();
    assert_eq!(rows.len(), 2);
    assert!(rows.iter().all(|r| r.is_ok()), "{rows:?}");
    // A byte-order mark before the header (spreadsheet exports) is accepted.
    let bom = format!(
        "\u{feff}{}\n0.0,{}\n",
        &HEADER[..HEADER.len() - 5],
        ["0.5"; 12].join(",")
    );
    assert_eq!(reader(&bom).filter(|r| r.is_ok()).count(), 1);
    match ReplayReader::open("/nonexistent/dir/replay.csv") {
        Err(ReplayError::Io { path, .. }) => assert!(path.ends_with("replay.csv")),
        _ => panic!("expected an I/O error"),
    }
    // Non-UTF-8 bytes in a row are a row error.
    let mut bytes = format!("{}\n", &HEADER[..HEADER.len() - 5]).into_bytes();
    bytes.extend_from_slice(b"0.0,\xff\xfe\n");
    let mut r = ReplayReader::new(Cursor::new(bytes), "u.csv").unwrap();
    assert!(
        matches!(r.next_sample(), Some(Err(ReplayError::Row(e))) if e.reason == RowReason::NotUtf8)
    );
}
