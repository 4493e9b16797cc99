//! Replay file v1 (`spec/files.md`): writer and reader.
//!
//! ```text
//! # comments, only before the header
//! t_s,p0,p1,p2,p3,p4,p5,p6,p7,p8,p9,p10,p11[,more named columns]
//! 0.000000,0.412512,…
//! ```
//! The row codec itself (one line ↔ one [`Sample`]) is [`totflow_core::wire::replay`], shared with
//! the bridge and usable on a microcontroller; this module is the file shell around it: comments,
//! the header, line numbers, UTF-8, strict or skip. The reader checks every row (column count,
//! numbers, NaN, values in [0, 1], strictly increasing time) and reports bad rows with the file, the
//! line number and the reason. In strict mode the first bad row ends the stream; otherwise bad rows
//! are reported and skipped and the stream goes on.

use std::fmt::{self, Write as _};
use std::fs::File;
use std::io::{self, BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::sample::Sample;
use totflow_core::wire::replay::{self as codec, Header, RowParser};

pub use totflow_core::wire::replay::REQUIRED_COLUMNS;

/// Why a row was rejected: the codec's reason, or a line that is not text.
#[derive(Debug, Clone, PartialEq)]
pub enum RowReason {
    /// The row codec's reason ([`codec::RowError`]), with the offending field's text when it is one.
    Row {
        /// What is wrong.
        error: codec::RowError,
        /// The field's text, for "not a number".
        text: Option<String>,
    },
    /// The line is not valid UTF-8.
    NotUtf8,
}

impl fmt::Display for RowReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RowReason::Row {
                error,
                text: Some(t),
            } => write!(f, "{error}: {t:?}"),
            RowReason::Row { error, text: None } => write!(f, "{error}"),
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
        Ok(Self {
            out,
            extra: extra_columns.len(),
            line: String::with_capacity(256),
        })
    }

    /// Write one row ([`codec::format_row`]: time exactly in µs, values read back bit for bit),
    /// then the extra columns (as many as declared; missing ones are written empty). Values are
    /// written as they are, NaN included: the writer is also used to make bad files.
    pub fn write(&mut self, s: &Sample, extra: &[f64]) -> io::Result<()> {
        self.line.clear();
        // Writing to a String cannot fail.
        let _ = codec::format_row(s, &mut self.line);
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
    rows: RowParser,
    line_no: u64,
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
            let Ok(header) = Header::parse(text) else {
                return Err(ReplayError::Header {
                    path,
                    line: line_no,
                    reason: format!(
                        "expected it to start with {:?}, got {text:?}",
                        REQUIRED_COLUMNS.join(",")
                    ),
                });
            };
            let columns: Vec<String> = text.split(',').map(|c| c.trim().to_string()).collect();
            return Ok(Self {
                input,
                path,
                strict: false,
                columns,
                rows: RowParser::new(header),
                line_no,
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
        match self.rows.parse(text) {
            Ok(s) => {
                self.extras.clear();
                self.extras.extend(
                    text.split(',')
                        .skip(REQUIRED_COLUMNS.len())
                        .map(|f| f.trim().to_string()),
                );
                Ok(s)
            }
            Err(error) => {
                let text = match error {
                    codec::RowError::NotANumber { column } => {
                        text.split(',').nth(column).map(|f| f.trim().to_string())
                    }
                    _ => None,
                };
                Err(RowReason::Row { error, text })
            }
        }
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
