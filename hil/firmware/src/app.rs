//! The firmware's job, word for word the same on the microcontroller and on the host: read a
//! header and the sensor board's frame stream, run the estimator and the fusion on every sample,
//! print every measurement, slow-method estimate and fused estimate as one text line, and count
//! the timer ticks the estimator and the fusion took.
//!
//! Input (`FORMAT.md` beside this crate): a 16-byte [`Header`], then frames of the board's serial
//! protocol ([`totflow_core::wire::frame`], 42 bytes each) to the end. Output lines (values as
//! the hex of their IEEE bits, so two runs compare bit for bit):
//! ```text
//! m <t_us> <described_us> <lms> <t|x> <of f32 bits> <score f32 bits>   a measurement
//! s <t_us> <vx f64 bits> <vy f64 bits> <valid 0|1>                       a slow-method estimate
//! e <t_us> <of f32 bits> <quality> <n_used> <valid 0|1>                  a fused estimate
//! done …, est …                                                          totals, counters
//! ```
//! The microcontroller adds `cal`, `cost`, `heap` and `stack` lines (its measured costs) that the
//! host cannot give; [`is_platform_line`] tells them apart.

use alloc::string::String;
use alloc::vec::Vec;
use core::fmt::{self, Write};

use totflow_core::wire::frame::FrameDecoder;
use totflow_core::{
    ConfigError, Estimator, EstimatorConfig, Fusion, FusionConfig, Measurement, Method, MethodKind,
    TimeUs,
};

/// First bytes of an input.
pub const MAGIC: [u8; 4] = *b"TFW1";
/// Header size, bytes.
pub const HEADER_LEN: usize = 16;
/// Header flag: the slow (gradient) method runs too, as in the default configuration.
pub const FLAG_SLOW: u8 = 0x01;
/// Header flag: the front end runs in `f32` (`EstimatorConfig::single_precision`).
pub const FLAG_F32: u8 = 0x02;
/// Header flag: the cross-correlation's running sums in `i64` (`XcorrConfig::integer_sums`).
pub const FLAG_INT: u8 = 0x04;
const FLAGS: u8 = FLAG_SLOW | FLAG_F32 | FLAG_INT;
/// Samples of the first second after the first frame are not counted in the costs (filters
/// settling, cross-correlation history filling), as in `cargo bench -p totflow-core`.
pub const WARMUP_US: i64 = 1_000_000;
/// The fusion's capacity on the board: 0.3 s of 10 cross-correlation LMSs at 1 kHz, more than
/// the fusion's 0.25 s `max_age_s` holds (the default 8192 is sized for a host).
pub const FUSION_CAPACITY: usize = 3072;
/// Lines the platform adds (costs) and the host cannot give: not compared.
pub const PLATFORM_PREFIXES: [&str; 4] = ["cal ", "cost ", "heap ", "stack "];

/// Whether a line is one only the microcontroller prints ([`PLATFORM_PREFIXES`]).
pub fn is_platform_line(line: &str) -> bool {
    PLATFORM_PREFIXES.iter().any(|p| line.starts_with(p))
}

/// What to run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Header {
    /// Time-of-travel method.
    pub method: Method,
    /// Whether the slow method runs ([`FLAG_SLOW`]).
    pub slow: bool,
    /// Whether the front end runs in `f32` ([`FLAG_F32`]).
    pub single_precision: bool,
    /// Whether the cross-correlation's sums are `i64` ([`FLAG_INT`]).
    pub integer_sums: bool,
    /// The sampling rate the estimator is told (0: it locks on the timestamps).
    pub fe_hz: u32,
    /// A fused estimate every this many µs of sample time (0: none).
    pub estimate_period_us: u32,
}

/// Why an input cannot be run.
#[derive(Clone, Debug, PartialEq)]
pub enum InputError {
    /// Fewer than [`HEADER_LEN`] bytes.
    Short(usize),
    /// Not [`MAGIC`].
    Magic([u8; 4]),
    /// Method byte not 0 (threshold), 1 (xcorr) or 2 (hybrid).
    Method(u8),
    /// Unknown flag bits.
    Flags(u8),
    /// Reserved bytes not zero.
    Reserved,
    /// The estimator or fusion refused the configuration.
    Config(ConfigError),
    /// The input could not be read.
    Read(&'static str),
}

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            InputError::Short(n) => write!(
                f,
                "input: {n} bytes, shorter than the {HEADER_LEN}-byte header"
            ),
            InputError::Magic(m) => {
                write!(f, "input: starts with {m:02x?}, not the magic \"TFW1\"")
            }
            InputError::Method(m) => write!(
                f,
                "input header: method byte {m}, expected 0 (threshold), 1 (xcorr) or 2 (hybrid)"
            ),
            InputError::Flags(x) => write!(
                f,
                "input header: unknown flag bits {x:#04x} (only {FLAG_SLOW:#04x} slow method, {FLAG_F32:#04x} f32 front end, {FLAG_INT:#04x} integer sums)"
            ),
            InputError::Reserved => write!(f, "input header: reserved bytes 6..8 are not zero"),
            InputError::Config(e) => write!(f, "input header: configuration refused: {e}"),
            InputError::Read(e) => write!(f, "input: read failed: {e}"),
        }
    }
}

