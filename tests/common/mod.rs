//! What every end-to-end test needs: the `laco` binary of this build.
#![allow(dead_code)] // each test file uses its own part

use std::process::Command;

/// The `laco` binary cargo built for these tests.
pub fn laco() -> Command {
    Command::new(env!("CARGO_BIN_EXE_laco"))
}

/// `laco run ARGS --json`, which must succeed; its JSON.
pub fn run_json(args: &[&str]) -> serde_json::Value {
    let out = laco().arg("run").args(args).arg("--json").output().expect("laco runs");
    assert!(out.status.success(), "laco run {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("JSON on stdout")
}

/// Files iceoryx2 keeps for runs whose prefix starts with `prefix` (none may stay once a
/// run is over).
pub fn iceoryx2_files(prefix: &str) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for dir in ["/dev/shm", "/tmp/iceoryx2", "/tmp/iceoryx2/services", "/tmp/iceoryx2/nodes"] {
        if let Ok(rd) = std::fs::read_dir(dir) {
            out.extend(rd.flatten().filter(|e| e.file_name().to_string_lossy().starts_with(prefix)).map(|e| e.path()));
        }
    }
    out
}
