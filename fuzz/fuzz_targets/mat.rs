//! Fuzz target `mat`: see `mvps_fuzz::mat` for what it reads and checks.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| mvps_fuzz::mat(data));
