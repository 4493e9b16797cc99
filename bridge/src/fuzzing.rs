//! Entry points for coverage-guided fuzzing of everything that parses outside bytes, shared by
//! the `cargo fuzz` targets in `bridge/fuzz/` and by `bridge/tests/fuzz_corpus.rs`, which runs
//! the committed corpora on every `cargo test`.
//!
//! Each function takes arbitrary bytes and must neither panic nor loop; each checks what it can
//! about its output (a decoded frame re-encodes to the same bytes, a parsed row is a valid
//! sample, counters add up) and feeds what it parsed on into the estimator or the peripheral, so
//! that odd timestamps, values and commands reach the code behind the parser too.
//!
//! Run one (stable toolchain: `--sanitizer none`):
//! `cargo install cargo-fuzz --locked && cd bridge/fuzz && cargo fuzz run --sanitizer none
//! frame_decoder -- -max_total_time=60`.

use totflow_core::rig::BodyFlow;
use totflow_core::wire::frame::{FRAME_LEN, Frame, FrameDecoder};
use totflow_core::wire::replay::{Header, RowParser};
use totflow_core::{Estimator, EstimatorConfig, Fusion, FusionConfig, Method, TimeUs};

use crate::config::{Args, RunConfig};
use crate::link::frame::Framer;
use crate::params::Params;
use crate::peripheral::{MessageSet, Peripheral, PeripheralConfig};
use crate::signing::{Signer, SigningKey, Verifier, timestamp_of_unix_us};

/// Both methods and the slow one, the rate locked on the timestamps; buffers sized for at most
/// 250 Hz, built once and cloned for each input (a fresh estimator every time, cheaply).
fn estimator() -> Estimator {
    static PROTO: std::sync::OnceLock<Estimator> = std::sync::OnceLock::new();
    PROTO
        .get_or_init(|| {
            Estimator::new(EstimatorConfig {
                method: Method::Hybrid,
                max_fe_hz: 250.0,
                ..Default::default()
            })
            .expect("a valid configuration")
        })
        .clone()
}

fn fusion() -> Fusion {
    Fusion::new(FusionConfig {
        capacity: 256,
        ..Default::default()
    })
    .expect("a valid configuration")
}

fn drain(est: &mut Estimator, fusion: &mut Fusion) {
    while let Some(m) = est.poll_measurement() {
        assert!(m.of_dps.is_finite(), "non-finite measurement {m:?}");
        fusion.push(&m);
    }
    let _ = est.poll_slow();
}

/// The sensor board's frame decoder, then the estimator on what it decoded.
pub fn frame_decoder(data: &[u8]) {
    let mut dec = FrameDecoder::new();
    let mut est = estimator();
    let mut fusion = fusion();
    let mut frames = 0u64;
    // Two halves: a frame split across pushes must come out the same.
    let (a, b) = data.split_at(data.len() / 2);
    for chunk in [a, b] {
        for f in dec.frames(chunk) {
            frames += 1;
            let bytes = f.encode();
            assert_eq!(Frame::decode(&bytes), Some(f), "a decoded frame re-encodes");
            if f.is_restart() {
                est.restart_time_base();
            }
            let s = f.sample();
            est.handle_sample(&s);
            drain(&mut est, &mut fusion);
            let e = fusion.estimate(s.t);
            assert!(e.of_dps.is_finite());
        }
    }
    let st = dec.stats();
    assert_eq!(st.frames, frames);
    assert!(st.frames * FRAME_LEN as u64 <= data.len() as u64);
}

/// Raw samples straight into the estimator, past every parser's checks: each 14 bytes are a time
/// step (u16 LE, µs, 0 allowed) and 12 pixel bytes (`b / 253`; 254 is NaN, 255 is 1.5 — bad values
/// the estimator must count and drop). Reaches the rate lock, gap filling, restarts, both methods
/// and the slow one with timings no simulator produces.
pub fn estimator_samples(data: &[u8]) {
    let mut est = estimator();
    let mut fusion = fusion();
    let mut t = 0i64;
    for (i, c) in data.chunks_exact(14).enumerate() {
        t += i64::from(u16::from_le_bytes([c[0], c[1]]));
        let mut px = [0.0f32; 12];
        for (p, &b) in px.iter_mut().zip(&c[2..]) {
            *p = match b {
                254 => f32::NAN,
                255 => 1.5,
                b => f32::from(b) / 253.0,
            };
        }
        if i % 97 == 96 {
            est.restart_time_base();
        }
        est.handle_sample(&totflow_core::Sample { t: TimeUs(t), px });
        drain(&mut est, &mut fusion);
        let e = fusion.estimate(TimeUs(t));
        assert!(e.of_dps.is_finite());
    }
    let s = est.stats();
    assert!(s.bad_values <= s.samples && s.processed <= s.samples + s.filled);
}

