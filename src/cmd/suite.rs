//! `laco bench suite --experiment NAME`: the paper's experiments as sweeps of `laco run`
//! configurations over several seeds.
//!
//! Every configuration is a `laco run` command line (recorded with its results, so each row
//! can be rerun by hand). Runs go in parallel up to `--jobs` (default: the core count); each
//! finished run is saved under `OUT/runs/`, so an interrupted sweep resumes where it
//! stopped. The experiment's output is `OUT/<experiment>.json` (every run and the means with
//! standard deviations over seeds), `OUT/<experiment>.md` (a Markdown table) and, for the
//! figure-like experiments, `OUT/<experiment>.png` (DS against the swept value).
//!
//! A run with a measured latency (`--latency measured`) delays each message by the time its
//! payload really took, so it runs alone: it waits for the runs in flight and no run starts
//! beside it. The other runs' DS and RC do not depend on the load.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::{Mutex, RwLock};
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Context, Result, bail};
use clap::Parser;
use laco_runtime::orchestrator::{RunReport, run_route};
use serde::{Deserialize, Serialize};

use super::run::RunArgs;
use crate::output::Progress;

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

fn cfg(label: &str, x: Option<f64>, args: &[&str]) -> Config {
    Config { label: label.to_string(), x, args: args.iter().map(|s| s.to_string()).collect(), ego_only: false }
}

/// The driving models a sweep's runs take: the one under test (`--model`, `None`: the
/// built-in one) and, for the configurations that ask for it, the ego-only model as
/// written out by [`write_ego_only`].
#[derive(Clone, Copy, Debug, Default)]
struct Models<'a> {
    main: Option<&'a Path>,
    ego_only: Option<&'a Path>,
}

/// Writes the ego-only model compiled into the binary into `OUT/models/ego-only/` (unless
/// it is there already) and returns that folder.
fn write_ego_only(out: &Path) -> Result<PathBuf> {
    let Some((config, weights)) = laco_model::vla::ego_only_files() else {
        bail!("this build has no ego-only model (crates/laco-model/weights/ego-only/ was empty when it was compiled); the experiment's rows of a model that never saw a payload need it")
    };
    let dir = out.join("models").join("ego-only");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    for (name, bytes) in [("config.json", config.as_bytes()), ("model.safetensors", weights)] {
        let path = dir.join(name);
        if std::fs::read(&path).ok().as_deref() != Some(bytes) {
            std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
        }
    }
    Ok(dir)
}

impl Config {
    /// Whether its results depend on the machine's load (a measured latency), so it must
    /// run with nothing beside it.
    fn runs_alone(&self) -> bool {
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

/// What one run of one configuration with one seed gave.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunSummary {
    pub label: String,
    pub x: Option<f64>,
    pub seed: u64,
    /// The whole `laco run` command line.
    pub command: String,
    /// The fingerprint of the model that drove (`none`: the rule-based expert); a kept run
    /// whose model differs from the sweep's is run again.
    #[serde(default)]
    pub model: String,
    pub ds: f64,
    pub rc: f64,
    pub vehicles: Vec<VehicleLine>,
    pub wall_s: f64,
    pub ticks: u64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct VehicleLine {
    pub id: u32,
    pub ds: f64,
    pub rc: f64,
    pub mean_latency_ms: f64,
    pub mean_payload_bytes: f64,
    pub sent: u64,
}

/// Mean and sample standard deviation.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct Stat {
    pub mean: f64,
    pub std: f64,
}

fn stat(v: &[f64]) -> Stat {
    if v.is_empty() {
        return Stat::default();
    }
    let (mean, std) = laco_common::stats::mean_std(v);
    Stat { mean, std }
}

/// One configuration over its seeds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Row {
    pub label: String,
    pub x: Option<f64>,
    pub command: String,
    pub seeds: usize,
    pub ds: Stat,
    pub rc: Stat,
    /// Per vehicle id: DS and RC over seeds.
    pub vehicle_ds: Vec<Stat>,
    pub vehicle_rc: Vec<Stat>,
    /// Communication latency (ms) and payload size (KB), means over vehicles then seeds.
    pub latency_ms: Stat,
    pub payload_kb: Stat,
    /// Payload traffic per tick, all vehicles together, KB.
    pub traffic_kb_per_tick: Stat,
    /// Wall time per simulated tick, ms (the whole lock-step: simulator and agents).
    pub wall_ms_per_tick: Stat,
}

