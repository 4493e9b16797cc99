//! MAVLink 2 message signing (<https://mavlink.io/en/guide/message_signing.html>), sans-I/O.
//!
//! A signed frame has the `0x01` incompatibility flag, its CRC computed over that header, and 13
//! bytes after the CRC: the link id, a 48-bit timestamp (10 µs units since 2015-01-01 00:00 UTC)
//! and the first 6 bytes of SHA-256(secret key ‖ the frame from STX to the timestamp).
//!
//! [`Signer`] signs outgoing frames: timestamps strictly increase (at least the clock, and one
//! more than the previous frame's), and start above a floor restored from the previous run
//! ([`Signer::with_floor`]) so that they keep increasing across restarts even on a computer whose
//! clock starts at 1970 (no RTC, no NTP yet). [`Verifier`] checks inbound frames: the signature,
//! and per stream (link id, system, component) a timestamp greater than the last one accepted (a
//! replayed frame is refused); a stream seen for the first time must not be more than a minute
//! behind our own timestamp. Nothing here reads a clock: the caller passes the time in.

use std::path::Path;

use sha2::{Digest, Sha256};

/// Length of the signature block after the CRC: link id, 6-byte timestamp, 6-byte signature.
pub const SIGNATURE_LEN: usize = 13;
/// The MAVLink 2 incompatibility flag of a signed frame.
pub const IFLAG_SIGNED: u8 = 0x01;
/// Unix time of the signing epoch (2015-01-01 00:00:00 UTC), s.
const EPOCH_2015_S: u64 = 1_420_070_400;
/// A new stream more than this far behind our timestamp is refused (one minute), 10 µs units.
const NEW_STREAM_WINDOW: u64 = 60 * 100_000;
/// Streams remembered (a stream is a link id, system and component).
const MAX_STREAMS: usize = 256;
/// Longest key file read, bytes.
const MAX_KEY_FILE: usize = 4096;
/// Largest 48-bit timestamp.
const TS_MAX: u64 = (1 << 48) - 1;

/// The signing timestamp (10 µs units since 2015-01-01) of a Unix time in µs (0 before 2015).
pub fn timestamp_of_unix_us(unix_us: u64) -> u64 {
    (unix_us.saturating_sub(EPOCH_2015_S * 1_000_000) / 10).min(TS_MAX)
}

/// A 32-byte MAVLink 2 secret key.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; 32]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the secret.
        write!(f, "SigningKey(…)")
    }
}

/// Why a key file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    /// The file cannot be read.
    #[error("signing key {path}: {why}")]
    Read {
        /// The file.
        path: String,
        /// The OS's reason.
        why: String,
    },
    /// The contents are not a key.
    #[error("signing key {path}: {why}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong with it.
        why: &'static str,
    },
}

impl SigningKey {
    /// A key from its 32 bytes.
    pub fn from_bytes(b: [u8; 32]) -> SigningKey {
        SigningKey(b)
    }

    /// The key's bytes.
    pub fn bytes(&self) -> &[u8; 32] {
        &self.0
    }

    /// The key of a passphrase: SHA-256 of its UTF-8 bytes (what MAVProxy's `signing setup
    /// PASSPHRASE` and pymavlink's examples use).
    pub fn from_passphrase(p: &str) -> SigningKey {
        SigningKey(Sha256::digest(p.as_bytes()).into())
    }

