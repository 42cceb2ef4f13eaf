//! `laco bench throughput` as a user runs it: tiny sizes, few iterations, short streams,
//! all three transports and two receiver counts, valid JSON with every part's rows, clear
//! errors naming the option, and no iceoryx2 files left behind. Structure and accounting
//! are asserted, never speed (the machines are shared).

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

/// The fields every row has (null where they do not apply to its part).
const ROW_FIELDS: [&str; 17] = [
    "part", "transport", "bytes", "receivers", "touch", "iters", "warmup", "p50_us", "p99_us", "rtt_p50_us", "gib_per_s", "mib_per_s",
    "msgs_per_s", "sent", "received", "dropped", "refused",
];

/// `row[key]` as a number, or a panic naming the row.
fn num(row: &serde_json::Value, key: &str) -> f64 {
    row[key].as_f64().unwrap_or_else(|| panic!("{key} is not a number in {row}"))
}

fn count(row: &serde_json::Value, key: &str) -> u64 {
    row[key].as_u64().unwrap_or_else(|| panic!("{key} is not a count in {row}"))
}

fn is_null(row: &serde_json::Value, keys: &[&str]) {
    for k in keys {
        assert!(row[*k].is_null(), "{k} should be null in {row}");
    }
}

fn check_latency(rows: &[&serde_json::Value]) {
    assert_eq!(rows.len(), 3 * 2 * 2, "3 transports x 2 receiver counts x 2 touches");
    for t in ["iceoryx2", "uds", "tcp"] {
        for r in [1u64, 3] {
            for touch in ["none", "all"] {
                let found: Vec<_> = rows.iter().filter(|x| x["transport"] == t && x["receivers"].as_u64() == Some(r) && x["touch"] == touch).collect();
                assert_eq!(found.len(), 1, "{t} x {r} receivers x touch {touch}");
                let row = found[0];
                assert_eq!(row["bytes"].as_u64(), Some(4096), "{row}");
                assert_eq!(row["iters"].as_u64(), Some(20), "{row}");
                count(row, "warmup");
                let (p50, p99) = (num(row, "p50_us"), num(row, "p99_us"));
                assert!(p50 > 0.0 && p50 <= p99, "{row}");
                assert!(num(row, "rtt_p50_us") > 0.0 && num(row, "gib_per_s") > 0.0 && num(row, "mib_per_s") > 0.0, "{row}");
                is_null(row, &["msgs_per_s", "sent", "received", "dropped", "refused"]);
            }
        }
    }
}

fn check_ceilings(rows: &[&serde_json::Value]) {
    assert_eq!(rows.len(), 4, "memcpy and crc32 at 4KiB and 14KiB");
    for what in ["memcpy", "crc32"] {
        for bytes in [4096u64, 14 << 10] {
            let row = rows
                .iter()
                .find(|x| x["transport"] == what && x["part"] == what && x["bytes"].as_u64() == Some(bytes))
                .unwrap_or_else(|| panic!("no {what} row at {bytes} B"));
            assert_eq!((row["receivers"].as_u64(), row["touch"].as_str()), (Some(1), Some("all")), "{row}");
            assert!(num(row, "p50_us") > 0.0 && num(row, "p50_us") <= num(row, "p99_us") && num(row, "gib_per_s") > 0.0, "{row}");
            is_null(row, &["msgs_per_s", "sent", "received", "dropped", "refused", "rtt_p50_us", "warmup"]);
        }
    }
}

fn check_sustained(rows: &[&serde_json::Value]) {
    assert_eq!(rows.len(), 3 * 2, "3 transports x (1 and the largest receiver count)");
    for t in ["iceoryx2", "uds", "tcp"] {
        for r in [1u64, 3] {
            let row = rows
                .iter()
                .find(|x| x["transport"] == t && x["receivers"].as_u64() == Some(r))
                .unwrap_or_else(|| panic!("no sustained row for {t} x {r}"));
            assert_eq!((row["bytes"].as_u64(), row["touch"].as_str()), (Some(14 << 10), Some("all")), "{row}");
            let (sent, received, dropped) = (count(row, "sent"), count(row, "received"), count(row, "dropped"));
            assert_eq!(sent, received + dropped, "{row}");
            assert_eq!(sent % r, 0, "sent counts every message once per receiver: {row}");
            assert!(received > 0, "{row}");
            count(row, "refused");
            if t != "iceoryx2" {
                // Sockets block the writer: back-pressure, never a loss.
                assert_eq!((dropped, count(row, "refused")), (0, 0), "{row}");
            }
            assert!(num(row, "msgs_per_s") > 0.0 && num(row, "gib_per_s") > 0.0, "{row}");
            is_null(row, &["p50_us", "p99_us", "rtt_p50_us", "iters", "warmup"]);
        }
    }
}

#[test]
fn json_has_every_part_transport_receiver_count_and_touch_and_the_run_is_cleaned_up() {
    let out = laco()
        .args(["bench", "throughput", "--sizes", "4KiB", "--iters", "20", "--receivers", "1,3", "--touch", "both"])
        .args(["--sustained-secs", "0.3", "--sustained-sizes", "14KiB", "--json"])
        .output()
        .expect("laco runs");
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    let results = v["results"].as_array().expect("results");
    for row in results {
        let keys: std::collections::BTreeSet<&str> = row.as_object().expect("a row is an object").keys().map(String::as_str).collect();
        assert_eq!(keys, ROW_FIELDS.into_iter().collect(), "{row}");
        assert!(row["transport"].is_string() && row["bytes"].is_u64() && row["receivers"].is_u64(), "{row}");
        assert!(row["touch"] == "none" || row["touch"] == "all", "{row}");
    }
    let part = |p: &str| results.iter().filter(|r| r["part"] == p).collect::<Vec<_>>();
    check_latency(&part("latency"));
    check_ceilings(&[part("memcpy"), part("crc32")].concat());
    check_sustained(&part("sustained"));
    assert_eq!(results.len(), 12 + 4 + 6, "no other rows");
    assert!(v["sustained"].as_str().is_some_and(|d| d.contains("subscriber buffer")), "{}", v["sustained"]);
    let run_id = v["run_id"].as_str().expect("run_id");
    let left = files_with_prefix(&format!("{run_id}."));
    assert!(left.is_empty(), "left behind: {left:?}");
    let socket = std::env::temp_dir().join(format!("{run_id}.uds"));
    assert!(!socket.exists(), "left behind: {}", socket.display());
}

