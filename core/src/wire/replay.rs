//! One row of a replay file v1 (`files.md`): `t_s,p0,…,p11[,more columns]`.
//!
//! Pure text codec, no I/O and no allocation: [`Header::parse`] checks the header line,
//! [`RowParser::parse`] turns one data line into a [`Sample`] (or says exactly what is wrong
//! with it), [`format_row`] writes a sample as a line. Reading a file line by line, numbering
//! lines, skipping comments before the header and the strict / skip policy belong to the callers.
//!
//! Time: `t_s` is read as seconds and kept in whole microseconds (the core's [`TimeUs`]); rows
//! must increase strictly at that resolution. [`format_row`] writes the time with exactly 6
//! decimals and each value in the shortest form that reads back as the same `f32`, so a written
//! sample reads back bit for bit (a replay of a simulation gives the estimator exactly the values
//! a virtual board's frames would).

use core::fmt;

use crate::estimator::Sample;
use crate::retina::N_PIXELS;
use crate::time::TimeUs;

/// The 13 mandatory columns, in order.
pub const REQUIRED_COLUMNS: [&str; 1 + N_PIXELS] = [
    "t_s", "p0", "p1", "p2", "p3", "p4", "p5", "p6", "p7", "p8", "p9", "p10", "p11",
];

/// A replay header: the mandatory columns, then `extra` more named ones.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// Columns after the mandatory 13.
    pub extra: usize,
}

/// A header line that is not a replay v1 header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HeaderError;

impl fmt::Display for HeaderError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "expected it to start with \"t_s,p0,…,p11\"")
    }
}

impl Header {
    /// Parses a header line (surrounding whitespace and a UTF-8 byte-order mark ignored).
    pub fn parse(line: &str) -> Result<Header, HeaderError> {
        let line = line.trim_start_matches('\u{feff}').trim();
        let mut n = 0usize;
        for (i, col) in line.split(',').map(str::trim).enumerate() {
            if i < REQUIRED_COLUMNS.len() && col != REQUIRED_COLUMNS[i] {
                return Err(HeaderError);
            }
            n += 1;
        }
        if n < REQUIRED_COLUMNS.len() {
            return Err(HeaderError);
        }
        Ok(Header {
            extra: n - REQUIRED_COLUMNS.len(),
        })
    }

    /// Total number of columns.
    pub fn columns(&self) -> usize {
        REQUIRED_COLUMNS.len() + self.extra
    }
}

/// Why a data row was rejected. `column` is the 0-based column index (0 = `t_s`, 1..=12 =
/// `p0..p11`); callers name it with [`REQUIRED_COLUMNS`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RowError {
    /// Not as many fields as header columns.
    ColumnCount {
        /// Fields found.
        found: usize,
        /// Columns in the header.
        expected: usize,
    },
    /// A field that is not a number.
    NotANumber {
        /// Column index.
        column: usize,
    },
    /// NaN or infinite.
    NotFinite {
        /// Column index.
        column: usize,
    },
    /// A pixel value outside [0, 1].
    OutOfRange {
        /// Column index.
        column: usize,
        /// The value.
        value: f64,
    },
    /// `t_s` outside ±2⁶³ µs.
    TimeOutOfRange {
        /// The value, s.
        t_s: f64,
    },
    /// `t_s` not greater than the previous good row's, at 1 µs resolution.
    TimeNotIncreasing {
        /// This row's time.
        t: TimeUs,
        /// Previous good row's time.
        previous: TimeUs,
    },
    /// A `#` comment after the header (comments are only allowed before it).
    CommentAfterHeader,
}

/// The name of mandatory column `i` (`"t_s"`, `"p0"`…), or `"extra"`.
pub fn column_name(i: usize) -> &'static str {
    REQUIRED_COLUMNS.get(i).copied().unwrap_or("extra")
}

impl fmt::Display for RowError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            RowError::ColumnCount { found, expected } => {
                write!(
                    f,
                    "wrong column count: {found} fields, header has {expected}"
                )
            }
            RowError::NotANumber { column } => write!(f, "{}: not a number", column_name(column)),
            RowError::NotFinite { column } => write!(f, "{}: NaN or infinite", column_name(column)),
            RowError::OutOfRange { column, value } => {
                write!(f, "{}: {value} is outside [0, 1]", column_name(column))
            }
            RowError::TimeOutOfRange { t_s } => write!(f, "t_s: {t_s} s is out of range"),
            RowError::TimeNotIncreasing { t, previous } => write!(
                f,
                "time going backwards: t_s = {} after {} (must increase strictly)",
                Secs(t),
                Secs(previous)
            ),
            RowError::CommentAfterHeader => {
                write!(
                    f,
                    "comment after the header (comments are allowed only before it)"
                )
            }
        }
    }
}

/// Parses data rows of one file, keeping the previous good row's time (rows must increase).
#[derive(Debug, Clone)]
pub struct RowParser {
    columns: usize,
    previous: Option<TimeUs>,
}

impl RowParser {
    /// A parser for rows under `header`.
    pub fn new(header: Header) -> Self {
        RowParser {
            columns: header.columns(),
            previous: None,
        }
    }