/// An experiment's output.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ExperimentReport {
    pub experiment: Experiment,
    pub suite: String,
    pub seeds: u64,
    /// The driving model's fingerprint (`laco model info`).
    #[serde(default)]
    pub model: String,
    pub rows: Vec<Row>,
    pub runs: Vec<RunSummary>,
}

#[derive(clap::Parser)]
#[command(name = "laco-run", no_binary_name = false)]
struct RunLine {
    #[command(flatten)]
    run: RunArgs,
}

fn command_line(c: &Config, suite: &str, seed: u64, models: Models) -> Vec<String> {
    let mut a = vec!["--suite".to_string(), suite.to_string(), "--seed".to_string(), seed.to_string()];
    a.extend(c.args.iter().cloned());
    if let Some(m) = if c.ego_only { models.ego_only } else { models.main } {
        a.extend(["--model".to_string(), m.display().to_string()]);
    }
    a
}

/// One configuration with one seed, ready to run: its command line and its options.
struct Prepared {
    args: Vec<String>,
    opts: laco_runtime::orchestrator::RunOptions,
    suite: laco_sim::suite::Suite,
}

impl Prepared {
    fn new(c: &Config, suite: &str, seed: u64, models: Models) -> Result<Prepared> {
        if c.ego_only && models.ego_only.is_none() {
            bail!("configuration `{}` drives the ego-only model, and none was given", c.label);
        }
        let args = command_line(c, suite, seed, models);
        let line = RunLine::try_parse_from(std::iter::once("laco-run".to_string()).chain(args.iter().cloned())).map_err(|e| anyhow::anyhow!("configuration `{}`: {e}", c.label))?;
        let (opts, suite) = super::run::options(&line.run).with_context(|| format!("configuration `{}`", c.label))?;
        Ok(Prepared { args, opts, suite })
    }

    /// The fingerprint a run of this configuration records.
    fn model(&self) -> String {
        self.opts.model_fingerprint.clone().unwrap_or_else(|| "none".to_string())
    }
}

/// A finished run kept in `file`, if it is this configuration's and was driven by the same
/// model (runs from before fingerprints were recorded have none, so they are redone).
fn kept_run(file: &Path, c: &Config, model: &str) -> Option<RunSummary> {
    let text = std::fs::read_to_string(file).ok()?;
    serde_json::from_str::<RunSummary>(&text).ok().filter(|r| r.label == c.label && r.x == c.x && r.model == model)
}

/// Runs one configuration with one seed through the multi-process runtime.
fn run_one(c: &Config, p: &Prepared, seed: u64) -> Result<RunSummary> {
    let (opts, suite_def, args) = (&p.opts, &p.suite, &p.args);
    let mut routes = Vec::new();
    for r in &suite_def.routes {
        routes.push(run_route(opts, r).with_context(|| format!("`{}`, seed {seed}, route `{}`", c.label, r.name))?);
    }
    let run_id = routes.first().map(|r| r.run_id.clone()).unwrap_or_default();
    let report = RunReport::new(run_id, opts, routes);
    Ok(RunSummary {
        label: c.label.clone(),
        x: c.x,
        seed,
        command: format!("laco run {}", args.join(" ")),
        model: p.model(),
        ds: report.mean.ds,
        rc: report.mean.rc,
        vehicles: report
            .per_vehicle
            .iter()
            .map(|v| VehicleLine { id: v.score.id, ds: v.score.ds, rc: v.score.rc, mean_latency_ms: v.mean_latency_ms, mean_payload_bytes: v.mean_payload_bytes, sent: v.sent })
            .collect(),
        wall_s: report.routes.iter().map(|r| r.wall_s).sum(),
        ticks: report.routes.iter().map(|r| r.ticks).sum(),
    })
}