    /// Parses a key file's contents: 64 hex digits (the key's bytes in order; surrounding
    /// whitespace ignored), or else one line of passphrase (its key is SHA-256 of the line, a
    /// trailing newline not included). Errors name what is wrong, never the secret.
    pub fn parse(text: &[u8]) -> Result<SigningKey, &'static str> {
        let s = std::str::from_utf8(text)
            .map_err(|_| "not text (64 hex digits or a passphrase line)")?;
        let t = s.trim();
        if t.is_empty() {
            return Err("empty (expected 64 hex digits or one line of passphrase)");
        }
        if t.len() == 64 && t.bytes().all(|c| c.is_ascii_hexdigit()) {
            let mut k = [0u8; 32];
            for (i, b) in k.iter_mut().enumerate() {
                *b = u8::from_str_radix(&t[2 * i..2 * i + 2], 16).map_err(|_| "bad hex digit")?;
            }
            return Ok(SigningKey(k));
        }
        let line = s.strip_suffix('\n').unwrap_or(s);
        let line = line.strip_suffix('\r').unwrap_or(line);
        if line.contains('\n') {
            return Err("more than one line (expected 64 hex digits or one line of passphrase)");
        }
        if line.len() < 8 {
            return Err("passphrase shorter than 8 characters");
        }
        Ok(SigningKey::from_passphrase(line))
    }

    /// Reads and parses a key file ([`SigningKey::parse`]).
    pub fn load(path: &Path) -> Result<SigningKey, KeyError> {
        use std::io::Read;
        let read_err = |e: std::io::Error| KeyError::Read {
            path: path.display().to_string(),
            why: e.to_string(),
        };
        // A key file is short; a path to something endless (/dev/zero) must not hang us.
        let mut text = Vec::new();
        std::fs::File::open(path)
            .and_then(|f| f.take(MAX_KEY_FILE as u64 + 1).read_to_end(&mut text))
            .map_err(read_err)?;
        if text.len() > MAX_KEY_FILE {
            return Err(KeyError::Format {
                path: path.display().to_string(),
                why: "longer than 4 KiB (expected 64 hex digits or one line of passphrase)",
            });
        }
        SigningKey::parse(&text).map_err(|why| KeyError::Format {
            path: path.display().to_string(),
            why,
        })
    }

    /// The 6-byte signature of `signed` (a frame from STX through its timestamp).
    fn signature(&self, signed: &[u8]) -> [u8; 6] {
        let mut h = Sha256::new();
        h.update(self.0);
        h.update(signed);
        let d = h.finalize();
        let mut s = [0u8; 6];
        s.copy_from_slice(&d[..6]);
        s
    }
}

/// Signs outgoing frames (see the module docs).
#[derive(Clone, Debug)]
pub struct Signer {
    key: SigningKey,
    link_id: u8,
    /// The last timestamp used (or the floor before the first frame).
    last: u64,
}

/// Where the header fields sit in a v2 frame.
const V2_HEADER: usize = 10;

impl Signer {
    /// A signer whose timestamps start above `floor` (e.g. the last one used by the previous
    /// run, plus the time that may have passed unsaved).
    pub fn with_floor(key: SigningKey, link_id: u8, floor: u64) -> Signer {
        Signer {
            key,
            link_id,
            last: floor.min(TS_MAX),
        }
    }

    /// The last timestamp used.
    pub fn last_timestamp(&self) -> u64 {
        self.last
    }

    /// Signs an unsigned MAVLink 2 frame in place (STX to CRC, as `mavlink::write_v2_msg`
    /// writes it) with `clock` the signing timestamp of now ([`timestamp_of_unix_us`]): sets the
    /// flag, recomputes the CRC over the new header with the message's CRC_EXTRA, appends the
    /// signature block. A frame that is not an unsigned v2 frame is left as it is (false).
    pub fn sign(&mut self, frame: &mut Vec<u8>, crc_extra: u8, clock: u64) -> bool {
        if frame.len() < V2_HEADER + 2 || frame[0] != 0xFD || frame[2] != 0 {
            return false;
        }
        let crc_at = V2_HEADER + usize::from(frame[1]);
        if frame.len() != crc_at + 2 {
            return false;
        }
        frame[2] |= IFLAG_SIGNED;
        let crc = mavlink::calculate_crc(&frame[1..crc_at], crc_extra);
        frame[crc_at..crc_at + 2].copy_from_slice(&crc.to_le_bytes());
        let ts = clock.max(self.last + 1).min(TS_MAX);
        self.last = ts;
        frame.push(self.link_id);
        frame.extend_from_slice(&ts.to_le_bytes()[..6]);
        let sig = self.key.signature(frame);
        frame.extend_from_slice(&sig);
        true
    }
}

/// A signature block taken from an inbound frame.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SignatureBlock {
    /// Link id.
    pub link_id: u8,
    /// 48-bit timestamp, 10 µs units since 2015.
    pub timestamp: u64,
    /// The 6 signature bytes.
    pub value: [u8; 6],
    /// The frame from STX through the timestamp (what the signature covers).
    pub signed: Vec<u8>,
}

