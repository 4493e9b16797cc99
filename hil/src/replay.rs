//! Replay file v1 (`spec/files.md`): writer and reader.
//!
//! ```text
//! # comments, only before the header
//! t_s,p0,p1,p2,p3,p4,p5,p6,p7,p8,p9,p10,p11[,more named columns]
//! 0.000000,0.412512,…
//! ```
//! The reader checks every row (column count, numbers, NaN, values in [0, 1], strictly increasing time)
//! and reports bad rows with the file, the line number and the reason. In strict mode the first bad row
//! ends the stream; otherwise bad rows are reported and skipped and the stream goes on.

use std::fmt::{self, Write as _};
use std::fs::File;
use std::io::{self, BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::sample::{ADC_FULL_SCALE, N_PIXELS, Sample};

/// The 13 mandatory columns.
pub const REQUIRED_COLUMNS: [&str; 1 + N_PIXELS] = [
    "t_s", "p0", "p1", "p2", "p3", "p4", "p5", "p6", "p7", "p8", "p9", "p10", "p11",
];

/// Why a row was rejected.
#[derive(Debug, Clone, PartialEq)]
pub enum RowReason {
    /// Not as many fields as header columns.
    ColumnCount {
        /// Fields found.
        found: usize,
        /// Columns in the header.
        expected: usize,
    },
    /// A field that is not a number.
    NotANumber {
        /// Column name.
        column: String,
        /// The field's text.
        text: String,
    },
    /// NaN or infinite.
    NotFinite {
        /// Column name.
        column: String,
    },
    /// A pixel value outside [0, 1].
    OutOfRange {
        /// Column name.
        column: String,
        /// The value.
        value: f64,
    },
    /// `t_s` not greater than the previous good row's.
    TimeNotIncreasing {
        /// This row's time.
        t_s: f64,
        /// Previous good row's time.
        previous_t_s: f64,
    },
    /// A `#` comment after the header (comments are only allowed before it).
    CommentAfterHeader,
    /// The line is not valid UTF-8.
    NotUtf8,
}

impl fmt::Display for RowReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RowReason::ColumnCount { found, expected } => {
                write!(
                    f,
                    "wrong column count: {found} fields, header has {expected}"
                )
            }
            RowReason::NotANumber { column, text } => write!(f, "{column}: not a number: {text:?}"),
            RowReason::NotFinite { column } => write!(f, "{column}: NaN or infinite"),
            RowReason::OutOfRange { column, value } => {
                write!(f, "{column}: {value} is outside [0, 1]")
            }
            RowReason::TimeNotIncreasing { t_s, previous_t_s } => write!(
                f,
                "time going backwards: t_s = {t_s} after {previous_t_s} (must increase strictly)"
            ),
            RowReason::CommentAfterHeader => {
                write!(
                    f,
                    "comment after the header (comments are allowed only before it)"
                )
            }
            RowReason::NotUtf8 => write!(f, "not valid UTF-8"),
        }
    }
}

/// A rejected row: where and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}:{line}: {reason}", path.display())]
pub struct RowError {
    /// File (or stream name).
    pub path: PathBuf,
    /// 1-based line number.
    pub line: u64,
    /// Why.
    pub reason: RowReason,
}

/// Errors of the replay reader and writer.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// Cannot open, read or write.
    #[error("{}: {source}", path.display())]
    Io {
        /// File.
        path: PathBuf,
        /// The I/O error.
        source: io::Error,
    },
    /// No header, or a header without the mandatory columns.
    #[error("{}:{line}: bad header: {reason}", path.display())]
    Header {
        /// File.
        path: PathBuf,
        /// Line of the header (or of the end of file when missing).
        line: u64,
        /// What is wrong.
        reason: String,
    },
    /// A bad row.
    #[error(transparent)]
    Row(#[from] RowError),
}

/// Write each comment as `# ` lines (newlines inside a comment start new comment lines).
fn write_comments(out: &mut impl Write, comments: &[String]) -> io::Result<()> {
    for c in comments {
        for l in c.lines() {
            writeln!(out, "# {l}")?;
        }
    }
    Ok(())
}

/// Writes replay v1 files.
pub struct ReplayWriter<W: Write> {
    out: W,
    extra: usize,
    line: String,
    /// `{:.6}` of every 10-bit code's value `c / 1023`: the values the simulator writes, formatted once.
    code_text: Vec<String>,
}

impl ReplayWriter<BufWriter<File>> {
    /// Create `path` and write the comments and the header.
    pub fn create(
        path: &Path,
        comments: &[String],
        extra_columns: &[&str],
    ) -> Result<Self, ReplayError> {
        let io = |source| ReplayError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::create(path).map_err(io)?;
        Self::new(BufWriter::new(file), comments, extra_columns).map_err(io)
    }
}

