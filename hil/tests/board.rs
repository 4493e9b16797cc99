//! Frames and the virtual board: round trip, resynchronisation, fault accounting, and a real stream
//! over a pty pair decoded from the slave side.

use std::io::Read;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use totflow_core::wire::frame::{FLAG_RESTART, FRAME_LEN, Frame, FrameDecoder};
use totflow_hil::board::{self, Board, BoardAction, BoardFaults, BoardPort};
use totflow_hil::rng::Rng;
use totflow_hil::scenario::{Scenario, SimOptions};
use totflow_hil::{SimSample, Simulator};

fn sim(name: &str, fe: f64, duration_s: f64, seed: u64) -> Simulator {
    Scenario::by_name(name)
        .unwrap()
        .simulator(&SimOptions {
            fe_hz: Some(fe),
            duration_s: Some(duration_s),
            seed,
            ..SimOptions::default()
        })
        .unwrap()
}

fn frames_of(samples: &[SimSample]) -> Vec<Frame> {
    samples
        .iter()
        .enumerate()
        .map(|(i, s)| Frame {
            flags: if i == 0 { FLAG_RESTART } else { 0 },
            seq: i as u32,
            t_us: (s.sample.t.as_secs_f64() * 1e6).round() as u64,
            codes: s.codes,
        })
        .collect()
}

#[test]
fn frames_round_trip_through_the_decoder_in_any_chunking() {
    let samples: Vec<SimSample> = sim("reverse", 500.0, 1.0, 4).collect();
    let frames = frames_of(&samples);
    let stream: Vec<u8> = frames.iter().flat_map(|f| f.encode()).collect();
    let mut rng = Rng::new(1);
    let mut dec = FrameDecoder::new();
    let mut out = Vec::new();
    let mut i = 0;
    while i < stream.len() {
        let n = (1 + rng.below(100) as usize).min(stream.len() - i);
        out.extend(dec.frames(&stream[i..i + n]));
        i += n;
    }
    assert_eq!(out, frames);
    let st = dec.stats();
    assert_eq!(
        (st.frames, st.corrupt, st.skipped_bytes, st.seq_gaps),
        (500, 0, 0, 0)
    );
    // The sample a frame carries is the simulator's sample.
    for (f, s) in out.iter().zip(&samples) {
        assert_eq!(f.sample(), s.sample);
    }
}

#[test]
fn corrupted_stream_resynchronises_and_counts_what_it_lost() {
    let samples: Vec<SimSample> = sim("paper-flight", 1000.0, 1.0, 2).collect();
    let frames = frames_of(&samples);
    let mut rng = Rng::new(99);
    let mut stream = Vec::new();
    let mut flipped = 0;
    let mut cut = 0;
    for (i, f) in frames.iter().enumerate() {
        let mut b = f.encode().to_vec();
        // Frames 0 and the last stay intact so every loss lies between two good frames.
        let last = i == frames.len() - 1;
        match if i == 0 || last { 9 } else { rng.below(10) } {
            0 => {
                // One flipped bit after the sync word: the CRC rejects the frame.
                let k = 2 + rng.below((FRAME_LEN - 2) as u64) as usize;
                b[k] ^= 1 << rng.below(8);
                flipped += 1;
            }
            1 => {
                // Cut short: the rest of the frame never arrives.
                b.truncate(1 + rng.below((FRAME_LEN - 1) as u64) as usize);
                cut += 1;
            }
            2 => {
                // Garbage, including fake sync words, before a good frame.
                let mut g: Vec<u8> = (0..1 + rng.below(60))
                    .map(|_| rng.below(256) as u8)
                    .collect();
                g.extend_from_slice(&[0xA5, 0x5A, 0x01]);
                g.extend_from_slice(&b);
                b = g;
            }
            _ => {}
        }
        stream.extend_from_slice(&b);
    }
    let lost = flipped + cut;
    assert!(flipped > 50 && cut > 50, "{flipped} flipped, {cut} cut");
    let mut dec = FrameDecoder::new();
    let mut got = Vec::new();
    for chunk in stream.chunks(37) {
        for f in dec.frames(chunk) {
            got.push(f);
        }
    }
    let st = dec.stats();
    // Every surviving frame is decoded, exactly as sent, and the losses show up as sequence gaps.
    assert_eq!(st.frames as usize, frames.len() - lost, "{st:?}");
    for f in &got {
        assert_eq!(*f, frames[f.seq as usize]);
    }
    assert_eq!(st.missing_frames as usize, lost, "{st:?}");
    assert!(st.seq_gaps > 0 && st.seq_gaps as usize <= lost);
    // A flipped frame is seen at its sync word and rejected by the CRC.
    assert!(st.corrupt as usize >= flipped, "{st:?}");
    assert!(st.skipped_bytes > 0);
    assert_eq!(st.seq_resets, 0);
}