/// A replay file: its header line, then its rows, then the estimator on the rows it accepted.
pub fn replay_rows(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let mut lines = text.lines();
    let Some(first) = lines.next() else { return };
    let Ok(header) = Header::parse(first) else {
        return;
    };
    let mut rows = RowParser::new(header);
    let mut est = estimator();
    let mut fusion = fusion();
    let mut last: Option<TimeUs> = None;
    for line in lines.filter(|l| !l.trim().is_empty()) {
        if let Ok(s) = rows.parse(line) {
            assert!(s.is_valid(), "an accepted row is a valid sample: {s:?}");
            assert!(
                last.is_none_or(|t| s.t > t),
                "accepted rows increase in time"
            );
            last = Some(s.t);
            est.handle_sample(&s);
            drain(&mut est, &mut fusion);
        }
    }
}

/// The key of the signed inbound fuzz seeds (`make_seeds.py` signs with the same passphrase).
pub const FUZZ_SIGNING_PASSPHRASE: &str = "totflow fuzz key";

/// Inbound MAVLink bytes: the framer, then every frame into the peripheral (commands, parameter
/// requests and writes, autopilot inputs), whose schedule then runs for a simulated 0.1 s (what
/// the commands and parameters changed: rates, messages, requested messages). When the first
/// byte is `S`, the peripheral has a signing key ([`FUZZ_SIGNING_PASSPHRASE`]) and checks every
/// frame's signature.
pub fn inbound_mavlink(data: &[u8]) {
    let _ = inbound_mavlink_stats(data);
}

/// [`inbound_mavlink`], returning the peripheral's counters (to check that the seeds reach the
/// paths they are for).
pub fn inbound_mavlink_stats(data: &[u8]) -> crate::peripheral::PeripheralStats {
    let mut framer = Framer::new();
    let mut p = Peripheral::new(PeripheralConfig {
        request_rates_hz: Some(50.0),
        sysid: 1,
        compid: crate::peripheral::DEFAULT_COMPID,
        rate_hz: 100.0,
        messages: MessageSet {
            flow: true,
            flow_rad: true,
            heartbeat: true,
        },
    })
    .with_params(Params::new(&crate::params::Initial {
        rate_hz: 100.0,
        min_quality: 20,
        method: Method::Xcorr,
        messages: 7,
        mount_yaws_deg: vec![0.0, 90.0],
    }));
    if data.first() == Some(&b'S') {
        let key = SigningKey::from_passphrase(FUZZ_SIGNING_PASSPHRASE);
        p = p.with_signing(Signer::with_floor(key.clone(), 0, 0), Verifier::new(key));
        // The seeds' timestamps are from 2025–2027: a clock in 2026.
        p.set_signing_clock(timestamp_of_unix_us(1_780_000_000_000_000));
    }
    let mut now = TimeUs(1_000_000);
    p.start(now);
    let (a, b) = data.split_at(data.len() / 3);
    for chunk in [a, b] {
        framer.push(chunk);
        while let Some(inb) = framer.next_frame() {
            now = now + 1_000;
            let _ = p.handle_inbound(now, 0, &inb);
            while p.poll_change().is_some() {}
            while p.poll_notice().is_some() {}
            while p.poll_transmit().is_some() {}
        }
    }
    let flow = BodyFlow::default();
    let end = now + 100_000;
    while let Some(t) = p.next_due() {
        if t > end {
            break;
        }
        let _ = p.handle_timeout(t, &flow);
        while p.poll_transmit().is_some() {}
        while p.poll_notice().is_some() {}
    }
    p.stats()
}

/// A configuration file (TOML), merged under an empty command line and validated.
pub fn config_file(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let args = <Args as clap::Parser>::parse_from(["totflow"]);
    let _ = RunConfig::from_args_and_text(&args, "fuzz.toml", text);
}