impl<W: Write> ReplayWriter<W> {
    /// Write comments (each becomes a `# ` line; newlines inside are split) and the header.
    pub fn new(mut out: W, comments: &[String], extra_columns: &[&str]) -> io::Result<Self> {
        write_comments(&mut out, comments)?;
        let mut header = REQUIRED_COLUMNS.join(",");
        for e in extra_columns {
            header.push(',');
            header.push_str(e);
        }
        writeln!(out, "{header}")?;
        let full = f32::from(ADC_FULL_SCALE);
        Ok(Self {
            out,
            extra: extra_columns.len(),
            line: String::with_capacity(256),
            code_text: (0..=ADC_FULL_SCALE)
                .map(|c| format!("{:.6}", f32::from(c) / full))
                .collect(),
        })
    }

    /// Write one row: time with µs resolution, values with 6 decimals (enough to recover a 10-bit
    /// code), then the extra columns (as many as declared; missing ones are written empty).
    /// Values are written as they are, NaN included: the writer is also used to make bad files.
    pub fn write(&mut self, s: &Sample, extra: &[f64]) -> io::Result<()> {
        self.line.clear();
        // Writing to a String cannot fail.
        let _ = write!(self.line, "{:.6}", s.t_s);
        let full = f32::from(ADC_FULL_SCALE);
        for &v in &s.v {
            // Fast path for exact code values; anything else (glitches, other sources) is formatted.
            let code = (v * full).round();
            if (0.0..=full).contains(&code) && code / full == v {
                self.line.push(',');
                self.line.push_str(&self.code_text[code as usize]);
            } else {
                let _ = write!(self.line, ",{v:.6}");
            }
        }
        for i in 0..self.extra {
            match extra.get(i) {
                Some(x) => {
                    let _ = write!(self.line, ",{x}");
                }
                None => self.line.push(','),
            }
        }
        self.line.push('\n');
        self.out.write_all(self.line.as_bytes())
    }

    /// Flush and hand back the writer.
    pub fn finish(mut self) -> io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}

/// Reads replay v1 files. Iterate it: `Result<Sample, ReplayError>` per row.
pub struct ReplayReader<R: BufRead> {
    input: R,
    path: PathBuf,
    strict: bool,
    columns: Vec<String>,
    line_no: u64,
    previous_t_s: Option<f64>,
    buf: Vec<u8>,
    extras: Vec<String>,
    done: bool,
    rows_ok: u64,
    rows_bad: u64,
}

impl ReplayReader<BufReader<File>> {
    /// Open `path` and read up to the header. Lenient (report-and-skip) by default.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, ReplayError> {
        let path = path.as_ref();
        let file = File::open(path).map_err(|source| ReplayError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::new(BufReader::new(file), path)
    }
}

impl<R: BufRead> ReplayReader<R> {
    /// Read from any buffered input; `path` names it in messages.
    pub fn new(mut input: R, path: impl Into<PathBuf>) -> Result<Self, ReplayError> {
        let path = path.into();
        let mut line_no = 0;
        let mut buf = Vec::new();
        loop {
            buf.clear();
            let n = input
                .read_until(b'\n', &mut buf)
                .map_err(|source| ReplayError::Io {
                    path: path.clone(),
                    source,
                })?;
            if n == 0 {
                return Err(ReplayError::Header {
                    path,
                    line: line_no,
                    reason: "no header before the end of the file".into(),
                });
            }
            line_no += 1;
            let text = String::from_utf8_lossy(&buf);
            // A UTF-8 byte-order mark (spreadsheet exports) is not part of the first line.
            let text = text.trim_start_matches('\u{feff}').trim();
            if text.is_empty() || text.starts_with('#') {
                continue;
            }
            let columns: Vec<String> = text.split(',').map(|c| c.trim().to_string()).collect();
            if columns.len() < REQUIRED_COLUMNS.len()
                || columns.iter().zip(REQUIRED_COLUMNS).any(|(c, r)| c != r)
            {
                return Err(ReplayError::Header {
                    path,
                    line: line_no,
                    reason: format!(
                        "expected it to start with {:?}, got {text:?}",
                        REQUIRED_COLUMNS.join(",")
                    ),
                });
            }
            return Ok(Self {
                input,
                path,
                strict: false,
                columns,
                line_no,
                previous_t_s: None,
                buf,
                extras: Vec::new(),
                done: false,
                rows_ok: 0,
                rows_bad: 0,
            });
        }
    }

    /// Strict mode: the first bad row is returned as an error and ends the stream.
    pub fn strict(mut self, strict: bool) -> Self {
        self.strict = strict;
        self
    }

    /// Header columns (the 13 mandatory ones and any extra ones).
    pub fn columns(&self) -> &[String] {
        &self.columns
    }

    /// Names of the extra columns.
    pub fn extra_columns(&self) -> &[String] {
        &self.columns[REQUIRED_COLUMNS.len()..]
    }

    /// Raw text of the extra columns of the last good row (the reader does not interpret them).
    pub fn last_extras(&self) -> &[String] {
        &self.extras
    }

    /// Good rows so far.
    pub fn rows_ok(&self) -> u64 {
        self.rows_ok
    }

    /// Bad rows so far.
    pub fn rows_bad(&self) -> u64 {
        self.rows_bad
    }