fn method_byte(m: Method) -> u8 {
    match m {
        Method::Threshold => 0,
        Method::Xcorr => 1,
        Method::Hybrid => 2,
    }
}

/// The name of a method as the command lines spell it.
pub fn method_name(m: Method) -> &'static str {
    match m {
        Method::Threshold => "threshold",
        Method::Xcorr => "xcorr",
        Method::Hybrid => "hybrid",
    }
}

impl Header {
    /// The 16 bytes: magic, method, flags, 2 reserved zero bytes, fe_hz (u32 LE), estimate
    /// period in µs (u32 LE).
    pub fn encode(&self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        b[0..4].copy_from_slice(&MAGIC);
        b[4] = method_byte(self.method);
        b[5] = if self.slow { FLAG_SLOW } else { 0 }
            | if self.single_precision { FLAG_F32 } else { 0 }
            | if self.integer_sums { FLAG_INT } else { 0 };
        b[8..12].copy_from_slice(&self.fe_hz.to_le_bytes());
        b[12..16].copy_from_slice(&self.estimate_period_us.to_le_bytes());
        b
    }

    /// Parses the first [`HEADER_LEN`] bytes of `b`.
    pub fn decode(b: &[u8]) -> Result<Header, InputError> {
        if b.len() < HEADER_LEN {
            return Err(InputError::Short(b.len()));
        }
        let magic = [b[0], b[1], b[2], b[3]];
        if magic != MAGIC {
            return Err(InputError::Magic(magic));
        }
        let method = match b[4] {
            0 => Method::Threshold,
            1 => Method::Xcorr,
            2 => Method::Hybrid,
            m => return Err(InputError::Method(m)),
        };
        if b[5] & !FLAGS != 0 {
            return Err(InputError::Flags(b[5]));
        }
        if b[6] != 0 || b[7] != 0 {
            return Err(InputError::Reserved);
        }
        let u32_at = |i: usize| u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        Ok(Header {
            method,
            slow: b[5] & FLAG_SLOW != 0,
            single_precision: b[5] & FLAG_F32 != 0,
            integer_sums: b[5] & FLAG_INT != 0,
            fe_hz: u32_at(8),
            estimate_period_us: u32_at(12),
        })
    }

    /// The estimator configuration it asks for: the defaults, with its method, rate and slow flag.
    pub fn estimator_config(&self) -> EstimatorConfig {
        let mut cfg = EstimatorConfig {
            method: self.method,
            fe_hz: (self.fe_hz > 0).then_some(f64::from(self.fe_hz)),
            ..Default::default()
        };
        cfg.slow.enabled = self.slow;
        cfg.single_precision = self.single_precision;
        cfg.xcorr.integer_sums = self.integer_sums;
        cfg
    }
}

/// What the firmware runs on.
pub trait Board {
    /// Reads up to `buf.len()` input bytes; `Ok(0)` at the end of the input.
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, &'static str>;
    /// Writes output text (whole lines, `\n` included).
    fn write(&mut self, s: &str);
    /// A monotonic timer count (0 where there is none: the host).
    fn ticks(&mut self) -> u64;
    /// Told when the run reaches a [`Phase`] (the microcontroller snapshots its allocation count).
    fn phase(&mut self, _p: Phase) {}
}

/// Moments of a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// The estimator and the fusion are built.
    Constructed,
    /// The first sample counted in the costs (after [`WARMUP_US`]).
    Counting,
}

/// A board in memory: input from a slice, output into a string, no timer (the host's reference
/// run and the tests). Reads at most `chunk` bytes at a time.
pub struct MemBoard<'a> {
    input: &'a [u8],
    pos: usize,
    chunk: usize,
    /// Everything written.
    pub out: String,
}

impl<'a> MemBoard<'a> {
    /// Over `input`, in reads of at most `chunk` bytes (≥ 1).
    pub fn new(input: &'a [u8], chunk: usize) -> MemBoard<'a> {
        MemBoard {
            input,
            pos: 0,
            chunk: chunk.max(1),
            out: String::new(),
        }
    }
}

impl Board for MemBoard<'_> {
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, &'static str> {
        let n = buf.len().min(self.input.len() - self.pos).min(self.chunk);
        buf[..n].copy_from_slice(&self.input[self.pos..self.pos + n]);
        self.pos += n;
        Ok(n)
    }
    fn write(&mut self, s: &str) {
        self.out.push_str(s);
    }
    fn ticks(&mut self) -> u64 {
        0
    }
}

