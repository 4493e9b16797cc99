//! The fuzz targets (`totflow_bridge::fuzzing`) on their committed seeds and on deterministic
//! mutations of them — byte flips, insertions, deletions, truncations, splices — so that every
//! `cargo test` re-checks what the coverage-guided runs in `bridge/fuzz/` exercise, without
//! libFuzzer. A panic here names the target, the seed and the mutation.
use std::path::Path;

use totflow_bridge::fuzzing;

type Target = fn(&[u8]);

const TARGETS: [(&str, Target); 5] = [
    ("frame_decoder", fuzzing::frame_decoder),
    ("estimator_samples", fuzzing::estimator_samples),
    ("replay_rows", fuzzing::replay_rows),
    ("inbound_mavlink", fuzzing::inbound_mavlink),
    ("config_file", fuzzing::config_file),
];

/// xorshift64*: the same mutations on every run.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn mutate(seed: &[u8], other: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut v = seed.to_vec();
    for _ in 0..1 + rng.below(4) {
        match rng.below(6) {
            0 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] ^= 1 << rng.below(8);
            }
            1 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] = [0x00, 0xFF, 0xA5, 0x5A, 0xFD, 0xFE, b',', b'\n', b'='][rng.below(9)];
            }
            2 => {
                let i = rng.below(v.len() + 1);
                v.insert(i, rng.next() as u8);
            }
            3 if !v.is_empty() => {
                let i = rng.below(v.len());
                let n = rng.below(16).min(v.len() - i);
                v.drain(i..i + n);
            }
            4 => v.truncate(rng.below(v.len() + 1)),
            _ if !other.is_empty() => {
                let i = rng.below(v.len() + 1);
                let j = rng.below(other.len());
                let n = rng.below(64).min(other.len() - j);
                v.splice(i..i, other[j..j + n].iter().copied());
            }
            _ => {}
        }
    }
    v
}

#[test]
fn fuzz_targets_survive_their_seeds_and_mutations() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds");
    for (name, target) in TARGETS {
        let dir = root.join(name);
        let mut seeds: Vec<(String, Vec<u8>)> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .map(|e| {
                let p = e.expect("dir entry").path();
                let data = std::fs::read(&p).expect("seed");
                (p.file_name().unwrap().to_string_lossy().into_owned(), data)
            })
            .collect();
        seeds.sort();
        assert!(seeds.len() >= 3, "{name}: only {} seeds", seeds.len());
        let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
        for (i, (seed_name, seed)) in seeds.iter().enumerate() {
            target(seed);
            let other = &seeds[(i + 1) % seeds.len()].1;
            for k in 0..1500 {
                let m = mutate(seed, other, &mut rng);
                let r = std::panic::catch_unwind(|| target(&m));
                assert!(
                    r.is_ok(),
                    "{name}: seed {seed_name}, mutation {k} ({} bytes) panicked",
                    m.len()
                );
            }
        }
    }
}

/// The inbound seeds reach what they are for: parameters set and refused, signed frames taken,
/// forged, replayed, stale and unsigned ones refused.
#[test]
fn inbound_seeds_reach_parameters_and_signing() {
    let seed = |n: &str| {
        std::fs::read(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("fuzz/seeds/inbound_mavlink")
                .join(n),
        )
        .unwrap()
    };
    let s = fuzzing::inbound_mavlink_stats(&seed("autopilot_mix"));
    assert_eq!((s.param_sets, s.param_sets_refused), (3, 1), "{s:?}");
    // The list (6), two reads, four sets answered.
    assert_eq!(s.param_values_sent, 6 + 2 + 4, "{s:?}");
    let s = fuzzing::inbound_mavlink_stats(&seed("signing_mix"));
    assert_eq!((s.param_sets, s.commands), (1, 1), "{s:?}");
    assert_eq!((s.unsigned_refused, s.bad_signature), (1, 3), "{s:?}");
}