#[test]
fn the_table_names_the_parts_and_the_transports() {
    let out = laco()
        .args(["bench", "throughput", "--sizes", "1KiB", "--iters", "3", "--receivers", "1"])
        .args(["--sustained-secs", "0.1", "--sustained-sizes", "1KB"])
        .output()
        .expect("laco runs");
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    for t in ["latency", "ceilings", "sustained", "iceoryx2", "uds", "tcp", "memcpy", "crc32", "p50", "p99", "GiB/s", "msgs/s", "dropped", "1KB"] {
        assert!(text.contains(t), "{t} missing from:\n{text}");
    }
}

#[test]
fn without_a_sustained_part_there_are_no_sustained_rows() {
    let out = laco()
        .args(["bench", "throughput", "--sizes", "1KiB", "--iters", "3", "--receivers", "1", "--touch", "all"])
        .args(["--transports", "iceoryx2", "--sustained-secs", "0", "--json"])
        .output()
        .expect("laco runs");
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    let results = v["results"].as_array().expect("results");
    let parts: Vec<(&str, &str)> = results.iter().map(|r| (r["part"].as_str().unwrap(), r["touch"].as_str().unwrap())).collect();
    assert_eq!(parts, [("memcpy", "all"), ("crc32", "all"), ("latency", "all")], "{results:?}");
    assert!(v["sustained"].is_null());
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
fn bad_options_are_errors_naming_the_option() {
    let cases: [(&str, &str); 16] = [
        ("--receivers", ""),
        ("--receivers", ","),
        ("--receivers", "0"),
        ("--receivers", "17"),
        ("--receivers", "1,x"),
        ("--receivers", "-3"),
        ("--sustained-secs", "-1"),
        ("--sustained-secs", "NaN"),
        ("--sustained-secs", "inf"),
        ("--sustained-secs", "soon"),
        ("--touch", "some"),
        ("--touch", ""),
        ("--sustained-sizes", ""),
        ("--sustained-sizes", "14KB,0"),
        ("--sizes", ""),
        ("--transports", "udp"),
    ];
    for (opt, value) in cases {
        let out = laco().args(["bench", "throughput", opt, value]).output().expect("laco runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{opt} {value:?} accepted");
        assert!(err.contains(opt), "{opt} {value:?}: {err}");
        assert!(!err.contains("panicked"), "{opt} {value:?}: {err}");
    }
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
    // Three receivers: one of them dies, and the bench says so.
    for transport in ["iceoryx2", "uds"] {
        let bench = laco()
            .args(["bench", "throughput", "--sizes", "1KiB", "--iters", "1000000", "--receivers", "3", "--transports", transport, "--json"])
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

#[test]
fn zenoh_over_loopback_delivers_every_message_checked_and_leaves_nothing() {
    let out = laco()
        .args(["bench", "throughput", "--transports", "zenoh", "--sizes", "4KiB,64KiB", "--iters", "20", "--receivers", "1,3", "--touch", "all"])
        .args(["--sustained-secs", "0.3", "--sustained-sizes", "14KB", "--json"])
        .output()
        .expect("laco runs");
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    let results = v["results"].as_array().expect("results");
    let latency: Vec<_> = results.iter().filter(|r| r["part"] == "latency").collect();
    assert_eq!(latency.len(), 2 * 2, "2 sizes x 2 receiver counts: {latency:?}");
    for row in &latency {
        assert_eq!((row["transport"].as_str(), row["touch"].as_str(), row["iters"].as_u64()), (Some("zenoh"), Some("all"), Some(20)), "{row}");
        let (p50, p99) = (num(row, "p50_us"), num(row, "p99_us"));
        assert!(p50 > 0.0 && p50 <= p99 && num(row, "rtt_p50_us") >= p50, "{row}");
    }
    let sustained: Vec<_> = results.iter().filter(|r| r["part"] == "sustained").collect();
    assert_eq!(sustained.len(), 2, "1 and 3 receivers: {sustained:?}");
    for row in sustained {
        let (sent, received) = (count(row, "sent"), count(row, "received"));
        // Reliable with congestion control Block: the sender is held back, nothing is lost.
        assert!(received > 0 && sent == received && count(row, "dropped") == 0, "{row}");
        assert_eq!(sent % count(row, "receivers"), 0, "{row}");
    }
    assert!(results.iter().all(|r| ["latency", "sustained", "memcpy", "crc32"].contains(&r["part"].as_str().unwrap_or("")) && (r["transport"] == "zenoh" || r["part"] != "latency")));
    let run_id = v["run_id"].as_str().expect("run_id");
    assert!(files_with_prefix(&format!("{run_id}.")).is_empty());
    // Every transport name is accepted, and a wrong one is named with the ones there are.
    let out = laco().args(["bench", "throughput", "--transports", "zenho"]).output().expect("laco runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("\"zenho\"") && err.contains("zenoh"), "{err}");
}
