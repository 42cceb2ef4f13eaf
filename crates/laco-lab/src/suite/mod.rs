//! The paper's experiments as sweeps of `laco run` configurations over several seeds
//! (`laco bench suite --experiment NAME`).
//!
//! - here: the experiments ([`Experiment`]) and their configurations ([`configs`]), each a
//!   `laco run` command line;
//! - [`sweep`]: the runs of every configuration and seed through the multi-process runtime,
//!   in parallel, each finished run kept under `OUT/runs/` so an interrupted sweep resumes;
//! - [`report`]: the means and standard deviations over seeds, the Markdown table and the
//!   figures (DS against the swept value);
//! - [`studies`]: the two experiments measured in process rather than by runs (`speed`,
//!   `attention`).
//!
//! Turning a command line into run options is the binary's part (its `laco run` parser),
//! handed to [`sweep::sweep`] as a function.

pub mod report;
pub mod studies;
pub mod sweep;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Why an experiment stopped.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    /// A configuration that is not a valid `laco run` command line.
    #[error("configuration `{label}`: {message}")]
    Config { label: String, message: String },
    /// A run's route failed.
    #[error("`{label}`, seed {seed}, route `{route}`: {source}")]
    Run { label: String, seed: u64, route: String, source: Box<laco_runtime::error::RunError> },
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("this build has no ego-only model (crates/laco-model/weights/ego-only/ was empty when it was compiled); the experiment's rows of a model that never saw a payload need it")]
    NoEgoOnly,
    #[error(transparent)]
    Plot(#[from] crate::plot::PlotError),
    #[error(transparent)]
    Model(#[from] laco_model::ModelError),
    #[error(transparent)]
    Episode(#[from] laco_sim::episode::EpisodeError),
    #[error(transparent)]
    Suite(#[from] laco_sim::suite::SuiteError),
    #[error("JSON: {0}")]
    Json(#[from] serde_json::Error),
    #[error("a run thread panicked")]
    Panicked,
    /// An experiment's file that does not hold what it should.
    #[error("{0}")]
    Input(String),
}

impl ExperimentError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> ExperimentError {
        ExperimentError::Io { path: path.to_path_buf(), source }
    }
}

pub type Result<T> = std::result::Result<T, ExperimentError>;

/// The experiments (the paper's tables and figures, and what it does not show).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Experiment {
    /// Table 1: every paradigm (and late fusion as a non-VLA reference).
    Main,
    /// Table 2: ILD / CHSA / SSKD switched off and on.
    Ablation,
    /// Table 3: SSKD depth 5 / 10 / 30 / 50 / 100 %.
    Depth,
    /// Table 4: CHSA retention 10 / 20 / 30 / 50 / 100 %.
    Ratio,
    /// Fig. 6: latent steps m = 0, 1, 5, 10, 20, 40.
    LatentSteps,
    /// DS of each mode against drop rate, latency and bandwidth.
    Channel,
    /// 2, 4 and 8 vehicles (2 and 4 on the smoke suite).
    Scale,
    /// Fig. 5: each mode's per-tick cost and its speed-up relative to language and visual.
    Speed,
    /// The motivation study: attention sparsity, layer-wise entropy, identity confusion.
    Attention,
}

impl Experiment {
    pub fn name(self) -> &'static str {
        match self {
            Experiment::Main => "main",
            Experiment::Ablation => "ablation",
            Experiment::Depth => "depth",
            Experiment::Ratio => "ratio",
            Experiment::LatentSteps => "latent-steps",
            Experiment::Channel => "channel",
            Experiment::Scale => "scale",
            Experiment::Speed => "speed",
            Experiment::Attention => "attention",
        }
    }
}

/// One configuration: a row of the table, or a point of a curve.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Config {
    /// The row's name (for curves: the series).
    pub label: String,
    /// The swept value, for curves.
    pub x: Option<f64>,
    /// `laco run` arguments (suite and seed are added per run).
    pub args: Vec<String>,
    /// Whether it drives the ego-only model ([`laco_model::vla::ego_only_files`]), one that
    /// never saw a collaborator's payload in training, instead of the model under test.
    #[serde(default)]
    pub ego_only: bool,
}

pub(crate) fn cfg(label: &str, x: Option<f64>, args: &[&str]) -> Config {
    Config { label: label.to_string(), x, args: args.iter().map(|s| s.to_string()).collect(), ego_only: false }
}

/// The driving models a sweep's runs take: the one under test (`--model`, `None`: the
/// built-in one) and, for the configurations that ask for it, the ego-only model as
/// written out by [`write_ego_only`].
#[derive(Clone, Copy, Debug, Default)]
pub struct Models<'a> {
    pub main: Option<&'a Path>,
    pub ego_only: Option<&'a Path>,
}

/// Writes the ego-only model compiled into the binary into `OUT/models/ego-only/` (unless
/// it is there already) and returns that folder.
pub fn write_ego_only(out: &Path) -> Result<PathBuf> {
    let Some((config, weights)) = laco_model::vla::ego_only_files() else {
        return Err(ExperimentError::NoEgoOnly);
    };
    let dir = out.join("models").join("ego-only");
    std::fs::create_dir_all(&dir).map_err(|e| ExperimentError::io(&dir, e))?;
    for (name, bytes) in [("config.json", config.as_bytes()), ("model.safetensors", weights)] {
        let path = dir.join(name);
        if std::fs::read(&path).ok().as_deref() != Some(bytes) {
            std::fs::write(&path, bytes).map_err(|e| ExperimentError::io(&path, e))?;
        }
    }
    Ok(dir)
}