/// The file a finished run is kept in.
fn run_file(out: &Path, exp: Experiment, c: &Config, seed: u64) -> PathBuf {
    let model = if c.ego_only { "-ego-only" } else { "" };
    let key: String = format!("{}{model}-{}", exp.name(), c.args.join("_")).chars().map(|ch| if ch.is_ascii_alphanumeric() || ch == '-' || ch == '.' { ch } else { '_' }).collect();
    out.join("runs").join(format!("{key}-seed{seed}.json"))
}

fn rows(configs: &[Config], runs: &[RunSummary], suite: &str, models: Models) -> Vec<Row> {
    configs
        .iter()
        .map(|c| {
            let mine: Vec<&RunSummary> = runs.iter().filter(|r| r.label == c.label && r.x == c.x).collect();
            let n_veh = mine.iter().map(|r| r.vehicles.len()).max().unwrap_or(0);
            let per = |f: &dyn Fn(&VehicleLine) -> f64| -> Vec<Stat> {
                (0..n_veh).map(|i| stat(&mine.iter().filter_map(|r| r.vehicles.get(i)).map(f).collect::<Vec<_>>())).collect()
            };
            let over = |f: &dyn Fn(&RunSummary) -> f64| stat(&mine.iter().map(|r| f(r)).collect::<Vec<_>>());
            let mean_of = |r: &RunSummary, f: &dyn Fn(&VehicleLine) -> f64| {
                let v: Vec<f64> = r.vehicles.iter().filter(|v| v.sent > 0 || f(v) > 0.0).map(f).collect();
                if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 }
            };
            Row {
                label: c.label.clone(),
                x: c.x,
                command: format!("laco run {}", command_line(c, suite, 0, models).join(" ").replace("--seed 0", "--seed K")),
                seeds: mine.len(),
                ds: over(&|r| r.ds),
                rc: over(&|r| r.rc),
                vehicle_ds: per(&|v| v.ds),
                vehicle_rc: per(&|v| v.rc),
                latency_ms: over(&|r| mean_of(r, &|v| v.mean_latency_ms)),
                payload_kb: over(&|r| mean_of(r, &|v| v.mean_payload_bytes) / 1e3),
                traffic_kb_per_tick: over(&|r| r.vehicles.iter().map(|v| v.sent as f64 * v.mean_payload_bytes).sum::<f64>() / 1e3 / r.ticks.max(1) as f64),
                wall_ms_per_tick: over(&|r| r.wall_s * 1e3 / r.ticks.max(1) as f64),
            }
        })
        .collect()
}

fn pm(s: &Stat, digits: usize) -> String {
    format!("{:.*} ± {:.*}", digits, s.mean, digits, s.std)
}

/// The Markdown table of a report.
pub fn markdown(r: &ExperimentReport) -> String {
    use std::fmt::Write;
    let n_veh = r.rows.iter().map(|row| row.vehicle_ds.len()).max().unwrap_or(0).min(2);
    let mut o = format!("### `{}` on the {} suite, {} seed(s) (mean ± std over seeds)\n\n", r.experiment.name(), r.suite, r.seeds);
    let mut head = String::from("| configuration | x | DS | RC |");
    for i in 0..n_veh {
        let _ = write!(head, " V{i} DS | V{i} RC |");
    }
    head.push_str(" latency ms | payload KB | traffic KB/tick | wall ms/tick |");
    let cols = head.matches('|').count() - 1;
    let _ = writeln!(o, "{head}\n|{}", "---|".repeat(cols));
    for row in &r.rows {
        let x = row.x.map_or("".to_string(), |x| format!("{x}"));
        let _ = write!(o, "| {} | {x} | {} | {} |", row.label, pm(&row.ds, 2), pm(&row.rc, 2));
        for i in 0..n_veh {
            let d = row.vehicle_ds.get(i).copied().unwrap_or_default();
            let c = row.vehicle_rc.get(i).copied().unwrap_or_default();
            let _ = write!(o, " {} | {} |", pm(&d, 2), pm(&c, 2));
        }
        let _ = writeln!(o, " {} | {} | {} | {} |", pm(&row.latency_ms, 2), pm(&row.payload_kb, 2), pm(&row.traffic_kb_per_tick, 2), pm(&row.wall_ms_per_tick, 2));
    }
    o
}