    /// The file name used in messages.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn parse_row(&mut self, text: &str) -> Result<Sample, RowReason> {
        if text.starts_with('#') {
            return Err(RowReason::CommentAfterHeader);
        }
        let fields: Vec<&str> = text.split(',').map(str::trim).collect();
        if fields.len() != self.columns.len() {
            return Err(RowReason::ColumnCount {
                found: fields.len(),
                expected: self.columns.len(),
            });
        }
        let number = |i: usize| -> Result<f64, RowReason> {
            let x: f64 = fields[i].parse().map_err(|_| RowReason::NotANumber {
                column: self.columns[i].clone(),
                text: fields[i].to_string(),
            })?;
            if !x.is_finite() {
                return Err(RowReason::NotFinite {
                    column: self.columns[i].clone(),
                });
            }
            Ok(x)
        };
        let t_s = number(0)?;
        let mut v = [0.0f32; N_PIXELS];
        for (k, v) in v.iter_mut().enumerate() {
            let x = number(k + 1)?;
            if !(0.0..=1.0).contains(&x) {
                return Err(RowReason::OutOfRange {
                    column: self.columns[k + 1].clone(),
                    value: x,
                });
            }
            *v = x as f32;
        }
        if let Some(previous_t_s) = self.previous_t_s
            && t_s <= previous_t_s
        {
            return Err(RowReason::TimeNotIncreasing { t_s, previous_t_s });
        }
        self.extras.clear();
        self.extras.extend(
            fields[REQUIRED_COLUMNS.len()..]
                .iter()
                .map(|s| s.to_string()),
        );
        Ok(Sample { t_s, v })
    }

    /// Next row: `None` at the end, `Some(Err(Row))` for a bad row (then the end, in strict mode).
    pub fn next_sample(&mut self) -> Option<Result<Sample, ReplayError>> {
        if self.done {
            return None;
        }
        loop {
            self.buf.clear();
            match self.input.read_until(b'\n', &mut self.buf) {
                Ok(0) => {
                    self.done = true;
                    return None;
                }
                Ok(_) => {}
                Err(source) => {
                    self.done = true;
                    return Some(Err(ReplayError::Io {
                        path: self.path.clone(),
                        source,
                    }));
                }
            }
            self.line_no += 1;
            let buf = std::mem::take(&mut self.buf);
            let result = match std::str::from_utf8(&buf) {
                Ok(text) => {
                    let text = text.trim();
                    if text.is_empty() {
                        self.buf = buf;
                        continue;
                    }
                    self.parse_row(text)
                }
                Err(_) => Err(RowReason::NotUtf8),
            };
            self.buf = buf;
            return Some(match result {
                Ok(s) => {
                    self.previous_t_s = Some(s.t_s);
                    self.rows_ok += 1;
                    Ok(s)
                }
                Err(reason) => {
                    self.rows_bad += 1;
                    if self.strict {
                        self.done = true;
                    }
                    Err(ReplayError::Row(RowError {
                        path: self.path.clone(),
                        line: self.line_no,
                        reason,
                    }))
                }
            });
        }
    }
}

impl<R: BufRead> Iterator for ReplayReader<R> {
    type Item = Result<Sample, ReplayError>;
    fn next(&mut self) -> Option<Self::Item> {
        self.next_sample()
    }
}

/// Header of the ground-truth CSV written next to a simulated replay file (`totflow-hil sim --truth`).
pub const TRUTH_COLUMNS: &str = "t_s,of_dps,displacement_deg,irradiance_w_cm2,distance_m,phase,pitch_rate_dps,yaw_rate_dps,height_m,speed_m_s";

/// Writes the ground-truth CSV: one row per emitted sample; flight columns empty for bench scenarios.
pub struct TruthWriter<W: Write> {
    out: W,
    line: String,
}

impl<W: Write> TruthWriter<W> {
    /// Write comments and the header ([`TRUTH_COLUMNS`]).
    pub fn new(mut out: W, comments: &[String]) -> io::Result<Self> {
        write_comments(&mut out, comments)?;
        writeln!(out, "{TRUTH_COLUMNS}")?;
        Ok(Self {
            out,
            line: String::with_capacity(160),
        })
    }

    /// Write one row.
    pub fn write(&mut self, t: &crate::sample::Truth) -> io::Result<()> {
        self.line.clear();
        let _ = write!(
            self.line,
            "{:.6},{:.4},{:.5},{:.4e},{},{}",
            t.t_s, t.of_dps, t.displacement_deg, t.irradiance_w_cm2, t.distance_m, t.phase
        );
        match &t.flight {
            Some(f) => {
                let _ = write!(
                    self.line,
                    ",{:.4},{:.4},{},{:.5}",
                    f.pitch_rate_dps, f.yaw_rate_dps, f.height_m, f.speed_m_s
                );
            }
            None => self.line.push_str(",,,,"),
        }
        self.line.push('\n');
        self.out.write_all(self.line.as_bytes())
    }

    /// Flush and hand back the writer.
    pub fn finish(mut self) -> io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}
