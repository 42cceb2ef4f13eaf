//! `laco bench suite --experiment NAME`: the paper's experiments as sweeps of `laco run`
//! configurations over several seeds ([`laco_lab::suite`] has the experiments, the runner
//! and the report; here: the command line, and each configuration parsed by `laco run`'s own
//! parser).
//!
//! Every configuration is a `laco run` command line (recorded with its results, so each row
//! can be rerun by hand). Runs go in parallel up to `--jobs` (default: the core count); each
//! finished run is saved under `OUT/runs/`, so an interrupted sweep resumes where it
//! stopped. The experiment's output is `OUT/<experiment>.json` (every run and the means with
//! standard deviations over seeds), `OUT/<experiment>.md` (a Markdown table) and, for the
//! figure-like experiments, `OUT/<experiment>.png` (DS against the swept value).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::Parser;
use laco_lab::suite::sweep::{Prepared, Sweep, SweepProgress};
use laco_lab::suite::{self, Config, Experiment, ExperimentError, Models, report};

use super::run::RunArgs;
use crate::output::Progress;

#[derive(clap::Args, Debug)]
pub struct SuiteArgs {
    #[arg(long, value_enum)]
    pub experiment: Experiment,
    /// Route suite: smoke (one route; the sweeps' end points only), quick or full.
    #[arg(long, default_value = "quick")]
    pub suite: String,
    /// Seeds per configuration (0, 1, …).
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Output folder (finished runs in it are not repeated).
    #[arg(long, value_name = "DIR", default_value = "bench-suite")]
    pub out: PathBuf,
    /// Runs in parallel (default: the core count).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Print the experiment's JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// The driving model's folder (default: the model built into the binary).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Only redraw the experiment's figures from OUT/<experiment>.json (nothing is run).
    #[arg(long)]
    pub replot: bool,
}

#[derive(clap::Parser)]
#[command(name = "laco-run", no_binary_name = false)]
struct RunLine {
    #[command(flatten)]
    run: RunArgs,
}

/// A configuration with a seed as `laco run` parses it.
fn prepare(c: &Config, suite_name: &str, seed: u64, models: Models) -> std::result::Result<Prepared, ExperimentError> {
    let invalid = |message: String| ExperimentError::Config { label: c.label.clone(), message };
    let args = suite::command_line(c, suite_name, seed, models);
    let line = RunLine::try_parse_from(std::iter::once("laco-run".to_string()).chain(args.iter().cloned())).map_err(|e| invalid(e.to_string()))?;
    let (opts, suite) = super::run::options(&line.run).map_err(|e| invalid(format!("{e:#}")))?;
    Ok(Prepared { args, opts, suite })
}

impl SweepProgress for Progress {
    fn kept(&self) {
        Progress::kept(self);
    }

    fn done(&self, done: u64, total: u64) {
        self.set(done, total);
    }
}

/// `speed` and `attention`: measured in process; their JSON and Markdown written to `OUT`.
fn study(a: &SuiteArgs) -> Result<ExitCode> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let vla = std::sync::Arc::new(crate::inputs::load_vla(a.model.as_deref())?);
    let map = crate::inputs::load_map(None)?;
    let s = suite::studies::Study { suite: &a.suite, seeds: a.seeds, out: &a.out };
    let (json, md) = if a.experiment == Experiment::Speed { suite::studies::speed(&vla, &map, &s)? } else { suite::studies::attention(&vla, &map, &s)? };
    let name = a.experiment.name();
    let text = serde_json::to_string_pretty(&json)? + "\n";
    for (ext, body) in [("json", &text), ("md", &md)] {
        let path = a.out.join(format!("{name}.{ext}"));
        std::fs::write(&path, body).with_context(|| format!("writing {}", path.display()))?;
    }
    crate::output::emit(if a.json { &text } else { &md })
}