/// DS against the swept value, one curve per label; labels `mode / what` (the channel
/// experiment) get one figure per `what`. Returns the files written.
fn plots(r: &ExperimentReport, out: &Path) -> Result<Vec<PathBuf>> {
    let palette = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (140, 86, 75), (227, 119, 194), (127, 127, 127)];
    let group = |l: &str| l.split_once(" / ").map_or(String::new(), |(_, g)| g.to_string());
    let mut groups: Vec<String> = Vec::new();
    for row in r.rows.iter().filter(|row| row.x.is_some()) {
        let g = group(&row.label);
        if !groups.contains(&g) {
            groups.push(g);
        }
    }
    let mut files = Vec::new();
    for g in groups {
        let mut labels: Vec<&str> = Vec::new();
        for row in r.rows.iter().filter(|row| row.x.is_some() && group(&row.label) == g) {
            if !labels.contains(&row.label.as_str()) {
                labels.push(&row.label);
            }
        }
        let series: Vec<laco_lab::plot::Series> = labels
            .iter()
            .enumerate()
            .map(|(k, l)| laco_lab::plot::Series {
                label: l,
                rgb: palette[k % palette.len()],
                points: r.rows.iter().filter(|row| row.label == *l).filter_map(|row| row.x.map(|x| (x, row.ds.mean))).collect(),
                dots: false,
                spread: r.rows.iter().filter(|row| row.label == *l && row.x.is_some()).map(|row| row.ds.std).collect(),
            })
            .collect();
        // Label the x axis at the swept values themselves.
        let mut ticks: Vec<f64> = series.iter().flat_map(|s| s.points.iter().map(|p| p.0)).collect();
        ticks.sort_by(f64::total_cmp);
        ticks.dedup();
        let slug: String = g.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '-' }).collect();
        let name = if slug.is_empty() { format!("{}.png", r.experiment.name()) } else { format!("{}-{}.png", r.experiment.name(), slug.split('-').next().unwrap_or("x")) };
        let path = out.join(name);
        let x_label = if g.is_empty() { r.experiment.name().to_string() } else { g.clone() };
        laco_lab::plot::curve_png(&path, &format!("{}: DS (mean and std over seeds)", r.experiment.name()), &x_label, &series, &ticks).map_err(anyhow::Error::msg)?;
        files.push(path);
    }
    Ok(files)
}

/// Both vehicles' observations of the same tick: every 5th tick of every route of `suite`
/// (at most `per_route` per route), driven by the privileged expert with world seed `seed`.
fn scene_pairs(suite: &str, seed: u64, per_route: usize) -> Result<Vec<(laco_sim::observation::Observation, laco_sim::observation::Observation)>> {
    let map = crate::inputs::load_map(None)?;
    let suite = laco_sim::suite::Suite::load(suite, &map)?;
    let cfg = laco_lab::dataset::CollectConfig { every: 5, ..Default::default() };
    let mut out = Vec::new();
    for r in &suite.routes {
        let scenes = laco_lab::eval::scenes(map.clone(), r, seed, &cfg)?;
        let mine = laco_lab::eval::tick_pairs(&scenes);
        let step = (mine.len() / per_route.max(1)).max(1);
        out.extend(mine.into_iter().step_by(step).take(per_route));
    }
    Ok(out)
}

