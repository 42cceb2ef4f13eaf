//! Run isolation: every run has its own iceoryx2 prefix, its processes create their nodes
//! under it, and when the run ends everything iceoryx2 left on disk under that prefix is
//! removed.
//!
//! Where iceoryx2 0.10 keeps a run's files (found by listing them during a run, see the
//! tests), with `P` the run's prefix (`<run id>.`):
//!
//! - `/dev/shm/P*`: data segments (`.data`), dynamic service state (`.dynamic`), zero-copy
//!   connections (`.connection`), event state (`.event_mgmt`) and one `…_node.<version>.global_mgmt`
//!   file per prefix that iceoryx2 itself never removes, even after a clean exit;
//! - `/tmp/iceoryx2/P*.event`: the Unix datagram sockets behind event services;
//! - `/tmp/iceoryx2/services/P*.service`: static service configurations;
//! - `/tmp/iceoryx2/nodes/P<node id>.node_monitor{,_context,_owner_lock}`: node liveness;
//! - `/tmp/iceoryx2/nodes/<node id>/P*`: node details, service and port tags (the folder
//!   itself carries no prefix, only the files in it).
//!
//! Cleanup ([`Run::cleanup`]) first lets iceoryx2 clean up after dead nodes of the run
//! (`Node::list` + `DeadNodeView::try_remove_stale_resources`), then removes whatever still
//! carries the prefix in those folders, and node folders it emptied.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::node::{Node, NodeBuilder, NodeState};
use iceoryx2::prelude::{CallbackProgression, FileName, NodeName, SemanticString, SignalHandlingMode, ipc};

use crate::error::{BusError, IpcOp};

/// Set once a wait of this process saw SIGINT or SIGTERM. iceoryx2 hands a termination
/// request to the one wait that fetches it (fetching resets its flag), so of several
/// threads waiting side by side (`laco bench suite` running routes in parallel) only one
/// would stop and the others would drive on. Every wait with signal handling records the
/// request here and checks it first, so all of them stop.
static TERMINATION_SEEN: AtomicBool = AtomicBool::new(false);

/// Whether a termination request reached a wait of this process with signal handling
/// `mode` (always false with signal handling off).
pub(crate) fn termination_seen(mode: SignalHandlingMode) -> bool {
    mode == SignalHandlingMode::HandleTerminationRequests && TERMINATION_SEEN.load(Ordering::SeqCst)
}

/// Records that a wait saw a termination request.
pub(crate) fn record_termination() {
    TERMINATION_SEEN.store(true, Ordering::SeqCst);
}

/// Longest run id accepted: the prefix is part of every file name (255 bytes at most) and
/// iceoryx2 appends up to ~130 bytes of hashes and ids.
pub const MAX_RUN_ID_LEN: usize = 64;

/// Identifies one run; its iceoryx2 prefix is `<id>.`. Children get it on their command line.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RunId(String);

impl RunId {
    /// Checks a run id: 1 to 64 characters of `A-Z a-z 0-9 _ -`. The dot that ends the prefix
    /// cannot occur in an id, so no run's prefix is the start of another's.
    pub fn parse(id: &str) -> Result<RunId, BusError> {
        let bad = |reason| Err(BusError::InvalidRunId { id: id.to_string(), reason });
        if id.is_empty() {
            return bad("it is empty");
        }
        if id.len() > MAX_RUN_ID_LEN {
            return bad("it is longer than 64 characters");
        }
        if !id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-') {
            return bad("only A-Z, a-z, 0-9, '_' and '-' are allowed");
        }
        if id.starts_with("iox2") {
            return bad("ids starting with 'iox2' would collide with iceoryx2's default prefix");
        }
        Ok(RunId(id.to_string()))
    }

    /// A fresh id for this process: `laco_<pid>_<counter>`.
    pub fn generate() -> RunId {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        RunId(format!("laco_{}_{n}", std::process::id()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The iceoryx2 prefix of every file of this run.
    pub fn prefix(&self) -> String {
        format!("{}.", self.0)
    }
}

impl std::fmt::Display for RunId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for RunId {
    type Err = BusError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        RunId::parse(s)
    }
}

/// CLOCK_MONOTONIC in nanoseconds: one clock for every process on the host, so a send time
/// written by one process can be subtracted from a receive time read in another.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    if rc != 0 {
        return 0;
    }
    (ts.tv_sec as u64).saturating_mul(1_000_000_000).saturating_add(ts.tv_nsec as u64)
}

/// A run: its id and the iceoryx2 configuration (with the run's prefix) that all of its
/// nodes use.
#[derive(Debug, Clone)]
pub struct Run {
    id: RunId,
    config: Config,
    signals: SignalHandlingMode,
}

