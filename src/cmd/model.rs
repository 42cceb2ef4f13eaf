//! `laco model`: inspect a driving model or any Llama-family checkpoint.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result, bail};

/// Subcommands of `laco model`.
#[derive(clap::Subcommand, Debug)]
pub enum ModelCommand {
    /// Print the logits at every position of a token sequence (from an empty cache).
    Logits(LogitsArgs),
    /// Drive a route with the expert and print, every few seconds, the template's and the
    /// driving model's description of what each vehicle's sensor shows.
    Describe(DescribeArgs),
    /// Print a driving model's configuration and size.
    Info(InfoArgs),
    /// Draw the loss curves of a training run from its checkpoint (`OUT/checkpoint` of
    /// `laco train`), as `laco train` draws `OUT/loss.png`.
    LossPlot(LossPlotArgs),
}

/// Arguments of `laco model loss-plot`.
#[derive(clap::Args, Debug)]
pub struct LossPlotArgs {
    /// A checkpoint folder of `laco train` (it holds `trainer.json`).
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    /// The PNG to write.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
}

/// Arguments of `laco model describe`.
#[derive(clap::Args, Debug)]
pub struct DescribeArgs {
    /// The driving model's folder (default: the built-in model).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Route suite (full, quick, smoke or a file).
    #[arg(long, default_value = "quick")]
    pub suite: String,
    /// Routes (comma-separated; default: all of the suite).
    #[arg(long, value_delimiter = ',', value_name = "NAMES")]
    pub route: Vec<String>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Seconds between described moments.
    #[arg(long, default_value_t = 5.0)]
    pub every_s: f64,
    /// Print {"scenes": [...], "recall": [...]} as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `laco model info`.
#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    /// The driving model's folder (default: the built-in model).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Also print, per field of the state token, the norm of its input weights (its column
    /// of the state projection's first layer): how strongly the model reads it. Fields a
    /// fine-tune appended start at 0 (`laco train --init DIR --features`).
    #[arg(long)]
    pub inputs: bool,
}

/// Arguments of `laco model logits`.
#[derive(clap::Args, Debug)]
pub struct LogitsArgs {
    /// A Hugging Face style folder: config.json + model.safetensors (Llama or Qwen2).
    #[arg(long, value_name = "DIR")]
    pub model: PathBuf,

    /// Token ids, comma separated (e.g. 1,5,9).
    #[arg(long, value_name = "IDS", value_parser = parse_tokens)]
    pub tokens: TokenList,

