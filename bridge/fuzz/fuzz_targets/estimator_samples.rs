#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| totflow_bridge::fuzzing::estimator_samples(data));
