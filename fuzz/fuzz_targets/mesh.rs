//! Fuzz target `mesh`: see `mvps_fuzz::mesh` for what it reads and checks.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| mvps_fuzz::mesh(data));
