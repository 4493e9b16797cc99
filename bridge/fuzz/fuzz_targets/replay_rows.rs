#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| totflow_bridge::fuzzing::replay_rows(data));
