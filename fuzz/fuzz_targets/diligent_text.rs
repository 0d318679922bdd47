//! Fuzz target `diligent_text`: see `mvps_fuzz::diligent_text` for what it reads and checks.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| mvps_fuzz::diligent_text(data));