impl SignatureBlock {
    /// The block of a complete signed v2 frame (`None` if it is not one).
    pub fn of_frame(frame: &[u8]) -> Option<SignatureBlock> {
        if frame.len() < V2_HEADER + 2 + SIGNATURE_LEN
            || frame[0] != 0xFD
            || frame[2] & IFLAG_SIGNED == 0
        {
            return None;
        }
        let n = frame.len();
        let block = &frame[n - SIGNATURE_LEN..];
        let mut ts = [0u8; 8];
        ts[..6].copy_from_slice(&block[1..7]);
        let mut value = [0u8; 6];
        value.copy_from_slice(&block[7..]);
        Some(SignatureBlock {
            link_id: block[0],
            timestamp: u64::from_le_bytes(ts),
            value,
            signed: frame[..n - 6].to_vec(),
        })
    }
}

/// What the verifier says of an inbound frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Signed with our key, timestamp fresh.
    Good,
    /// Not signed (or MAVLink 1).
    Unsigned,
    /// Signed, but not with our key (or altered).
    BadSignature,
    /// Signed with our key, but its timestamp is not newer than its stream's last (a replay).
    Replayed,
    /// Signed with our key, a new stream more than a minute behind our timestamp.
    Stale,
}

impl Verdict {
    /// Why a frame was refused, for the log.
    pub fn reason(&self) -> &'static str {
        match self {
            Verdict::Good => "signed",
            Verdict::Unsigned => "not signed (a signing key is set)",
            Verdict::BadSignature => "signature does not match our key",
            Verdict::Replayed => "signature timestamp not newer than the stream's last (a replay)",
            Verdict::Stale => "signature timestamp more than a minute old on a new stream",
        }
    }
}

/// Checks inbound signatures (see the module docs).
#[derive(Clone, Debug)]
pub struct Verifier {
    key: SigningKey,
    /// (link id, system, component) → last timestamp accepted, oldest first.
    streams: Vec<((u8, u8, u8), u64)>,
}

impl Verifier {
    /// A verifier for `key`.
    pub fn new(key: SigningKey) -> Verifier {
        Verifier {
            key,
            streams: Vec::new(),
        }
    }

    /// Checks one frame from (`sysid`, `compid`) against our timestamp `ours` (the newest of our
    /// clock and what we sent). Only a good frame moves its stream's timestamp.
    pub fn verify(
        &mut self,
        sysid: u8,
        compid: u8,
        sig: Option<&SignatureBlock>,
        ours: u64,
    ) -> Verdict {
        let Some(s) = sig else {
            return Verdict::Unsigned;
        };
        if self.key.signature(&s.signed) != s.value {
            return Verdict::BadSignature;
        }
        let key = (s.link_id, sysid, compid);
        match self.streams.iter_mut().find(|e| e.0 == key) {
            Some(e) => {
                if s.timestamp <= e.1 {
                    return Verdict::Replayed;
                }
                e.1 = s.timestamp;
            }
            None => {
                if s.timestamp + NEW_STREAM_WINDOW < ours {
                    return Verdict::Stale;
                }
                if self.streams.len() == MAX_STREAMS {
                    self.streams.remove(0);
                }
                self.streams.push((key, s.timestamp));
            }
        }
        Verdict::Good
    }

    /// The newest timestamp accepted from any stream (0 before any).
    pub fn newest(&self) -> u64 {
        self.streams.iter().map(|e| e.1).max().unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::Message;
    use mavlink::dialects::common::{HEARTBEAT_DATA, MavMessage};

    fn frame() -> (Vec<u8>, u8) {
        let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA::default());
        let h = mavlink::MavHeader {
            system_id: 1,
            component_id: 192,
            sequence: 7,
        };
        let mut b = Vec::new();
        mavlink::write_v2_msg(&mut b, h, &msg).unwrap();
        (b, MavMessage::extra_crc(msg.message_id()))
    }

