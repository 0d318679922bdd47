//! Raw V4L2 bindings (`linux/videodev2.h`): a replacement, through the workspace's
//! `[patch.crates-io]`, for the crates.io `v4l2-sys-mit` 0.3.0 that the `v4l` crate (and
//! nokhwa's Linux bindings through it) depend on. The crates.io crate runs bindgen in its build
//! script, which needs libclang on every machine that builds the rig; this one ships the
//! bindings bindgen generated, per target, in `bindings/TARGET.rs`. bindgen is an optional
//! build-dependency behind the `regenerate` feature, so a normal build compiles neither it nor
//! clang-sys; without the feature a target with no committed bindings (or
//! `V4L2_SYS_MIT_REGENERATE=1`) fails the build with a message saying to enable it.
//!
//! The items are those of the crates.io crate: the same header (`wrapper.h`) through the same
//! bindgen version (0.65.1) with the same default builder, so `v4l` sees no difference.
//!
//! Committed: `x86_64-unknown-linux-gnu` (Debian bookworm's `linux-libc-dev`, kernel 6.1
//! headers) and `aarch64-unknown-linux-gnu` (Debian's `linux-libc-dev-arm64-cross`, kernel 6.1
//! headers). Both were generated with libclang 14; regenerate them with:
//!
//! ```sh
//! V4L2_SYS_MIT_REGENERATE=1 cargo build -p v4l2-sys-mit --features regenerate
//! rustup target add aarch64-unknown-linux-gnu
//! BINDGEN_EXTRA_CLANG_ARGS_aarch64_unknown_linux_gnu=-I/usr/aarch64-linux-gnu/include \
//!     V4L2_SYS_MIT_REGENERATE=1 cargo check -p v4l2-sys-mit --features regenerate \
//!     --target aarch64-unknown-linux-gnu
//! ```
//!
//! (`V4L2_SYS_MIT_REGENERATE=1` makes the build script run bindgen and write its output over
//! `bindings/$TARGET.rs`.) The V4L2 userspace ABI is stable, so newer kernel headers only add
//! items; regenerate to use them.

#![allow(clippy::all)]
#![allow(deref_nullptr)]
#![allow(non_camel_case_types)]
#![allow(non_snake_case)]
#![allow(non_upper_case_globals)]
#![allow(missing_docs)]

include!(concat!(env!("OUT_DIR"), "/v4l2_bindings.rs"));