/// Totals of one run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Summary {
    /// Frames decoded.
    pub frames: u64,
    /// Per-LMS measurements.
    pub measurements: u64,
    /// Fused estimates.
    pub estimates: u64,
    /// Slow-method estimates.
    pub slow: u64,
    /// Samples counted in the costs (after [`WARMUP_US`]).
    pub counted_samples: u64,
    /// Timer ticks in `Estimator::handle_sample` + polling, over the counted samples.
    pub estimator_ticks: u64,
    /// Timer ticks in `Fusion::push` + `Fusion::estimate`, over the counted samples.
    pub fusion_ticks: u64,
    /// Timer ticks building the estimator and the fusion (the board's start-up).
    pub construction_ticks: u64,
}

/// A line of at most 192 bytes, formatted without allocating.
pub struct Line {
    buf: [u8; 192],
    len: usize,
}

impl Line {
    /// Empty.
    pub const fn new() -> Line {
        Line {
            buf: [0; 192],
            len: 0,
        }
    }
    /// The text so far.
    pub fn as_str(&self) -> &str {
        // Only `write_str` fills it, with whole `str`s (cut only at a char boundary).
        core::str::from_utf8(&self.buf[..self.len]).unwrap_or("")
    }
    /// Empties it.
    pub fn clear(&mut self) {
        self.len = 0;
    }
}

impl Default for Line {
    fn default() -> Self {
        Line::new()
    }
}

impl Write for Line {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        let room = self.buf.len() - self.len;
        if s.len() > room {
            return Err(fmt::Error);
        }
        self.buf[self.len..self.len + s.len()].copy_from_slice(s.as_bytes());
        self.len += s.len();
        Ok(())
    }
}

/// Formats one line and writes it (a line too long for [`Line`] is cut, never lost silently:
/// it ends with `…`).
pub fn emit<B: Board>(board: &mut B, args: fmt::Arguments<'_>) {
    let mut l = Line::new();
    if l.write_fmt(args).is_err() {
        l.clear();
        let _ = l.write_str("line too long …");
    }
    let _ = l.write_str("\n");
    board.write(l.as_str());
}

fn kind_char(k: MethodKind) -> char {
    match k {
        MethodKind::Threshold => 't',
        MethodKind::Xcorr => 'x',
    }
}