/// `speed`: `laco bench comm` per seed (scenes of that seed), p50s averaged over seeds.
fn speed(a: &SuiteArgs) -> Result<(serde_json::Value, String)> {
    use std::fmt::Write;
    let vla = std::sync::Arc::new(crate::inputs::load_vla(a.model.as_deref())?);
    let opts = laco_proto::CommOptions::default();
    let mut per_seed = Vec::new();
    for seed in 0..a.seeds {
        let pairs = scene_pairs(&a.suite, seed, 4)?;
        per_seed.push(laco_lab::bench::agent::bench_comm(&vla, &pairs, &laco_sim::sensors::RigSpec::front(), 40, &opts)?);
    }
    let modes: Vec<laco_proto::CommMode> = per_seed[0].modes.iter().map(|m| m.mode).collect();
    let tick = |seed: usize, m: laco_proto::CommMode| per_seed[seed].modes.iter().find(|x| x.mode == m).map_or(0.0, |x| x.tick_ms.p50);
    let mut rows = Vec::new();
    let mut md = format!("### `speed` on the {} suite, {} seed(s): per-tick cost of one vehicle (its decision with the payload fused plus generating its own), p50 ms; speed-up = language (or visual) / mode\n\n| mode | tick ms | comm latency ms | payload KB | speed-up vs language | speed-up vs visual |\n|---|---|---|---|---|---|\n", a.suite, a.seeds);
    for &m in &modes {
        let ns = per_seed.len();
        let t: Vec<f64> = (0..ns).map(|s| tick(s, m)).collect();
        let c: Vec<f64> = (0..ns).map(|s| per_seed[s].modes.iter().find(|x| x.mode == m).map_or(0.0, |x| x.comm_ms.p50)).collect();
        let kb: Vec<f64> = (0..ns).map(|s| per_seed[s].modes.iter().find(|x| x.mode == m).map_or(0.0, |x| x.payload_bytes.p50 / 1e3)).collect();
        let vs_l: Vec<f64> = (0..ns).map(|s| tick(s, laco_proto::CommMode::Language) / tick(s, m).max(1e-9)).collect();
        let vs_v: Vec<f64> = (0..ns).map(|s| tick(s, laco_proto::CommMode::Visual) / tick(s, m).max(1e-9)).collect();
        let (t, c, kb, vs_l, vs_v) = (stat(&t), stat(&c), stat(&kb), stat(&vs_l), stat(&vs_v));
        let _ = writeln!(md, "| {} | {} | {} | {} | {} | {} |", m.name(), pm(&t, 2), pm(&c, 2), pm(&kb, 2), pm(&vs_l, 2), pm(&vs_v, 2));
        rows.push(serde_json::json!({"mode": m, "tick_ms": t, "comm_ms": c, "payload_kb": kb, "speedup_vs_language": vs_l, "speedup_vs_visual": vs_v}));
    }
    let per_seed_ratio: Vec<String> = per_seed.iter().map(|b| format!("{:.2}x ({:.1} words)", b.language_over_laco, b.language_words)).collect();
    let _ = writeln!(
        md,
        "\nCommunication latency, language over LACO (p50), per seed: {}, for {} latent steps per LACO message; it follows the language text's mean length over the latent steps.",
        per_seed_ratio.join(", "),
        per_seed.first().map_or(0, |b| b.latent_steps)
    );
    Ok((serde_json::json!({"experiment": "speed", "suite": a.suite, "seeds": a.seeds, "model": vla.fingerprint()?, "rows": rows, "per_seed": per_seed}), md))
}

