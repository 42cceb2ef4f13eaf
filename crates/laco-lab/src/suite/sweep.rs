//! The runs of a sweep: every configuration with every seed through the multi-process
//! runtime ([`laco_runtime::orchestrator::run_route`], route by route), up to `jobs` at a
//! time. Each finished run is written to `OUT/runs/` at once, and a run found there for the
//! same configuration and model is not repeated, so an interrupted sweep resumes.
//!
//! A run with a measured latency (`--latency measured`) delays each message by the time its
//! payload really took, so it runs alone: it waits for the runs in flight and no run starts
//! beside it. The other runs' DS and RC do not depend on the load.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, RwLock};

use laco_runtime::orchestrator::{RunOptions, RunReport, run_route};
use laco_sim::suite::Suite;

use super::report::RunSummary;
use super::{Config, Experiment, ExperimentError, Models, Result};

/// One configuration with one seed, ready to run: its command line and what it parses to.
pub struct Prepared {
    /// The `laco run` arguments ([`super::command_line`]).
    pub args: Vec<String>,
    pub opts: RunOptions,
    pub suite: Suite,
}

impl Prepared {
    /// The fingerprint a run of this configuration records (`none`: the rule-based expert).
    pub fn model(&self) -> String {
        self.opts.model_fingerprint.clone().unwrap_or_else(|| "none".to_string())
    }
}

/// Turns a configuration and a seed into its run (the binary's `laco run` parser).
pub type Prepare<'a> = dyn Fn(&Config, u64) -> Result<Prepared> + Sync + 'a;

/// Told how far a sweep is.
pub trait SweepProgress: Sync {
    /// A run was found finished in `OUT/runs/`.
    fn kept(&self);
    /// `done` of `total` runs are finished (run or kept).
    fn done(&self, done: u64, total: u64);
}

/// What a sweep runs.
pub struct Sweep<'a> {
    pub experiment: Experiment,
    pub configs: &'a [Config],
    pub seeds: u64,
    /// The sweep's output folder (finished runs go to `OUT/runs/`).
    pub out: &'a Path,
    /// Runs at a time (at least 1).
    pub jobs: usize,
    pub models: Models<'a>,
}

/// A finished run kept in `file`, if it is this configuration's and was driven by the same
/// model (runs from before fingerprints were recorded have none, so they are redone).
pub fn kept_run(file: &Path, c: &Config, model: &str) -> Option<RunSummary> {
    let text = std::fs::read_to_string(file).ok()?;
    serde_json::from_str::<RunSummary>(&text).ok().filter(|r| r.label == c.label && r.x == c.x && r.model == model)
}

/// Runs one configuration with one seed through the multi-process runtime.
fn run_one(c: &Config, p: &Prepared, seed: u64) -> Result<RunSummary> {
    let mut routes = Vec::new();
    for r in &p.suite.routes {
        routes.push(run_route(&p.opts, r).map_err(|source| ExperimentError::Run { label: c.label.clone(), seed, route: r.name.clone(), source: Box::new(source) })?);
    }
    let run_id = routes.first().map(|r| r.run_id.clone()).unwrap_or_default();
    let report = RunReport::new(run_id, &p.opts, routes);
    Ok(RunSummary::of(c, seed, &p.args, p.model(), &report))
}

/// The file a finished run is kept in.
pub fn run_file(out: &Path, exp: Experiment, c: &Config, seed: u64) -> PathBuf {
    let model = if c.ego_only { "-ego-only" } else { "" };
    let key: String = format!("{}{model}-{}", exp.name(), c.args.join("_")).chars().map(|ch| if ch.is_ascii_alphanumeric() || ch == '-' || ch == '.' { ch } else { '_' }).collect();
    out.join("runs").join(format!("{key}-seed{seed}.json"))
}