impl Run {
    /// The run's configuration: iceoryx2's defaults (no config file is read, so every process
    /// of the run agrees) with `global.prefix` set to the run's prefix.
    pub fn new(id: RunId) -> Result<Run, BusError> {
        let mut config = Config::default();
        let prefix = id.prefix();
        config.global.prefix = FileName::new(prefix.as_bytes())
            .map_err(|_| BusError::InvalidRunId { id: id.to_string(), reason: "not a valid iceoryx2 file name prefix" })?;
        Ok(Run { id, config, signals: SignalHandlingMode::HandleTerminationRequests })
    }

    /// Whether iceoryx2 captures SIGINT/SIGTERM for this run's nodes and wait sets (the
    /// default): waits then return [`crate::WaitOutcome::Interrupted`] instead of the process
    /// dying with its files left behind.
    pub fn with_signal_handling(mut self, on: bool) -> Run {
        self.signals = if on { SignalHandlingMode::HandleTerminationRequests } else { SignalHandlingMode::Disabled };
        self
    }

    pub fn id(&self) -> &RunId {
        &self.id
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    pub(crate) fn signal_handling(&self) -> SignalHandlingMode {
        self.signals
    }

    /// Creates a node of this run (`NodeBuilder::new().config(&cfg).create::<ipc::Service>()`).
    pub fn node(&self, name: &str) -> Result<RunNode, BusError> {
        let node_name = NodeName::new(name).map_err(|e| BusError::InvalidName {
            kind: "node",
            name: name.to_string(),
            run: self.id.to_string(),
            reason: format!("{e:?}"),
        })?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&self.config)
            .signal_handling_mode(self.signals)
            .create::<ipc::Service>()
            .map_err(|e| BusError::ipc(IpcOp::CreateNode, name, &self.id, e))?;
        Ok(RunNode { node, run: self.clone(), name: name.to_string() })
    }

    /// Counts the live nodes of this run (their owning process still holds their lock).
    pub fn alive_nodes(&self) -> Result<usize, BusError> {
        let mut alive = 0;
        Node::<ipc::Service>::list(&self.config, |state| {
            if matches!(state, NodeState::Alive(_)) {
                alive += 1;
            }
            CallbackProgression::Continue
        })
        .map_err(|e| BusError::ipc(IpcOp::ListNodes, "*", &self.id, e))?;
        Ok(alive)
    }

    /// Removes every file and shared-memory object of this run: iceoryx2 first cleans up
    /// after the run's dead nodes, then whatever still carries the prefix is deleted. Call it
    /// when every process of the run has exited and been reaped; files of nodes that are
    /// still alive are removed too (and counted in the report).
    pub fn cleanup(&self) -> Result<CleanupReport, BusError> {
        let mut report = CleanupReport::default();
        let mut dead = Vec::new();
        let listed = Node::<ipc::Service>::list(&self.config, |state| {
            match state {
                NodeState::Alive(_) => report.alive_nodes += 1,
                NodeState::Dead(view) => dead.push(view),
                NodeState::Inaccessible(_) | NodeState::Undefined(_) => report.broken_nodes += 1,
            }
            CallbackProgression::Continue
        });
        if let Err(e) = listed {
            // Nothing to list (no node folder yet) or a broken entry: the sweep below still runs.
            tracing::debug!("listing nodes of run {}: {e:?}", self.id);
        }
        for view in dead {
            match view.try_remove_stale_resources() {
                Ok(()) => report.dead_nodes_cleaned += 1,
                Err(e) => tracing::debug!("stale resources of a dead node of run {}: {e:?}", self.id),
            }
        }
        if report.alive_nodes > 0 {
            tracing::warn!("cleaning up run {} while {} of its nodes are still alive", self.id, report.alive_nodes);
        }
        report.removed = sweep(&self.id.prefix(), &self.artefact_dirs(), true)?.len();
        Ok(report)
    }

    /// Every file, socket or folder on disk that belongs to this run (what [`Run::cleanup`]
    /// removes). Empty after a cleanup.
    pub fn artefacts(&self) -> Result<Vec<PathBuf>, BusError> {
        sweep(&self.id.prefix(), &self.artefact_dirs(), false)
    }

    fn artefact_dirs(&self) -> ArtefactDirs {
        let shm = String::from_utf8_lossy(iceoryx2_pal_configuration::SHARED_MEMORY_DIRECTORY).into_owned();
        let root = self.config.global.root_path().as_str().to_string();
        ArtefactDirs { shm: PathBuf::from(shm), root: PathBuf::from(root) }
    }
}

/// What [`Run::cleanup`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct CleanupReport {
    /// Files, sockets and folders deleted by the sweep.
    pub removed: usize,
    /// Dead nodes whose stale resources iceoryx2 removed.
    pub dead_nodes_cleaned: usize,
    /// Nodes of the run that were still alive.
    pub alive_nodes: usize,
    /// Nodes iceoryx2 could not classify (no permission, inconsistent files).
    pub broken_nodes: usize,
}

