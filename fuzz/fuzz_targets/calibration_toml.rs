//! Fuzz target `calibration_toml`: see `mvps_fuzz::calibration_toml` for what it reads and checks.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| mvps_fuzz::calibration_toml(data));
