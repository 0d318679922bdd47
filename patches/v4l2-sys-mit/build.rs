//! Provides the V4L2 bindings to `src/lib.rs` as `$OUT_DIR/v4l2_bindings.rs`: a copy of the
//! committed `bindings/$TARGET.rs` where there is one, so the build needs no libclang and no
//! bindgen. Only with the `regenerate` feature can it run bindgen on `wrapper.h`, as the
//! crates.io crate always does: for a target without committed bindings, or, with
//! `V4L2_SYS_MIT_REGENERATE=1`, to write them over the committed file. See `src/lib.rs` for
//! the regeneration command.

use std::env;
use std::path::{Path, PathBuf};

fn main() {
    let target = env::var("TARGET").expect("cargo sets TARGET for build scripts");
    let manifest_dir =
        PathBuf::from(env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"));
    let out =
        PathBuf::from(env::var("OUT_DIR").expect("cargo sets OUT_DIR")).join("v4l2_bindings.rs");
    let committed = manifest_dir.join("bindings").join(format!("{target}.rs"));
    let regenerate = env::var_os("V4L2_SYS_MIT_REGENERATE").is_some_and(|v| v == "1");
    println!("cargo:rerun-if-changed=wrapper.h");
    println!("cargo:rerun-if-changed={}", committed.display());
    println!("cargo:rerun-if-env-changed=V4L2_SYS_MIT_REGENERATE");

    if committed.is_file() && !regenerate {
        if let Err(e) = std::fs::copy(&committed, &out) {
            panic!(
                "cannot copy {} to {}: {e}",
                committed.display(),
                out.display()
            );
        }
        return;
    }
    generate(&manifest_dir, &target, &committed, &out, regenerate);
}

#[cfg(feature = "regenerate")]
fn generate(manifest_dir: &Path, target: &str, committed: &Path, out: &Path, regenerate: bool) {
    // The same builder the crates.io crate uses, so both give the same items.
    let bindings = bindgen::Builder::default()
        .header(manifest_dir.join("wrapper.h").to_string_lossy())
        .generate()
        .unwrap_or_else(|e| {
            panic!(
                "no committed V4L2 bindings for {target} (looked for {}), and bindgen failed: {e}; \
                 bindgen needs libclang (Debian/Ubuntu: libclang-dev) and the kernel headers of the target",
                committed.display()
            )
        });
    bindings
        .write_to_file(out)
        .unwrap_or_else(|e| panic!("cannot write {}: {e}", out.display()));
    if regenerate {
        bindings
            .write_to_file(committed)
            .unwrap_or_else(|e| panic!("cannot write {}: {e}", committed.display()));
        println!("cargo:warning=regenerated {}", committed.display());
    }
}

#[cfg(not(feature = "regenerate"))]
fn generate(_manifest_dir: &Path, target: &str, committed: &Path, _out: &Path, regenerate: bool) {
    let why = if regenerate {
        "V4L2_SYS_MIT_REGENERATE=1 asks to regenerate the committed bindings".to_owned()
    } else {
        format!(
            "there are no committed V4L2 bindings for {target} (looked for {})",
            committed.display()
        )
    };
    panic!(
        "{why}, which runs bindgen, and this build has no bindgen: enable the `regenerate` \
         feature of v4l2-sys-mit (`cargo build -p v4l2-sys-mit --features regenerate`; bindgen \
         needs libclang, Debian/Ubuntu: libclang-dev)"
    );
}