    /// Parses one data line (trimmed; must not be empty). Extra columns are counted, not read.
    pub fn parse(&mut self, line: &str) -> Result<Sample, RowError> {
        let line = line.trim();
        if line.starts_with('#') {
            return Err(RowError::CommentAfterHeader);
        }
        let found = line.split(',').count();
        if found != self.columns {
            return Err(RowError::ColumnCount {
                found,
                expected: self.columns,
            });
        }
        let mut fields = line.split(',').map(str::trim).enumerate();
        let mut number = || -> Result<(usize, f64), RowError> {
            // `found == columns >= 13`, so the first 13 fields exist.
            let (i, text) = fields.next().ok_or(RowError::ColumnCount {
                found,
                expected: self.columns,
            })?;
            let x: f64 = text
                .parse()
                .map_err(|_| RowError::NotANumber { column: i })?;
            if !x.is_finite() {
                return Err(RowError::NotFinite { column: i });
            }
            Ok((i, x))
        };
        let (_, t_s) = number()?;
        let t_us = libm::round(t_s * 1e6);
        if !(-9.2e18..9.2e18).contains(&t_us) {
            return Err(RowError::TimeOutOfRange { t_s });
        }
        let t = TimeUs(t_us as i64);
        let mut px = [0.0f32; N_PIXELS];
        for p in px.iter_mut() {
            let (i, x) = number()?;
            if !(0.0..=1.0).contains(&x) {
                return Err(RowError::OutOfRange {
                    column: i,
                    value: x,
                });
            }
            *p = x as f32;
        }
        if let Some(previous) = self.previous
            && t <= previous
        {
            return Err(RowError::TimeNotIncreasing { t, previous });
        }
        self.previous = Some(t);
        Ok(Sample { t, px })
    }
}

/// A time in µs shown as seconds with exactly 6 decimals (`-0.000001`, `12.345678`).
#[derive(Debug, Clone, Copy)]
pub struct Secs(pub TimeUs);

impl fmt::Display for Secs {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let us = self.0.0;
        let sign = if us < 0 { "-" } else { "" };
        let a = us.unsigned_abs();
        write!(f, "{sign}{}.{:06}", a / 1_000_000, a % 1_000_000)
    }
}

/// Writes `t_s,p0,…,p11` of `s` (no extra columns, no newline): time exactly in µs, values in
/// their shortest exact form. Values are written as they are, NaN included (tests make bad files with it).
pub fn format_row(s: &Sample, out: &mut impl fmt::Write) -> fmt::Result {
    write!(out, "{}", Secs(s.t))?;
    for v in &s.px {
        write!(out, ",{v}")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::frame::code_value;
    use alloc::string::String;

    #[test]
    fn header_rules() {
        let h = Header::parse("\u{feff}t_s,p0,p1,p2,p3,p4,p5,p6,p7,p8,p9,p10,p11,of_true_dps\r")
            .unwrap();
        assert_eq!(h.extra, 1);
        assert_eq!(h.columns(), 14);
        assert!(Header::parse("t_s,p0,p1").is_err());
        assert!(Header::parse("t,p0,p1,p2,p3,p4,p5,p6,p7,p8,p9,p10,p11").is_err());
    }

    #[test]
    fn rows_round_trip_exactly_and_bad_rows_say_why() {
        let h = Header::parse("t_s,p0,p1,p2,p3,p4,p5,p6,p7,p8,p9,p10,p11").unwrap();
        let mut p = RowParser::new(h);
        for (i, t_us) in [0i64, 1, 999_999, 1_000_000, 123_456_789]
            .into_iter()
            .enumerate()
        {
            let mut px = [0.0f32; N_PIXELS];
            for (k, v) in px.iter_mut().enumerate() {
                *v = code_value(((i * 97 + k * 89) % 1024) as u16);
            }
            let s = Sample {
                t: TimeUs(t_us),
                px,
            };
            let mut line = String::new();
            format_row(&s, &mut line).unwrap();
            assert_eq!(p.parse(&line), Ok(s), "{line}");
        }
        let mut line = String::new();
        format_row(
            &Sample {
                t: TimeUs(-1),
                px: [0.5; 12],
            },
            &mut line,
        )
        .unwrap();
        assert!(line.starts_with("-0.000001,0.5,"), "{line}");
        let mut p = RowParser::new(h);
        let row = |t: &str, v: &str| {
            let mut s = String::from(t);
            for k in 0..12 {
                s.push(',');
                s.push_str(if k == 3 { v } else { "0.5" });
            }
            s
        };
        assert_eq!(
            p.parse(&row("1.0", "x")),
            Err(RowError::NotANumber { column: 4 })
        );
        assert_eq!(
            p.parse(&row("1.0", "NaN")),
            Err(RowError::NotFinite { column: 4 })
        );
        assert_eq!(
            p.parse(&row("1.0", "1.5")),
            Err(RowError::OutOfRange {
                column: 4,
                value: 1.5
            })
        );
        assert_eq!(
            p.parse("1.0,0.5"),
            Err(RowError::ColumnCount {
                found: 2,
                expected: 13
            })
        );
        assert_eq!(p.parse("# late"), Err(RowError::CommentAfterHeader));
        assert!(p.parse(&row("1.0", "0.5")).is_ok());
        assert_eq!(
            p.parse(&row("1.0000001", "0.5")),
            Err(RowError::TimeNotIncreasing {
                t: TimeUs(1_000_000),
                previous: TimeUs(1_000_000)
            })
        );
        assert!(p.parse(&row("1e300", "0.5")).is_err());
        let e = alloc::format!(
            "{}",
            RowError::OutOfRange {
                column: 4,
                value: 1.5
            }
        );
        assert_eq!(e, "p3: 1.5 is outside [0, 1]");
    }
}