#[test]
fn board_faults_are_what_the_decoder_sees() {
    let faults = BoardFaults {
        corrupt_rate: 0.1,
        drop_rate: 0.05,
        disconnect_after_s: Some(0.6),
        reconnect_after_s: Some(0.3),
        ..BoardFaults::default()
    };
    let mut b = Board::new(sim("reverse", 500.0, 2.0, 6), faults, 6).unwrap();
    let mut dec = FrameDecoder::new();
    let (mut disconnects, mut reconnects) = (0, 0);
    let mut restart_flags = 0;
    let mut down_since = None;
    while let Some(ev) = b.next_event() {
        match ev.action {
            BoardAction::Send(bytes) => {
                assert!(
                    down_since.is_none(),
                    "a frame sent while disconnected at {}",
                    ev.t_s
                );
                for f in dec.frames(&bytes) {
                    restart_flags += usize::from(f.flags & FLAG_RESTART != 0);
                }
            }
            BoardAction::Disconnect => {
                disconnects += 1;
                down_since = Some(ev.t_s);
            }
            BoardAction::Reconnect => {
                reconnects += 1;
                let since = down_since.take().unwrap();
                assert!((ev.t_s - since - 0.3).abs() < 0.003);
            }
            BoardAction::Stop => panic!("no stop with reconnect set"),
        }
    }
    let bs = b.stats();
    let ds = dec.stats();
    // 2 s: up 0.6, down 0.3, up 0.6, down 0.3, up 0.2.
    assert_eq!((disconnects, reconnects), (2, 2));
    assert!((1..=3).contains(&restart_flags));
    assert!(bs.frames_dropped > 10 && bs.frames_corrupted > 20, "{bs:?}");
    assert_eq!(
        bs.frames_sent + bs.frames_dropped + bs.frames_while_disconnected,
        1000
    );
    // Good frames ≤ sent, and at least those not corrupted.
    assert!(ds.frames <= bs.frames_sent && ds.frames >= bs.frames_sent - bs.frames_corrupted);
    assert!(ds.missing_frames >= bs.frames_dropped / 2);
}

#[test]
fn board_without_reconnect_stops_at_the_disconnection() {
    let faults = BoardFaults {
        disconnect_after_s: Some(0.5),
        ..BoardFaults::default()
    };
    let mut b = Board::new(sim("still", 200.0, 3.0, 1), faults, 1).unwrap();
    let mut last = None;
    let mut sent = 0;
    while let Some(ev) = b.next_event() {
        if matches!(ev.action, BoardAction::Send(_)) {
            sent += 1;
        }
        last = Some(ev.action);
    }
    assert_eq!(last, Some(BoardAction::Stop));
    assert_eq!(sent, 100);
    assert!(
        Board::new(
            sim("still", 200.0, 1.0, 1),
            BoardFaults {
                corrupt_rate: 2.0,
                ..BoardFaults::default()
            },
            1
        )
        .is_err()
    );
}

#[test]
fn board_streams_real_time_frames_over_a_pty() {
    let fe = 500.0;
    let duration_s = 1.0;
    let mut link = BoardPort::pty().unwrap();
    let path = link.name();
    assert!(path.starts_with("/dev/"), "{path}");
    // The peer opens the slave by its path, as the bridge would.
    let mut peer = serialport::new(&path, 921_600)
        .timeout(Duration::from_millis(50))
        .open_native()
        .unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = stop.clone();
    let streamer = std::thread::spawn(move || {
        let mut b = Board::new(
            sim("reverse", fe, duration_s, 21),
            BoardFaults::default(),
            21,
        )
        .unwrap();
        let t0 = Instant::now();
        let report = board::stream(&mut b, &mut link, || !stop2.load(Ordering::Relaxed)).unwrap();
        (report, t0.elapsed(), link)
    });
    let mut dec = FrameDecoder::new();
    let mut frames = Vec::new();
    let mut buf = [0u8; 4096];
    let start = Instant::now();
    let mut first_at = None;
    while start.elapsed() < Duration::from_secs_f64(duration_s + 1.0) && frames.len() < 500 {
        match peer.read(&mut buf) {
            Ok(n) => {
                for f in dec.frames(&buf[..n]) {
                    first_at.get_or_insert(start.elapsed());
                    frames.push((start.elapsed(), f));
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
            Err(e) => panic!("read: {e}"),
        }
    }
    stop.store(true, Ordering::Relaxed);
    let (report, elapsed, _link) = streamer.join().unwrap();
    assert_eq!(
        frames.len(),
        500,
        "decoded {} frames, {:?}",
        frames.len(),
        dec.stats()
    );
    assert_eq!(report.board.frames_sent, 500);
    let st = dec.stats();
    assert_eq!((st.corrupt, st.seq_gaps, st.skipped_bytes), (0, 0, 0));
    // Real time: the board took about the scenario's duration, and frames arrived spread over it.
    assert!(
        elapsed >= Duration::from_secs_f64(duration_s - 0.01),
        "{elapsed:?}"
    );
    assert!(
        elapsed < Duration::from_secs_f64(duration_s + 0.5),
        "{elapsed:?}"
    );
    let spread = frames.last().unwrap().0 - frames[0].0;
    assert!(spread > Duration::from_millis(900), "{spread:?}");
    // The frames carry exactly the simulator's samples (same seed, same codes).
    let expected: Vec<SimSample> = sim("reverse", fe, duration_s, 21).collect();
    for (i, (_, f)) in frames.iter().enumerate() {
        assert_eq!(f.seq, i as u32);
        assert_eq!(f.codes, expected[i].codes);
        assert_eq!(
            f.t_us,
            (expected[i].sample.t.as_secs_f64() * 1e6).round() as u64
        );
    }
    assert_eq!(frames[0].1.flags & FLAG_RESTART, FLAG_RESTART);
}
