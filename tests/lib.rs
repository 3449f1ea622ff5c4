//! End-to-end tests of the oflow crates and the `oflow` binary working together. The tests
//! live in `tests/`; this library locates the binary for them and copies fixture folders.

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

/// Copy the folder `from` to `to` recursively (a fixture the test then damages).
pub fn copy_tree(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).expect("create the copy's folder");
    for entry in std::fs::read_dir(from).expect("read the fixture folder") {
        let path = entry.expect("a fixture entry").path();
        let target = to.join(path.file_name().expect("a named entry"));
        if path.is_dir() {
            copy_tree(&path, &target);
        } else {
            std::fs::copy(&path, &target).expect("copy a fixture file");
        }
    }
}