/// `--replot`: the figures again from the experiment's JSON, as a sweep or study wrote it.
fn replot(a: &SuiteArgs) -> Result<ExitCode> {
    let path = a.out.join(format!("{}.json", a.experiment.name()));
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let files = match a.experiment {
        Experiment::Speed => bail!("the speed experiment has no figure"),
        Experiment::Attention => {
            #[derive(serde::Deserialize)]
            struct Studies {
                studies: Vec<laco_lab::analysis::AttentionStudy>,
            }
            let s: Studies = serde_json::from_str(&text).with_context(|| format!("{}: not an attention study", path.display()))?;
            suite::studies::attention_figures(&s.studies, &a.out)?;
            vec!["attention-sparsity.png".to_string(), "attention-entropy.png".to_string()]
        }
        _ => {
            let r: report::ExperimentReport = serde_json::from_str(&text).with_context(|| format!("{}: not an experiment report", path.display()))?;
            report::plots(&r, &a.out)?.iter().map(|p| p.display().to_string()).collect()
        }
    };
    crate::output::emit(&(files.join("\n") + "\n"))
}

pub fn run(a: SuiteArgs) -> Result<ExitCode> {
    if a.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    if a.jobs == Some(0) {
        bail!("--jobs must be at least 1");
    }
    if a.replot {
        return replot(&a);
    }
    if matches!(a.experiment, Experiment::Speed | Experiment::Attention) {
        return study(&a);
    }
    let configs = suite::configs(a.experiment, a.suite == "smoke");
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let ego_only = if configs.iter().any(|c| c.ego_only) { Some(suite::write_ego_only(&a.out)?) } else { None };
    let models = Models { main: a.model.as_deref(), ego_only: ego_only.as_deref() };
    let total = configs.len() as u64 * a.seeds;
    let jobs = a.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let progress = Progress::new(total, "runs");
    let sweep = Sweep { experiment: a.experiment, configs: &configs, seeds: a.seeds, out: &a.out, jobs, models };
    let runs = suite::sweep::sweep(&sweep, &|c, seed| prepare(c, &a.suite, seed, models), &progress);
    progress.finish();
    let runs = runs.context("the sweep stopped; finished runs are kept and a rerun resumes")?;
    let model = crate::inputs::load_vla(a.model.as_deref())?.fingerprint()?;
    let rows = report::rows(&configs, &runs, &a.suite, models);
    let r = report::ExperimentReport { experiment: a.experiment, suite: a.suite.clone(), seeds: a.seeds, model, rows, runs };
    let (json, md) = report::write(&r, &a.out)?;
    crate::output::emit(if a.json { &json } else { &md })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_configuration_is_a_valid_laco_run_command() {
        let dir = tempfile::tempdir().unwrap();
        let ego_only = suite::write_ego_only(dir.path()).unwrap();
        let models = Models { main: None, ego_only: Some(&ego_only) };
        for exp in [Experiment::Main, Experiment::Ablation, Experiment::Depth, Experiment::Ratio, Experiment::LatentSteps, Experiment::Channel, Experiment::Scale] {
            for smoke in [true, false] {
                let cs = suite::configs(exp, smoke);
                assert!(!cs.is_empty());
                for c in &cs {
                    prepare(c, if smoke { "smoke" } else { "quick" }, 1, models).unwrap_or_else(|e| panic!("{} {:?}: {e}", exp.name(), c.args));
                }
                // Rows are told apart by label and x.
                for (i, a) in cs.iter().enumerate() {
                    assert!(!cs[i + 1..].iter().any(|b| b.label == a.label && b.x == a.x), "{}: `{}` twice", exp.name(), a.label);
                }
            }
        }
        assert_eq!(suite::configs(Experiment::Depth, false).len(), 5);
        // One measured-latency row per mode; nothing else must wait for an idle machine.
        let alone: Vec<String> = suite::configs(Experiment::Channel, false).iter().filter(|c| c.runs_alone()).map(|c| c.label.clone()).collect();
        assert_eq!(alone, ["language", "visual", "naive-kv", "laco"].map(|m| format!("{m} / latency measured")));
        assert!(suite::configs(Experiment::Main, false).iter().all(|c| !c.runs_alone()));
        assert_eq!(suite::configs(Experiment::LatentSteps, false).iter().filter_map(|c| c.x).collect::<Vec<_>>(), vec![0.0, 1.0, 5.0, 10.0, 20.0, 40.0]);
    }
}
