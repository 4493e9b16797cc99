//! The bridge's MAVLink output, decoded: frames out of a byte stream, and the flow messages of one
//! output placed on the truth's time axis.
//!
//! Frames come from the `mavlink` crate's own reader ([`mavlink::MavlinkReader`]: start byte,
//! length, CRC, signature, resynchronisation after garbage), never from a splitter of our own;
//! [`read_v2_frames`] is also the decoder of the end-to-end tests (`tests/bridge_e2e.rs`).
//!
//! Message times: a message's own `time_usec` (and for OPTICAL_FLOW_RAD its `integration_time_us`)
//! is its **wire time**, the bridge's schedule clock. Rates, gaps and interval contiguity are taken
//! from it and nothing else. To compare with the truth a message also needs a place on the truth's
//! axis: in fast mode that is the wire time itself (sample time); in real time the wire time plus one
//! constant per output, the median of (arrival − `time_usec`) over its messages, so a reader that is
//! descheduled for a while moves no single message (see [`collect`]).

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkMessageRaw, MavHeader, MavlinkReader, MavlinkVersion, Message};

/// One MAVLink 2 frame of a byte stream.
#[derive(Debug, Clone)]
pub struct V2Frame {
    /// Offset just past the frame in the stream (to find when its last byte arrived).
    pub end: usize,
    /// Its header (system, component, sequence).
    pub header: MavHeader,
    /// The message.
    pub msg: MavMessage,
}

/// What [`read_v2_frames`] found in a byte stream.
#[derive(Debug, Clone, Default)]
pub struct V2Frames {
    /// The frames that decoded, in stream order.
    pub frames: Vec<V2Frame>,
    /// Undecodable stretches between two frames (a corrupt frame or garbage; one run of skipped
    /// bytes counts once) plus CRC-valid frames whose payload did not parse.
    pub undecodable: usize,
    /// Bytes before the first frame (all of them when no frame decoded): a reader that joins a
    /// stream mid-frame sees the end of one first.
    pub leading: usize,
    /// Bytes after the last frame: a read that stopped mid-frame, or a cut file.
    pub trailing: usize,
}

/// Decodes the MAVLink 2 frames of `bytes` with the `mavlink` crate's reader (MAVLink 1 frames are
/// skipped as garbage; signed frames are read, their signature not checked).
///
/// The reader returns each frame's exact bytes; the frame is then found in `bytes` at or after
/// the end of the previous one, which gives its offset: the reader returns the first CRC-valid
/// frame after the previous one, so no earlier copy of the same bytes can exist there.
pub fn read_v2_frames(bytes: &[u8]) -> V2Frames {
    let mut rd = MavlinkReader::new(bytes);
    let mut out = V2Frames::default();
    // End of the previous frame; no frame found yet.
    let (mut pos, mut first) = (0, true);
    // Raw frames only fail with I/O errors: on a slice, the end (UnexpectedEof).
    while let Ok(raw) = rd.read_raw_message::<MavMessage>(MavlinkVersion::V2) {
        let MAVLinkMessageRaw::V2(raw) = raw else {
            continue;
        };
        let frame = raw.raw_bytes();
        let Some(start) = find(&bytes[pos..], frame).map(|i| pos + i) else {
            // Cannot happen (the reader only sees these bytes); counted rather than trusted.
            out.undecodable += 1;
            continue;
        };
        if first {
            out.leading = start;
            first = false;
        } else if start > pos {
            out.undecodable += 1;
        }
        pos = start + frame.len();
        match MavMessage::parse(MavlinkVersion::V2, raw.message_id(), raw.payload()) {
            Ok(msg) => out.frames.push(V2Frame {
                end: pos,
                header: MavHeader {
                    system_id: raw.system_id(),
                    component_id: raw.component_id(),
                    sequence: raw.sequence(),
                },
                msg,
            }),
            Err(_) => out.undecodable += 1,
        }
    }
    if first {
        out.leading = bytes.len();
    } else {
        out.trailing = bytes.len() - pos;
    }
    out
}

/// First position of `needle` in `hay` (a frame is nearly always right at the start).
fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    if hay.starts_with(needle) {
        return Some(0);
    }
    hay.windows(needle.len()).position(|w| w == needle)
}

/// One decoded flow message.
#[derive(Debug, Clone, Copy)]
pub(super) struct Obs {
    /// Time on the truth's axis, s.
    pub t: f64,
    /// Time on the wire, s: `time_usec` (OPTICAL_FLOW_RAD: the middle of its integration interval).
    pub wire_t: f64,
    /// Retina OF it reports, °/s.
    pub of: f64,
    pub quality: u8,
    /// The unmeasured axis, rad/s.
    pub x: f64,
}

