//! Fuzz target `frame_decoder`: see `mvps_fuzz::frame_decoder` for what it reads and checks.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| mvps_fuzz::frame_decoder(data));