impl Config {
    /// Whether its results depend on the machine's load (a measured latency), so it must
    /// run with nothing beside it.
    pub fn runs_alone(&self) -> bool {
        self.args.windows(2).any(|w| w[0] == "--latency" && w[1] == "measured")
    }
}

/// The configurations of `exp`; `smoke` keeps the sweeps' end points only.
pub fn configs(exp: Experiment, smoke: bool) -> Vec<Config> {
    let modes = ["noncollab", "language", "visual", "naive-kv", "laco"];
    match exp {
        Experiment::Main => {
            let mut v: Vec<Config> = modes.iter().map(|m| cfg(m, None, &["--comm", m])).collect();
            // The upper bound of what collaboration can give the model: the collaborators'
            // detections in its own object tokens.
            v.push(cfg("late fusion (model)", None, &["--comm", "perception", "--driver", "model"]));
            v.push(cfg("late fusion (sensor expert)", None, &["--comm", "perception"]));
            // The paper's training-free claim: LACO with a model trained ego-centrically only.
            for m in ["noncollab", "laco"] {
                v.push(Config { ego_only: true, ..cfg(&format!("{m} (ego-only model)"), None, &["--comm", m]) });
            }
            v
        }
        Experiment::Ablation => vec![
            cfg("none (ILD x, CHSA x, SSKD x)", None, &["--comm", "laco", "--no-ild", "--no-chsa", "--no-sskd"]),
            cfg("SSKD only (ILD x, CHSA x)", None, &["--comm", "laco", "--no-ild", "--no-chsa"]),
            cfg("ILD + CHSA (SSKD x)", None, &["--comm", "laco", "--no-sskd"]),
            cfg("ILD + SSKD (CHSA x, full)", None, &["--comm", "laco", "--no-chsa"]),
            cfg("LACO (ILD + CHSA + SSKD)", None, &["--comm", "laco"]),
        ],
        Experiment::Depth => {
            let d: &[(&str, f64)] = if smoke { &[("5%", 5.0), ("100%", 100.0)] } else { &[("5%", 5.0), ("10%", 10.0), ("30%", 30.0), ("50%", 50.0), ("100%", 100.0)] };
            d.iter().map(|(s, x)| cfg("laco", Some(*x), &["--comm", "laco", "--sskd-depth", s])).collect()
        }
        Experiment::Ratio => {
            let r: &[(&str, f64)] = if smoke { &[("0.1", 10.0), ("1.0", 100.0)] } else { &[("0.1", 10.0), ("0.2", 20.0), ("0.3", 30.0), ("0.5", 50.0), ("1.0", 100.0)] };
            r.iter().map(|(s, x)| cfg("laco", Some(*x), &["--comm", "laco", "--chsa-ratio", s])).collect()
        }
        Experiment::LatentSteps => {
            let m: &[&str] = if smoke { &["0", "10"] } else { &["0", "1", "5", "10", "20", "40"] };
            m.iter().map(|s| cfg("laco", s.parse().ok(), &["--comm", "laco", "--latent-steps", s])).collect()
        }
        Experiment::Channel => {
            let drops: &[&str] = if smoke { &["0.9"] } else { &["0", "0.3", "0.6", "0.9"] };
            let lats: &[&str] = if smoke { &["1000"] } else { &["100", "300", "1000"] };
            let bws: &[&str] = if smoke { &["1"] } else { &["1", "10", "100"] };
            let mut v = Vec::new();
            for m in &modes[1..] {
                for d in drops {
                    v.push(cfg(&format!("{m} / drop"), d.parse().ok(), &["--comm", m, "--drop", d]));
                }
                for l in lats {
                    v.push(cfg(&format!("{m} / latency ms"), l.parse().ok(), &["--comm", m, "--latency", &format!("fixed:{l}")]));
                }
                if !smoke {
                    v.push(cfg(&format!("{m} / latency measured"), None, &["--comm", m, "--latency", "measured"]));
                }
                for b in bws {
                    v.push(cfg(&format!("{m} / bandwidth Mbit/s"), b.parse().ok(), &["--comm", m, "--bandwidth-mbps", b]));
                }
            }
            v
        }
        Experiment::Scale => {
            // 16 do not fit on the suites' start roads (the planner says so).
            let ns: &[&str] = if smoke { &["2", "4"] } else { &["2", "4", "8"] };
            let mut v = Vec::new();
            for m in ["noncollab", "laco"] {
                for n in ns {
                    v.push(cfg(m, n.parse().ok(), &["--comm", m, "--vehicles", n]));
                }
            }
            v
        }
        // Measured in process, not by runs.
        Experiment::Speed | Experiment::Attention => Vec::new(),
    }
}

/// The `laco run` arguments of `c` with `seed` (its suite and seed, then its own, then its
/// model's folder where it is not the built-in one).
pub fn command_line(c: &Config, suite: &str, seed: u64, models: Models) -> Vec<String> {
    let mut a = vec!["--suite".to_string(), suite.to_string(), "--seed".to_string(), seed.to_string()];
    a.extend(c.args.iter().cloned());
    if let Some(m) = if c.ego_only { models.ego_only } else { models.main } {
        a.extend(["--model".to_string(), m.display().to_string()]);
    }
    a
}

