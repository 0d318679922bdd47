//! Fuzz target `image`: see `mvps_fuzz::image` for what it reads and checks.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| mvps_fuzz::image(data));