/// Messages decoded from one output.
#[derive(Debug, Default)]
pub(super) struct Decoded {
    pub flow: Vec<Obs>,
    pub rad: Vec<Obs>,
    /// OPTICAL_FLOW_RAD intervals that do not start where the previous one ended.
    pub rad_not_contiguous: usize,
    pub heartbeats: usize,
    pub bad_frames: usize,
    /// (time_usec, flow_rate_y bits) of each OPTICAL_FLOW, to compare outputs.
    pub keys: Vec<(u64, u32)>,
    /// (`time_usec`, arrival on the truth's axis), s, of each OPTICAL_FLOW that was stamped on
    /// arrival (real time), for the wall-clock rate.
    pub stamped_flow: Vec<(f64, f64)>,
}

/// Builds [`Decoded`] from messages in stream order, each with its arrival on the truth's axis, s
/// (`None`: not stamped, a file; the wire time is then the truth's axis).
///
/// Stamped messages are placed at their wire time plus the median of (arrival − `time_usec`) over
/// the stamped OPTICAL_FLOW and OPTICAL_FLOW_RAD of the output: the typical transport (what an
/// autopilot reading the same port would see), one constant, so the placement follows the wire
/// times and not the moments a possibly descheduled reader got the bytes.
pub(super) fn collect(
    msgs: impl IntoIterator<Item = (Option<f64>, MavMessage)>,
    bad: usize,
) -> Decoded {
    let mut d = Decoded {
        bad_frames: bad,
        ..Decoded::default()
    };
    let mut last_rad_end: Option<u64> = None;
    let mut delays = Vec::new();
    for (arrival, m) in msgs {
        match m {
            MavMessage::OPTICAL_FLOW(f) => {
                let wire_t = f.time_usec as f64 * 1e-6;
                if let Some(a) = arrival.filter(|a| a.is_finite()) {
                    delays.push(a - wire_t);
                    d.stamped_flow.push((wire_t, a));
                }
                d.flow.push(Obs {
                    t: wire_t,
                    wire_t,
                    of: -(f.flow_rate_y as f64).to_degrees(),
                    quality: f.quality,
                    x: f.flow_rate_x as f64,
                });
                d.keys.push((f.time_usec, f.flow_rate_y.to_bits()));
            }
            MavMessage::OPTICAL_FLOW_RAD(r) => {
                let dt = r.integration_time_us as f64 * 1e-6;
                if let Some(end) = last_rad_end
                    && r.time_usec.checked_sub(r.integration_time_us as u64) != Some(end)
                {
                    d.rad_not_contiguous += 1;
                }
                last_rad_end = Some(r.time_usec);
                if dt <= 0.0 {
                    continue;
                }
                let sent = r.time_usec as f64 * 1e-6;
                if let Some(a) = arrival.filter(|a| a.is_finite()) {
                    delays.push(a - sent);
                }
                let wire_t = sent - dt / 2.0;
                d.rad.push(Obs {
                    t: wire_t,
                    wire_t,
                    of: -(r.integrated_y as f64 / dt).to_degrees(),
                    quality: r.quality,
                    x: r.integrated_x as f64 / dt,
                });
            }
            MavMessage::HEARTBEAT(_) => d.heartbeats += 1,
            _ => {}
        }
    }
    if let Some(offset) = median(delays) {
        for o in d.flow.iter_mut().chain(d.rad.iter_mut()) {
            o.t = o.wire_t + offset;
        }
    }
    d
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{HEARTBEAT_DATA, OPTICAL_FLOW_DATA, OPTICAL_FLOW_RAD_DATA};

    fn frame(seq: u8, msg: &MavMessage) -> Vec<u8> {
        let mut v = Vec::new();
        let h = MavHeader {
            system_id: 1,
            component_id: 158,
            sequence: seq,
        };
        mavlink::write_v2_msg(&mut v, h, msg).unwrap();
        v
    }

    fn flow(t_us: u64, rate_y: f32) -> MavMessage {
        MavMessage::OPTICAL_FLOW(OPTICAL_FLOW_DATA {
            time_usec: t_us,
            flow_rate_y: rate_y,
            quality: 100,
            ..Default::default()
        })
    }

    fn rad(t_us: u64, dt_us: u32) -> MavMessage {
        MavMessage::OPTICAL_FLOW_RAD(OPTICAL_FLOW_RAD_DATA {
            time_usec: t_us,
            integration_time_us: dt_us,
            quality: 100,
            ..Default::default()
        })
    }

    #[test]
    fn frames_come_with_their_end_offsets_and_headers() {
        let a = frame(1, &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()));
        let b = frame(2, &flow(10_000, -1.0));
        let bytes = [a.clone(), b.clone()].concat();
        let f = read_v2_frames(&bytes);
        assert_eq!(f.frames.len(), 2);
        assert_eq!(f.frames[0].end, a.len());
        assert_eq!(f.frames[1].end, a.len() + b.len());
        assert_eq!(f.frames[1].header.sequence, 2);
        assert_eq!(f.frames[1].header.component_id, 158);
        assert_eq!((f.undecodable, f.leading, f.trailing), (0, 0, 0));
        assert!(matches!(f.frames[1].msg, MavMessage::OPTICAL_FLOW(_)));
    }

    #[test]
    fn garbage_and_corrupt_frames_are_counted_and_skipped() {
        let a = frame(1, &flow(10_000, 1.0));
        let mut corrupt = frame(2, &flow(20_000, 2.0));
        let n = corrupt.len();
        corrupt[n - 5] ^= 0x40; // payload bit: CRC fails
        let c = frame(3, &flow(30_000, 3.0));
        let cut = frame(4, &flow(40_000, 4.0));
        let bytes = [
            vec![0x11, 0xFD, 0x03],
            a.clone(),
            corrupt,
            vec![0xFD, 0x00, 0x22],
            c.clone(),
            cut[..cut.len() - 3].to_vec(),
        ]
        .concat();
        let f = read_v2_frames(&bytes);
        let seqs: Vec<u8> = f.frames.iter().map(|x| x.header.sequence).collect();
        assert_eq!(seqs, [1, 3]);
        assert_eq!(f.undecodable, 1, "one run between frames 1 and 3");
        assert_eq!(f.leading, 3);
        assert_eq!(f.trailing, cut.len() - 3);
        assert_eq!(f.frames[1].end, bytes.len() - (cut.len() - 3));
    }

    #[test]
    fn a_signed_frame_is_read_whole() {
        // The signed flag set, the CRC redone over it, 13 signature bytes after the CRC.
        let mut s = frame(5, &flow(50_000, 5.0));
        s[2] |= 0x01;
        let n = s.len();
        let crc = mavlink::calculate_crc(&s[1..n - 2], MavMessage::extra_crc(100));
        s[n - 2..].copy_from_slice(&crc.to_le_bytes());
        s.extend([0xAB; 13]);
        let next = frame(6, &flow(60_000, 6.0));
        let bytes = [s.clone(), next].concat();
        let f = read_v2_frames(&bytes);
        let seqs: Vec<u8> = f.frames.iter().map(|x| x.header.sequence).collect();
        assert_eq!(seqs, [5, 6]);
        assert_eq!(f.frames[0].end, s.len());
        assert_eq!((f.undecodable, f.leading, f.trailing), (0, 0, 0));
    }

    #[test]
    fn nothing_decodable_is_all_leading() {
        let f = read_v2_frames(&[0xFD, 1, 2, 3, 4]);
        assert!(f.frames.is_empty());
        assert_eq!((f.leading, f.trailing, f.undecodable), (5, 0, 0));
        assert_eq!(read_v2_frames(&[]).leading, 0);
    }

    #[test]
    fn wire_times_set_rates_and_one_offset_places_stamped_messages() {
        // 100 Hz on the wire; arrivals 2 ms late, one of them 150 ms late (a descheduled reader).
        let msgs: Vec<(Option<f64>, MavMessage)> = (0..50)
            .flat_map(|k| {
                let t_us = 1_000_000 + k * 10_000;
                let late = if k == 20 { 0.150 } else { 0.002 };
                let a = Some(t_us as f64 * 1e-6 + late - 0.5);
                [(a, flow(t_us, 0.5)), (a, rad(t_us, 10_000))]
            })
            .collect();
        let d = collect(msgs, 0);
        assert_eq!(d.flow.len(), 50);
        assert_eq!(d.rad.len(), 50);
        assert_eq!(d.rad_not_contiguous, 0);
        for o in &d.flow {
            assert!((o.t - (o.wire_t - 0.498)).abs() < 1e-9, "{o:?}");
        }
        for (o, f) in d.rad.iter().zip(&d.flow) {
            assert!((f.wire_t - o.wire_t - 0.005).abs() < 1e-9);
        }
        assert_eq!(d.stamped_flow.len(), 50);
    }

    #[test]
    fn unstamped_messages_sit_at_their_wire_time_and_gaps_in_intervals_are_found() {
        let msgs = vec![
            (None, rad(1_000_000, 10_000)),
            (None, rad(1_010_000, 10_000)),
            (None, rad(1_030_000, 10_000)), // starts 10 ms after the previous ended
        ];
        let d = collect(msgs, 0);
        assert_eq!(d.rad_not_contiguous, 1);
        assert!(d.rad.iter().all(|o| o.t == o.wire_t));
        assert!((d.rad[0].t - 0.995).abs() < 1e-12);
        assert!(d.stamped_flow.is_empty());
    }
}
