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
    }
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
