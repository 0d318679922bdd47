//! What each fuzz target does with its input, as functions: the targets in `fuzz_targets/` call
//! them under libFuzzer, and the workspace's `tests/it/bad_inputs.rs` includes `readers.rs` and
//! `app.rs` to replay `fuzz/seeds/` and `fuzz/regressions/` on the stable toolchain in CI, so
//! every input that once crashed a reader stays a test. Each function must return for any
//! input: a panic is a finding.

mod readers;
pub use readers::*;

#[cfg(feature = "app")]
pub mod app;