/// `attention`: the motivation study per seed, averaged over seeds (± std).
fn attention(a: &SuiteArgs) -> Result<(serde_json::Value, String)> {
    use std::fmt::Write;
    let vla = std::sync::Arc::new(crate::inputs::load_vla(a.model.as_deref())?);
    let opts = laco_proto::CommOptions::default();
    let mut studies = Vec::new();
    for seed in 0..a.seeds {
        let pairs = scene_pairs(&a.suite, seed, 4)?;
        studies.push(laco_lab::analysis::attention_study(&vla, &pairs, &laco_sim::sensors::RigSpec::front(), &opts)?);
    }
    let over = |f: &dyn Fn(&laco_lab::analysis::AttentionStudy) -> f64| stat(&studies.iter().map(f).collect::<Vec<_>>());
    let layers = studies[0].layers;
    let mut md = format!(
        "### `attention` on the {} suite, {} seed(s), {} scenes each: the decision query's attention\n\nObservation 1: the top 10 % of observation tokens take {} % of the attention mass on observation tokens, the top 30 % {} %.\n\n| layer | entropy e^(l), ego only | entropy, full-depth fusion | attention on collaborator, full depth % | attention on collaborator, SSKD (L_comm = {}) % |\n|---|---|---|---|---|\n",
        a.suite,
        a.seeds,
        studies[0].scenes,
        pm(&over(&|s| s.top_share[9].1), 1),
        pm(&over(&|s| s.top_share[29].1), 1),
        studies[0].l_comm
    );
    for l in 0..layers {
        let _ = writeln!(md, "| {l} | {} | {} | {} | {} |", pm(&over(&|s| s.entropy_ego[l]), 3), pm(&over(&|s| s.entropy_full_fusion[l]), 3), pm(&over(&|s| s.foreign_share_full[l]), 2), pm(&over(&|s| s.foreign_share_sskd[l]), 2));
    }
    let curve: Vec<(f64, f64)> = (0..100).map(|k| ((k + 1) as f64, over(&|s| s.top_share[k].1).mean)).collect();
    let series = [laco_lab::plot::Series { label: "attention mass share (%)", rgb: (31, 119, 180), points: curve, dots: false, spread: Vec::new() }];
    laco_lab::plot::curve_png(&a.out.join("attention-sparsity.png"), "attention: top x % of observation tokens", "x %", &series, &[]).map_err(anyhow::Error::msg)?;
    let per_layer = |f: &dyn Fn(&laco_lab::analysis::AttentionStudy, usize) -> f64| (0..layers).map(|l| (l as f64, over(&|s| f(s, l)).mean)).collect::<Vec<_>>();
    let series = [
        laco_lab::plot::Series { label: "ego only", rgb: (31, 119, 180), points: per_layer(&|s, l| s.entropy_ego[l]), dots: false, spread: Vec::new() },
        laco_lab::plot::Series { label: "full-depth fusion", rgb: (214, 39, 40), points: per_layer(&|s, l| s.entropy_full_fusion[l]), dots: false, spread: Vec::new() },
    ];
    let layer_ticks: Vec<f64> = (0..layers).map(|l| l as f64).collect();
    laco_lab::plot::curve_png(&a.out.join("attention-entropy.png"), "attention entropy per layer", "layer", &series, &layer_ticks).map_err(anyhow::Error::msg)?;
    Ok((serde_json::json!({"experiment": "attention", "suite": a.suite, "seeds": a.seeds, "model": vla.fingerprint()?, "studies": studies}), md))
}

