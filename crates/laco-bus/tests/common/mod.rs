//! Helpers shared by the bus tests: a test header, an independent scan for a run's files,
//! and re-running this test binary as a child process.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use laco_bus::{RunId, ZeroCopySend};

/// The header the tests send.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("laco::test::TestHeader/1")]
pub struct TestHeader {
    pub seq: u64,
    pub sender: u32,
    pub flags: u32,
}

/// Another header, to check that a type mismatch is refused.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("laco::test::OtherHeader/1")]
pub struct OtherHeader {
    pub x: u32,
}

/// Every path under /dev/shm and /tmp/iceoryx2 whose name starts with the run's prefix,
/// found without the crate's own listing.
pub fn files_with_prefix(run: &RunId) -> Vec<PathBuf> {
    fn walk(dir: &Path, prefix: &str, out: &mut Vec<PathBuf>) {
        let Ok(rd) = std::fs::read_dir(dir) else { return };
        for e in rd.flatten() {
            let p = e.path();
            if e.file_name().to_string_lossy().starts_with(prefix) {
                out.push(p.clone());
            }
            if e.file_type().map(|t| t.is_dir()).unwrap_or(false) {
                walk(&p, prefix, out);
            }
        }
    }
    let prefix = run.prefix();
    let mut out = Vec::new();
    walk(Path::new("/dev/shm"), &prefix, &mut out);
    walk(Path::new("/tmp/iceoryx2"), &prefix, &mut out);
    out
}

/// Node folders (`/tmp/iceoryx2/nodes/<id>/`) that hold files of the run.
pub fn node_dirs_of(run: &RunId) -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = files_with_prefix(run)
        .into_iter()
        .filter_map(|p| p.parent().map(Path::to_path_buf))
        .filter(|d| d.parent() == Some(Path::new("/tmp/iceoryx2/nodes")))
        .collect();
    dirs.sort();
    dirs.dedup();
    dirs
}

pub const ROLE_VAR: &str = "LACO_BUS_TEST_ROLE";
pub const RUN_VAR: &str = "LACO_BUS_TEST_RUN";

/// Starts this test binary again, running only `entry` with the role and run in its
/// environment.
pub fn spawn_child(entry: &str, role: &str, run: &RunId) -> Child {
    let exe = std::env::current_exe().expect("test binary path");
    Command::new(exe)
        .args([entry, "--exact", "--nocapture", "--test-threads=1"])
        .env(ROLE_VAR, role)
        .env(RUN_VAR, run.as_str())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("child starts")
}

/// Waits for a child's exit, killing it after `timeout`.
pub fn wait_exit(child: &mut Child, timeout: Duration) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(s) = child.try_wait().expect("try_wait") {
            return s;
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let s = child.wait().expect("wait");
            panic!("child did not exit within {timeout:?} ({s})");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}