/// Runs (or finds kept) every configuration with every seed; the summaries sorted by label,
/// swept value and seed. The first failure stops the sweep (runs in flight finish and are
/// kept).
pub fn sweep(s: &Sweep, prepare: &Prepare, progress: &dyn SweepProgress) -> Result<Vec<RunSummary>> {
    let runs_dir = s.out.join("runs");
    std::fs::create_dir_all(&runs_dir).map_err(|e| ExperimentError::io(&runs_dir, e))?;
    let work: Vec<(usize, u64)> = (0..s.configs.len()).flat_map(|c| (0..s.seeds).map(move |seed| (c, seed))).collect();
    let jobs = s.jobs.clamp(1, work.len().max(1));
    let done = AtomicUsize::new(0);
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<RunSummary>> = Mutex::new(Vec::new());
    let failure: Mutex<Option<ExperimentError>> = Mutex::new(None);
    // Runs share it; a run that must run alone holds it exclusively.
    let machine = RwLock::new(());
    let one = |c: &Config, seed: u64| -> Result<RunSummary> {
        if c.ego_only && s.models.ego_only.is_none() {
            return Err(ExperimentError::Config { label: c.label.clone(), message: "it drives the ego-only model, and none was given".into() });
        }
        let p = prepare(c, seed)?;
        let file = run_file(s.out, s.experiment, c, seed);
        if let Some(r) = kept_run(&file, c, &p.model()) {
            progress.kept();
            return Ok(r);
        }
        let r = if c.runs_alone() {
            let _alone = machine.write();
            run_one(c, &p, seed)?
        } else {
            let _shared = machine.read();
            run_one(c, &p, seed)?
        };
        std::fs::write(&file, serde_json::to_string_pretty(&r)? + "\n").map_err(|e| ExperimentError::io(&file, e))?;
        Ok(r)
    };
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| {
                loop {
                    let k = next.fetch_add(1, Ordering::SeqCst);
                    if k >= work.len() || failure.lock().map(|f| f.is_some()).unwrap_or(true) {
                        break;
                    }
                    let (ci, seed) = work[k];
                    match one(&s.configs[ci], seed) {
                        Ok(r) => {
                            if let Ok(mut v) = results.lock() {
                                v.push(r);
                            }
                        }
                        Err(e) => {
                            if let Ok(mut f) = failure.lock() {
                                f.get_or_insert(e);
                            }
                        }
                    }
                    progress.done(done.fetch_add(1, Ordering::SeqCst) as u64 + 1, work.len() as u64);
                }
            });
        }
    });
    if let Some(e) = failure.into_inner().ok().flatten() {
        return Err(e);
    }
    let mut runs = results.into_inner().map_err(|_| ExperimentError::Panicked)?;
    runs.sort_by(|x, y| (&x.label, x.x.unwrap_or(f64::NAN).to_bits(), x.seed).cmp(&(&y.label, y.x.unwrap_or(f64::NAN).to_bits(), y.seed)));
    Ok(runs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::suite::cfg;

    #[test]
    fn a_kept_run_counts_only_for_its_configuration_and_model() {
        let dir = tempfile::tempdir().unwrap();
        let c = cfg("laco", Some(10.0), &["--comm", "laco"]);
        let file = dir.path().join("run.json");
        let run = RunSummary { label: c.label.clone(), x: c.x, seed: 0, command: String::new(), model: "00c0ffee12345678".into(), ds: 50.0, rc: 80.0, vehicles: vec![], wall_s: 1.0, ticks: 10 };
        std::fs::write(&file, serde_json::to_string(&run).unwrap()).unwrap();
        assert_eq!(kept_run(&file, &c, "00c0ffee12345678").map(|r| r.ds), Some(50.0));
        assert!(kept_run(&file, &c, "00c0ffee87654321").is_none(), "another model");
        assert!(kept_run(&file, &cfg("laco", Some(30.0), &[]), "00c0ffee12345678").is_none(), "another point");
        // A run file from before fingerprints were recorded.
        let mut old: serde_json::Value = serde_json::to_value(&run).unwrap();
        old.as_object_mut().unwrap().remove("model");
        std::fs::write(&file, old.to_string()).unwrap();
        assert!(kept_run(&file, &c, "00c0ffee12345678").is_none());
        std::fs::write(&file, "{ truncated").unwrap();
        assert!(kept_run(&file, &c, "00c0ffee12345678").is_none());
    }
}