pub fn run(a: SuiteArgs) -> Result<ExitCode> {
    if a.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    if a.jobs == Some(0) {
        bail!("--jobs must be at least 1");
    }
    if matches!(a.experiment, Experiment::Speed | Experiment::Attention) {
        std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
        let (json, md) = if a.experiment == Experiment::Speed { speed(&a)? } else { attention(&a)? };
        let name = a.experiment.name();
        let text = serde_json::to_string_pretty(&json)? + "\n";
        std::fs::write(a.out.join(format!("{name}.json")), &text)?;
        std::fs::write(a.out.join(format!("{name}.md")), &md)?;
        return crate::output::emit(if a.json { &text } else { &md });
    }
    let smoke = a.suite == "smoke";
    let configs = configs(a.experiment, smoke);
    std::fs::create_dir_all(a.out.join("runs")).with_context(|| format!("creating {}", a.out.display()))?;
    let ego_only = if configs.iter().any(|c| c.ego_only) { Some(write_ego_only(&a.out)?) } else { None };
    let models = Models { main: a.model.as_deref(), ego_only: ego_only.as_deref() };
    let work: Vec<(usize, u64)> = (0..configs.len()).flat_map(|c| (0..a.seeds).map(move |s| (c, s))).collect();
    let jobs = a.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())).clamp(1, work.len().max(1));
    let progress = Progress::new(work.len() as u64, "runs");
    let done = AtomicUsize::new(0);
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<RunSummary>> = Mutex::new(Vec::new());
    let failure: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    // Runs share it; a run that must run alone holds it exclusively.
    let machine = RwLock::new(());
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| {
                loop {
                    let k = next.fetch_add(1, Ordering::SeqCst);
                    if k >= work.len() || failure.lock().map(|f| f.is_some()).unwrap_or(true) {
                        break;
                    }
                    let (ci, seed) = work[k];
                    let c = &configs[ci];
                    let file = run_file(&a.out, a.experiment, c, seed);
                    let res = Prepared::new(c, &a.suite, seed, models).and_then(|p| match kept_run(&file, c, &p.model()) {
                        Some(r) => {
                            progress.kept();
                            Ok(r)
                        }
                        None => {
                            let r = if c.runs_alone() {
                                let _alone = machine.write();
                                run_one(c, &p, seed)?
                            } else {
                                let _shared = machine.read();
                                run_one(c, &p, seed)?
                            };
                            std::fs::write(&file, serde_json::to_string_pretty(&r)? + "\n").with_context(|| format!("writing {}", file.display()))?;
                            Ok(r)
                        }
                    });
                    match res {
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
                    progress.set(done.fetch_add(1, Ordering::SeqCst) as u64 + 1, work.len() as u64);
                }
            });
        }
    });
    progress.finish();
    if let Some(e) = failure.into_inner().ok().flatten() {
        return Err(e.context("the sweep stopped; finished runs are kept and a rerun resumes"));
    }
    let mut runs = results.into_inner().map_err(|_| anyhow::anyhow!("a run thread panicked"))?;
    runs.sort_by(|x, y| (&x.label, x.x.unwrap_or(f64::NAN).to_bits(), x.seed).cmp(&(&y.label, y.x.unwrap_or(f64::NAN).to_bits(), y.seed)));
    let model = crate::inputs::load_vla(a.model.as_deref())?.fingerprint()?;
    let report = ExperimentReport { experiment: a.experiment, suite: a.suite.clone(), seeds: a.seeds, model, rows: rows(&configs, &runs, &a.suite, models), runs };
    let name = a.experiment.name();
    let json = serde_json::to_string_pretty(&report)? + "\n";
    std::fs::write(a.out.join(format!("{name}.json")), &json)?;
    let md = markdown(&report);
    std::fs::write(a.out.join(format!("{name}.md")), &md)?;
    plots(&report, &a.out)?;
    crate::output::emit(if a.json { &json } else { &md })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_configuration_is_a_valid_laco_run_command() {
        let dir = tempfile::tempdir().unwrap();
        let ego_only = write_ego_only(dir.path()).unwrap();
        let models = Models { main: None, ego_only: Some(&ego_only) };
        for exp in [Experiment::Main, Experiment::Ablation, Experiment::Depth, Experiment::Ratio, Experiment::LatentSteps, Experiment::Channel, Experiment::Scale] {
            for smoke in [true, false] {
                let cs = configs(exp, smoke);
                assert!(!cs.is_empty());
                for c in &cs {
                    Prepared::new(c, if smoke { "smoke" } else { "quick" }, 1, models).unwrap_or_else(|e| panic!("{} {:?}: {e:#}", exp.name(), c.args));
                }
                // Rows are told apart by label and x.
                for (i, a) in cs.iter().enumerate() {
                    assert!(!cs[i + 1..].iter().any(|b| b.label == a.label && b.x == a.x), "{}: `{}` twice", exp.name(), a.label);
                }
            }
        }
        assert_eq!(configs(Experiment::Depth, false).len(), 5);
        // One measured-latency row per mode; nothing else must wait for an idle machine.
        let alone: Vec<String> = configs(Experiment::Channel, false).iter().filter(|c| c.runs_alone()).map(|c| c.label.clone()).collect();
        assert_eq!(alone, ["language", "visual", "naive-kv", "laco"].map(|m| format!("{m} / latency measured")));
        assert!(configs(Experiment::Main, false).iter().all(|c| !c.runs_alone()));
        assert_eq!(configs(Experiment::LatentSteps, false).iter().filter_map(|c| c.x).collect::<Vec<_>>(), vec![0.0, 1.0, 5.0, 10.0, 20.0, 40.0]);
    }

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

    #[test]
    fn stats_are_mean_and_sample_deviation() {
        let s = stat(&[1.0, 2.0, 3.0]);
        assert!((s.mean - 2.0).abs() < 1e-12 && (s.std - 1.0).abs() < 1e-12);
        assert_eq!(stat(&[5.0]).std, 0.0);
    }
}