    #[test]
    fn key_file_forms() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF\n";
        let k = SigningKey::parse(hex.as_bytes()).unwrap();
        assert_eq!(k.bytes()[1], 0x11);
        assert_eq!(k.bytes()[31], 0xff);
        // A passphrase: SHA-256 of the line without its newline. Known vector: SHA-256("abc").
        let p = SigningKey::parse(b"abcdefgh\n").unwrap();
        assert_eq!(p, SigningKey::from_passphrase("abcdefgh"));
        let abc = SigningKey::from_passphrase("abc");
        assert_eq!(
            abc.bytes()[..4],
            [0xba, 0x78, 0x16, 0xbf],
            "SHA-256(\"abc\") starts ba7816bf"
        );
        for (bad, why) in [
            (&b""[..], "empty"),
            (b"  \n", "empty"),
            (b"short\n", "shorter"),
            (b"line one\nline two\n", "more than one line"),
            (&[0xff, 0xfe, 0x00][..], "not text"),
        ] {
            let e = SigningKey::parse(bad).unwrap_err();
            assert!(e.contains(why), "{bad:?}: {e}");
        }
        assert!(!format!("{k:?}").contains("11"), "the key is never printed");
        let e = SigningKey::load(Path::new("/nonexistent/key")).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/key"), "{e}");
        let e = SigningKey::load(Path::new("/dev/zero")).unwrap_err();
        assert!(e.to_string().contains("longer than 4 KiB"), "{e}");
    }

    #[test]
    fn signed_frames_verify_and_decode_and_replays_are_refused() {
        let key = SigningKey::from_passphrase("totflow test key");
        let mut s = Signer::with_floor(key.clone(), 3, 1000);
        let (mut f, extra) = frame();
        let plain = f.clone();
        assert!(s.sign(&mut f, extra, 500));
        assert_eq!(f.len(), plain.len() + SIGNATURE_LEN);
        assert_eq!(
            s.last_timestamp(),
            1001,
            "above the floor, whatever the clock"
        );
        // Still a frame the mavlink crate decodes (it checks the CRC over the flagged header).
        let mut rd = mavlink::MavlinkReader::new(f.as_slice());
        let (h, _) = rd
            .read_message::<MavMessage>(mavlink::MavlinkVersion::V2)
            .unwrap();
        assert_eq!(h.sequence, 7);
        let b = SignatureBlock::of_frame(&f).unwrap();
        assert_eq!((b.link_id, b.timestamp), (3, 1001));
        assert!(SignatureBlock::of_frame(&plain).is_none());
        let mut v = Verifier::new(key.clone());
        assert_eq!(v.verify(1, 192, Some(&b), 1001), Verdict::Good);
        assert_eq!(v.verify(1, 192, Some(&b), 1001), Verdict::Replayed);
        assert_eq!(v.verify(1, 192, None, 1001), Verdict::Unsigned);
        // The same frame from another system is another stream.
        assert_eq!(v.verify(2, 192, Some(&b), 1001), Verdict::Good);
        // Timestamps keep increasing with the clock, and past it when frames come fast.
        let (mut g, _) = frame();
        s.sign(&mut g, extra, 5000);
        let (mut g2, _) = frame();
        s.sign(&mut g2, extra, 5000);
        let b2 = SignatureBlock::of_frame(&g2).unwrap();
        assert_eq!(b2.timestamp, 5001);
        assert_eq!(v.verify(1, 192, Some(&b2), 5001), Verdict::Good);
        // Another key, or one flipped bit, is a bad signature.
        let mut other = Verifier::new(SigningKey::from_passphrase("another key!"));
        assert_eq!(other.verify(1, 192, Some(&b2), 0), Verdict::BadSignature);
        let mut flipped = g2.clone();
        flipped[11] ^= 1;
        let bf = SignatureBlock::of_frame(&flipped).unwrap();
        assert_eq!(v.verify(1, 192, Some(&bf), 0), Verdict::BadSignature);
        // A new stream a minute and more behind us is stale.
        let mut fresh = Verifier::new(key);
        assert_eq!(
            fresh.verify(1, 192, Some(&b2), 5001 + NEW_STREAM_WINDOW + 1),
            Verdict::Stale
        );
        assert_eq!(
            fresh.verify(1, 192, Some(&b2), 5001 + NEW_STREAM_WINDOW),
            Verdict::Good
        );
    }

    #[test]
    fn only_unsigned_v2_frames_are_signed() {
        let mut s = Signer::with_floor(SigningKey::from_bytes([7; 32]), 0, 0);
        let (mut f, extra) = frame();
        assert!(s.sign(&mut f, extra, 1));
        let before = f.clone();
        assert!(!s.sign(&mut f, extra, 2), "already signed");
        assert_eq!(f, before);
        let mut short = vec![0xFD, 9, 0];
        assert!(!s.sign(&mut short, extra, 3));
        let mut v1 = vec![0xFE; 20];
        assert!(!s.sign(&mut v1, extra, 3));
    }

    #[test]
    fn timestamps_from_unix_time() {
        assert_eq!(timestamp_of_unix_us(0), 0);
        assert_eq!(
            timestamp_of_unix_us(EPOCH_2015_S * 1_000_000 + 1_000_000),
            100_000
        );
    }
}