    /// Print {"logits": [[...], ...]} (one row per position) instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Token ids parsed from the command line.
#[derive(Clone, Debug)]
pub struct TokenList(pub Vec<u32>);

fn parse_tokens(text: &str) -> Result<TokenList, String> {
    let ids = text
        .split(',')
        .enumerate()
        .map(|(i, part)| {
            let part = part.trim();
            part.parse::<u32>().map_err(|_| format!("token {} ({part:?}) is not a non-negative integer", i + 1))
        })
        .collect::<Result<Vec<u32>, String>>()?;
    Ok(TokenList(ids))
}

pub fn run(cmd: ModelCommand) -> Result<ExitCode> {
    match cmd {
        ModelCommand::Logits(args) => logits(args),
        ModelCommand::Describe(args) => describe(args),
        ModelCommand::Info(args) => info(args),
        ModelCommand::LossPlot(args) => loss_plot(args),
    }
}

fn loss_plot(args: LossPlotArgs) -> Result<ExitCode> {
    let run = laco_model::vla::TrainingHistory::read(&args.checkpoint).with_context(|| format!("--checkpoint {}", args.checkpoint.display()))?;
    if run.history.is_empty() {
        bail!("--checkpoint {}: the run has no training steps to draw", args.checkpoint.display());
    }
    crate::cmd::train::loss_plot(&args.out, &run.history, &run.validation).with_context(|| format!("--out {}", args.out.display()))?;
    eprintln!("{}: {} steps, {} validations", args.out.display(), run.history.len(), run.validation.len());
    Ok(ExitCode::SUCCESS)
}

fn logits(args: LogitsArgs) -> Result<ExitCode> {
    if args.tokens.0.is_empty() {
        bail!("--tokens: give at least one token id");
    }
    let value = laco_model::logits_json(&args.model, &args.tokens.0)
        .with_context(|| format!("model {}", args.model.display()))?;
    let mut out = std::io::stdout().lock();
    if args.json {
        serde_json::to_writer(&mut out, &value)?;
        writeln!(out)?;
    } else {
        let rows = value["logits"].as_array().map(Vec::as_slice).unwrap_or_default();
        for (pos, (row, tok)) in rows.iter().zip(&args.tokens.0).enumerate() {
            let vals: Vec<String> = row
                .as_array()
                .map(Vec::as_slice)
                .unwrap_or_default()
                .iter()
                .map(|v| v.as_f64().map_or_else(|| "nan".to_string(), |x| format!("{x:.6}")))
                .collect();
            writeln!(out, "position {pos} (token {tok}): {}", vals.join(" "))?;
        }
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(serde::Serialize)]
struct DescribedScene {
    route: String,
    vehicle: usize,
    time_s: f64,
    template: String,
    generated: String,
}

fn describe(args: DescribeArgs) -> Result<ExitCode> {
    use laco_lab::dataset::CollectConfig;
    use laco_lab::eval;
    if !(args.every_s >= 0.1 && args.every_s.is_finite()) {
        bail!("--every-s must be at least 0.1, got {}", args.every_s);
    }
    let vla = crate::inputs::load_vla(args.model.as_deref())?;
    let map = crate::inputs::load_map(None)?;
    let mut suite = laco_sim::suite::Suite::load(&args.suite, &map)?;
    for name in &args.route {
        if !suite.routes.iter().any(|r| &r.name == name) {
            bail!("--route: suite `{}` has no route `{name}`", suite.name);
        }
    }
    if !args.route.is_empty() {
        suite.routes.retain(|r| args.route.contains(&r.name));
    }
    // The templates mention the objects of the model's own object tokens.
    let layout = laco_agent::features::Layout::of(&vla);
    let cfg = CollectConfig { every: (args.every_s / 0.1).round().max(1.0) as u64, layout, ..CollectConfig::default() };
    let mut acc = vec![eval::ClassRecall::default(); laco_agent::text::CLASS_WORDS.len()];
    let mut out = Vec::new();
    let mut stdout = std::io::stdout().lock();
    for r in &suite.routes {
        for scene in eval::scenes(map.clone(), r, args.seed, &cfg)? {
            let generated = eval::generate(&vla, &scene, &cfg.rig)?;
            eval::count(&mut acc, &scene, layout, &generated);
            if !args.json {
                writeln!(stdout, "{} V{} t={:.1}s\n  template:  {}\n  generated: {}", r.name, scene.vehicle, scene.obs.time_s, scene.template, generated)?;
            }
            out.push(DescribedScene { route: r.name.clone(), vehicle: scene.vehicle, time_s: scene.obs.time_s, template: scene.template, generated });
        }
    }
    if args.json {
        serde_json::to_writer_pretty(&mut stdout, &serde_json::json!({"scenes": out, "recall": acc}))?;
        writeln!(stdout)?;
    } else {
        for c in &acc {
            writeln!(stdout, "{:<11} named {:>4} of {:>4} mentioned: recall {:.1} %", c.class, c.named, c.mentioned, 100.0 * c.recall())?;
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn info(args: InfoArgs) -> Result<ExitCode> {
    let vla = crate::inputs::load_vla(args.model.as_deref())?;
    let c = vla.lm.config();
    let v = vla.config();
    let mut out = std::io::stdout().lock();
    writeln!(out, "architecture  {:?}, {} layers, hidden {}, {} heads ({} KV heads, head dim {}), MLP {}", c.architecture, c.num_hidden_layers, c.hidden_size, c.num_attention_heads, c.num_key_value_heads, c.head_dim, c.intermediate_size)?;
    writeln!(out, "vocabulary    {} tokens ({} words), untied LM head: {}", c.vocab_size, v.vocab.len(), !c.tie_word_embeddings)?;
    writeln!(out, "features      {} (observation {} floats, state {}, route {})", v.features, v.obs_dim, v.state_dim, v.route_dim)?;
    writeln!(out, "parameters    {}", vla.parameter_count())?;
    writeln!(out, "fingerprint   {} (recorded in run results and experiment runs)", vla.fingerprint()?)?;
    if args.inputs {
        let layout = laco_agent::features::Layout::of(&vla);
        let names = layout.state_fields();
        let norms = input_norms(&vla, "vla.state_proj.fc1.weight")?;
        if norms.len() != names.len() {
            bail!("the model's state projection reads {} floats, its layout {} names {}", norms.len(), layout.name, names.len());
        }
        writeln!(out, "state token: input weight norm per field (position: mean of its {} floats)", names.iter().filter(|n| **n == "position").count())?;
        let mut k = 0;
        while k < names.len() {
            let run = names[k..].iter().take_while(|n| **n == names[k]).count();
            let mean = norms[k..k + run].iter().sum::<f32>() / run as f32;
            writeln!(out, "  {:<30} {mean:.3}", names[k])?;
            k += run;
        }
        let norms = input_norms(&vla, "vla.obs_proj.fc1.weight")?;
        let groups = layout.obs_field_groups();
        if groups.last().map(|g| g.1.end) != Some(norms.len()) {
            bail!("the model's observation projection reads {} floats, its layout {} {}", norms.len(), layout.name, layout.obs_dim());
        }
        writeln!(out, "observation token: mean input weight norm per group")?;
        for (name, range) in groups {
            let n = range.len();
            let mean = norms[range].iter().sum::<f32>() / n as f32;
            writeln!(out, "  {name:<45} {mean:.3} ({n} float{})", if n == 1 { "" } else { "s" })?;
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The L2 norm of each input column of the weight `name` (out × in).
fn input_norms(vla: &laco_model::vla::Vla, name: &str) -> Result<Vec<f32>> {
    let (_, w) = vla.named_parameters().into_iter().find(|(n, _)| n == name).with_context(|| format!("the model has no {name}"))?;
    let norms = w.sqr().and_then(|t| t.sum(0)).and_then(|t| t.sqrt()).and_then(|t| t.to_vec1::<f32>()).with_context(|| format!("norms of {name}'s columns"))?;
    Ok(norms)
}