/// A node of a run. Ports made from it belong to the run.
pub struct RunNode {
    node: Node<ipc::Service>,
    run: Run,
    name: String,
}

impl RunNode {
    pub fn run(&self) -> &Run {
        &self.run
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The iceoryx2 node, for services this crate does not wrap.
    pub fn inner(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// True once SIGINT or SIGTERM was received (only with signal handling on). The first
    /// call installs iceoryx2's handler; call it early where no wait set waits.
    pub fn termination_requested(&self) -> bool {
        let mode = self.run.signal_handling();
        if termination_seen(mode) {
            return true;
        }
        // iceoryx2 resets its flag once a wait has reported it: keep it for the whole process.
        let requested = self.node.wait(Duration::ZERO).is_err() && mode == SignalHandlingMode::HandleTerminationRequests;
        if requested {
            record_termination();
        }
        requested
    }
}

/// Owns a run's files: removes leftovers of dead processes with the same id on creation and
/// everything of the run when dropped (or on [`RunGuard::cleanup`]). Create it before any
/// node of the run, so that it is dropped after them.
pub struct RunGuard {
    run: Run,
    done: bool,
}

impl RunGuard {
    /// Takes charge of `run`. Fails if live nodes already use its prefix (two runs with one id).
    pub fn new(run: Run) -> Result<RunGuard, BusError> {
        let report = run.cleanup_if_unused()?;
        if report.removed > 0 {
            tracing::info!("removed {} stale files of an earlier run {}", report.removed, run.id);
        }
        Ok(RunGuard { run, done: false })
    }

    /// A guard for a fresh run with a generated id.
    pub fn generate() -> Result<RunGuard, BusError> {
        RunGuard::new(Run::new(RunId::generate())?)
    }

    pub fn run(&self) -> &Run {
        &self.run
    }

    /// Cleans up now and says what was removed.
    pub fn cleanup(mut self) -> Result<CleanupReport, BusError> {
        self.done = true;
        self.run.cleanup()
    }
}

impl Drop for RunGuard {
    fn drop(&mut self) {
        if self.done {
            return;
        }
        if let Err(e) = self.run.cleanup() {
            tracing::warn!("cleaning up run {}: {}", self.run.id, crate::error::chain(&e));
        }
    }
}

impl Run {
    fn cleanup_if_unused(&self) -> Result<CleanupReport, BusError> {
        // A missing node folder (nothing ever ran) lists as an error: no nodes then.
        let alive = self.alive_nodes().unwrap_or(0);
        if alive > 0 {
            return Err(BusError::RunInUse { run: self.id.to_string(), alive });
        }
        self.cleanup()
    }
}

struct ArtefactDirs {
    shm: PathBuf,
    root: PathBuf,
}

/// Finds (and with `remove`, deletes) everything named with `prefix` in the shared-memory
/// folder and, up to three levels deep, in iceoryx2's root folder; node folders that only held
/// the run's files are removed too.
fn sweep(prefix: &str, dirs: &ArtefactDirs, remove: bool) -> Result<Vec<PathBuf>, BusError> {
    let mut found = Vec::new();
    sweep_dir(&dirs.shm, prefix, 0, 0, remove, &mut found)?;
    sweep_dir(&dirs.root, prefix, 0, 3, remove, &mut found)?;
    Ok(found)
}

fn sweep_dir(dir: &Path, prefix: &str, depth: usize, max_depth: usize, remove: bool, found: &mut Vec<PathBuf>) -> Result<usize, BusError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(source) => return Err(BusError::Cleanup { path: dir.to_path_buf(), source }),
    };
    let mut hits = 0;
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name();
        // The entry's own type, links not followed.
        let Ok(kind) = entry.file_type() else { continue };
        if name.to_string_lossy().starts_with(prefix) {
            hits += 1;
            found.push(path.clone());
            if remove {
                let res = if kind.is_dir() { std::fs::remove_dir_all(&path) } else { std::fs::remove_file(&path) };
                match res {
                    Ok(()) => {}
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(source) => return Err(BusError::Cleanup { path, source }),
                }
            }
        } else if kind.is_dir() && depth < max_depth {
            let inner = sweep_dir(&path, prefix, depth + 1, max_depth, remove, found)?;
            hits += inner;
            // A node folder (`nodes/<id>/`) that held only this run's files goes too.
            if remove && inner > 0 && depth >= 1 {
                let empty = std::fs::read_dir(&path).map(|mut d| d.next().is_none()).unwrap_or(false);
                if empty && std::fs::remove_dir(&path).is_ok() {
                    found.push(path);
                }
            }
        }
    }
    Ok(hits)
}