/// Runs the whole input. Errors only on a bad header or a failed read; bad frames in the stream
/// are counted by the decoder and skipped, bad samples by the estimator.
pub fn run<B: Board>(board: &mut B) -> Result<Summary, InputError> {
    let mut head = [0u8; HEADER_LEN];
    let mut got = 0;
    while got < HEADER_LEN {
        let n = board.read(&mut head[got..]).map_err(InputError::Read)?;
        if n == 0 {
            return Err(InputError::Short(got));
        }
        got += n;
    }
    let header = Header::decode(&head)?;
    let t_build = board.ticks();
    let mut est = Estimator::new(header.estimator_config()).map_err(InputError::Config)?;
    let mut fusion = Fusion::new(FusionConfig {
        capacity: FUSION_CAPACITY,
        ..FusionConfig::default()
    })
    .map_err(InputError::Config)?;
    let construction_ticks = board.ticks() - t_build;
    emit(
        board,
        format_args!(
            "totflow-firmware method={} slow={} f32={} int={} fe_hz={} estimate_period_us={}",
            method_name(header.method),
            u8::from(header.slow),
            u8::from(header.single_precision),
            u8::from(header.integer_sums),
            header.fe_hz,
            header.estimate_period_us
        ),
    );
    let period = i64::from(header.estimate_period_us);
    // Enough for every measurement one sample can complete; never grown in practice (the
    // microcontroller's allocation counter shows it).
    let mut done: Vec<Measurement> = Vec::with_capacity(64);
    let mut dec = FrameDecoder::new();
    board.phase(Phase::Constructed);
    let mut sum = Summary {
        construction_ticks,
        ..Summary::default()
    };
    let mut first: Option<TimeUs> = None;
    let mut next_estimate: Option<TimeUs> = None;
    let mut buf = [0u8; 1024];
    loop {
        let n = board.read(&mut buf).map_err(InputError::Read)?;
        if n == 0 {
            break;
        }
        for frame in dec.frames(&buf[..n]) {
            sum.frames += 1;
            let sample = frame.sample();
            if frame.is_restart() && first.is_some() {
                est.restart_time_base();
            }
            let t0_sample = *first.get_or_insert(sample.t);
            let t0 = board.ticks();
            est.handle_sample(&sample);
            while let Some(m) = est.poll_measurement() {
                done.push(m);
            }
            let slow = est.poll_slow();
            let t1 = board.ticks();
            if let Some(t) = est.poll_light_change() {
                fusion.light_changed(t);
            }
            if let Some(t) = est.poll_energy_transient() {
                fusion.energy_transient(t);
            }
            for m in &done {
                fusion.push(m);
            }
            let mut fused = None;
            if period > 0 {
                let due = next_estimate.get_or_insert(sample.t + period);
                if sample.t >= *due {
                    fused = Some(fusion.estimate(sample.t));
                    // Catch up after a gap: the next one is due after this sample.
                    while *due <= sample.t {
                        *due = *due + period;
                    }
                }
            }
            let t2 = board.ticks();
            if sample.t - t0_sample >= WARMUP_US {
                if sum.counted_samples == 0 {
                    board.phase(Phase::Counting);
                }
                sum.counted_samples += 1;
                sum.estimator_ticks += t1 - t0;
                sum.fusion_ticks += t2 - t1;
            }
            for m in done.drain(..) {
                sum.measurements += 1;
                emit(
                    board,
                    format_args!(
                        "m {} {} {} {} {:08x} {:08x}",
                        m.t.0,
                        m.described.0,
                        m.lms,
                        kind_char(m.method),
                        m.of_dps.to_bits(),
                        m.score.to_bits()
                    ),
                );
            }
            if let Some(s) = slow {
                sum.slow += 1;
                emit(
                    board,
                    format_args!(
                        "s {} {:016x} {:016x} {}",
                        s.t.0,
                        s.v_dps[0].to_bits(),
                        s.v_dps[1].to_bits(),
                        u8::from(s.valid)
                    ),
                );
            }
            if let Some(e) = fused {
                sum.estimates += 1;
                emit(
                    board,
                    format_args!(
                        "e {} {:08x} {} {} {}",
                        e.t.0,
                        e.of_dps.to_bits(),
                        e.quality,
                        e.n_used,
                        u8::from(e.valid)
                    ),
                );
            }
        }
    }
    let ds = dec.stats();
    let es = est.stats();
    emit(
        board,
        format_args!(
            "done frames={} corrupt={} skipped_bytes={} missing_frames={} measurements={} slow={} estimates={} fusion_dropped={}",
            sum.frames,
            ds.corrupt,
            ds.skipped_bytes,
            ds.missing_frames,
            sum.measurements,
            sum.slow,
            sum.estimates,
            fusion.dropped()
        ),
    );
    emit(
        board,
        format_args!(
            "est samples={} bad_values={} processed={} filled={} resets={} thr={} xc={} low_rho={} edge={} flat={}",
            es.samples,
            es.bad_values,
            es.processed,
            es.filled,
            es.resets,
            es.threshold_measurements,
            es.xcorr_measurements,
            es.xcorr_low_rho,
            es.xcorr_edge,
            es.xcorr_flat
        ),
    );
    Ok(sum)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_round_trips_and_names_what_is_wrong() {
        let h = Header {
            method: Method::Hybrid,
            slow: true,
            single_precision: true,
            integer_sums: true,
            fe_hz: 1000,
            estimate_period_us: 10_000,
        };
        assert_eq!(Header::decode(&h.encode()), Ok(h));
        let mut b = h.encode();
        b[4] = 7;
        assert_eq!(Header::decode(&b), Err(InputError::Method(7)));
        let mut b = h.encode();
        b[5] = 0x88;
        assert_eq!(Header::decode(&b), Err(InputError::Flags(0x88)));
        let mut b = h.encode();
        b[0] = b'X';
        assert!(matches!(Header::decode(&b), Err(InputError::Magic(_))));
        assert_eq!(Header::decode(&b[..3]), Err(InputError::Short(3)));
    }

    #[test]
    fn a_bad_header_is_an_error_and_garbage_frames_are_counted() {
        // Odd chunk sizes: the header and frames straddle reads.
        let mut m = MemBoard::new(b"TFW1\x09", 37);
        assert_eq!(run(&mut m), Err(InputError::Short(5)));
        let h = Header {
            method: Method::Xcorr,
            slow: false,
            single_precision: false,
            integer_sums: false,
            fe_hz: 0,
            estimate_period_us: 0,
        };
        let mut input = h.encode().to_vec();
        input.extend_from_slice(&[0x55; 100]);
        let mut m = MemBoard::new(&input, 37);
        let s = run(&mut m).expect("garbage is skipped, not an error");
        assert_eq!(s.frames, 0);
        assert!(m.out.contains("skipped_bytes=100"), "{}", m.out);
    }
}
