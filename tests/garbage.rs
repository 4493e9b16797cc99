//! Arbitrary bytes never panic the stream decoders, and a good frame after
//! garbage is still found: the inbound MAVLink framer of the bridge's links
//! and the sensor-board frame decoder.
use mavlink::MavHeader;
use mavlink::dialects::common::{HEARTBEAT_DATA, MavMessage};
use proptest::prelude::*;
use totflow_bridge::link::Framer;
use totflow_core::wire::frame::{Frame, FrameDecoder};

fn heartbeat() -> Vec<u8> {
    let mut v = Vec::new();
    let h = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 7,
    };
    mavlink::write_v2_msg(&mut v, h, &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default())).unwrap();
    v
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]
    #[test]
    fn mavlink_framer_survives_garbage(garbage in proptest::collection::vec(any::<u8>(), 0..600), split in 0usize..700) {
        let mut f = Framer::new();
        let mut bytes = garbage.clone();
        // A 0xFD in the garbage may claim up to 280 bytes: pad past it so the good frame is not inside a claimed frame.
        bytes.extend(std::iter::repeat_n(0u8, 300));
        bytes.extend(heartbeat());
        let cut = split.min(bytes.len());
        f.push(&bytes[..cut]);
        let mut got = Vec::new();
        while let Some(m) = f.next_message() { got.push(m); }
        f.push(&bytes[cut..]);
        while let Some(m) = f.next_message() { got.push(m); }
        prop_assert!(got.iter().any(|(h, m)| h.sequence == 7 && matches!(m, MavMessage::HEARTBEAT(_))));
    }

    #[test]
    fn board_frame_decoder_survives_garbage(garbage in proptest::collection::vec(any::<u8>(), 0..600)) {
        let mut d = FrameDecoder::new();
        let good = Frame { flags: 0, seq: 5, t_us: 123, codes: [100; 12] }.encode();
        let mut seqs: Vec<u32> = d.frames(&garbage).map(|f| f.seq).collect();
        seqs.extend(d.frames(&good).map(|f| f.seq));
        prop_assert!(seqs.contains(&5), "{seqs:?}");
    }
}
