//! `laco bench throughput` as a user runs it: tiny sizes, few iterations, all three
//! transports, valid JSON, clear errors, and no iceoryx2 files left behind.

use std::path::Path;
use std::process::Command;

mod common;
use common::laco;

/// Everything under /dev/shm and /tmp/iceoryx2 whose name starts with `prefix`.
fn files_with_prefix(prefix: &str) -> Vec<std::path::PathBuf> {
    fn walk(dir: &Path, prefix: &str, out: &mut Vec<std::path::PathBuf>) {
        let Ok(rd) = std::fs::read_dir(dir) else { return };
        for e in rd.flatten() {
            if e.file_name().to_string_lossy().starts_with(prefix) {
                out.push(e.path());
            }
            if e.file_type().map(|t| t.is_dir()).unwrap_or(false) {
                walk(&e.path(), prefix, out);
            }
        }
    }
    let mut out = Vec::new();
    walk(Path::new("/dev/shm"), prefix, &mut out);
    walk(Path::new("/tmp/iceoryx2"), prefix, &mut out);
    out
}

#[test]
fn json_has_every_transport_and_size_and_the_run_is_cleaned_up() {
    let out = laco()
        .args(["bench", "throughput", "--sizes", "512B,4KiB,1MiB", "--iters", "5", "--json"])
        .output()
        .expect("laco runs");
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    let results = v["results"].as_array().expect("results");
    assert_eq!(results.len(), 9, "3 transports x 3 sizes");
    for t in ["iceoryx2", "uds", "tcp"] {
        for bytes in [512u64, 4096, 1 << 20] {
            let r = results
                .iter()
                .find(|r| r["transport"] == t && r["bytes"].as_u64() == Some(bytes))
                .unwrap_or_else(|| panic!("no result for {t} at {bytes} B"));
            assert_eq!(r["iters"].as_u64(), Some(5));
            let p50 = r["p50_us"].as_f64().expect("p50_us");
            let p99 = r["p99_us"].as_f64().expect("p99_us");
            let mib = r["mib_per_s"].as_f64().expect("mib_per_s");
            assert!(p50 > 0.0 && p99 >= p50 && mib > 0.0, "{r}");
        }
    }
    let run_id = v["run_id"].as_str().expect("run_id");
    let left = files_with_prefix(&format!("{run_id}."));
    assert!(left.is_empty(), "left behind: {left:?}");
}

#[test]
fn the_table_names_the_transports() {
    let out = laco().args(["bench", "throughput", "--sizes", "1KiB", "--iters", "3"]).output().expect("laco runs");
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    for t in ["iceoryx2", "uds", "tcp", "p50", "p99", "MiB/s"] {
        assert!(text.contains(t), "{t} missing from:\n{text}");
    }
}

#[test]
fn a_bad_size_is_an_error_naming_it() {
    for bad in ["12XB", "1KiB,lots", "0"] {
        let out = laco().args(["bench", "throughput", "--sizes", bad]).output().expect("laco runs");
        assert!(!out.status.success(), "{bad} accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        let shown = bad.rsplit(',').next().unwrap_or(bad);
        assert!(err.contains(shown), "{bad}: {err}");
    }
    let out = laco().args(["bench", "throughput", "--iters", "0"]).output().expect("laco runs");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--iters"));
}

#[test]
fn the_peer_subcommand_is_hidden_and_checks_its_run_id() {
    let out = laco().args(["bench", "--help"]).output().expect("laco runs");
    let help = String::from_utf8_lossy(&out.stdout);
    assert!(help.contains("throughput") && !help.contains("throughput-peer"), "{help}");
    let out = laco()
        .args(["bench", "throughput-peer", "--run-id", "bad/id", "--transport", "uds"])
        .output()
        .expect("laco runs");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("bad/id"));
}

/// The pid of the running `throughput-peer` of `run_id` for `transport`, from /proc.
fn find_peer(run_id: &str, transport: &str) -> Option<u32> {
    for e in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else { continue };
        let args: Vec<String> = cmd.split(|&b| b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        let has = |a: &str, b: &str| args.windows(2).any(|w| w[0] == a && w[1] == b);
        if args.iter().any(|a| a == "throughput-peer") && has("--run-id", run_id) && has("--transport", transport) {
            return Some(pid);
        }
    }
    None
}

#[test]
fn a_peer_killed_mid_run_is_an_error_and_leaves_no_files() {
    use std::time::{Duration, Instant};
    for transport in ["iceoryx2", "uds"] {
        let bench = laco()
            .args(["bench", "throughput", "--sizes", "1KiB", "--iters", "1000000", "--transports", transport, "--json"])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("laco runs");
        // A generated run id is `laco_<pid>_<n>`; the bench's is the process's first.
        let run_id = format!("laco_{}_0", bench.id());
        let start = Instant::now();
        let pid = loop {
            if let Some(pid) = find_peer(&run_id, transport) {
                break pid;
            }
            assert!(start.elapsed() < Duration::from_secs(60), "no {transport} peer appeared");
            std::thread::sleep(Duration::from_millis(5));
        };
        std::thread::sleep(Duration::from_millis(200));
        let killed = Command::new("kill").args(["-9", &pid.to_string()]).status().expect("kill runs");
        assert!(killed.success());
        let out = bench.wait_with_output().expect("bench ends");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{transport}: the bench claimed success after its peer died");
        assert!(err.contains("exited early") && err.contains(transport), "{transport}: {err}");
        let left = files_with_prefix(&format!("{run_id}."));
        assert!(left.is_empty(), "{transport}: left behind: {left:?}");
    }
}
