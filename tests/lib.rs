//! End-to-end tests of the oflow crates and the `oflow` binary working together. The tests
//! live in `tests/`; this library only locates the binary for them.

use std::path::PathBuf;

/// Path of the `oflow` binary built by the same `cargo test` invocation (it sits next to the
/// test executable's `deps/` folder).
pub fn oflow_bin() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(|deps| deps.parent())
        .expect("target/<profile>/deps layout");
    let bin = dir.join(format!("oflow{}", std::env::consts::EXE_SUFFIX));
    assert!(
        bin.exists(),
        "{} is missing: build it first (`cargo xtask test` and `cargo test --workspace` do)",
        bin.display()
    );
    bin
}
