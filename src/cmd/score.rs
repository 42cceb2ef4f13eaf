//! `laco score`: score episode summary files with a scoring protocol preset.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use laco_sim::scoring::{
    EpisodeSummary, MeanScore, RouteScore, ScoringPreset, ScoringProtocol, mean_scores,
    parse_summaries,
};
use serde::Serialize;

/// Arguments of `laco score`.
#[derive(clap::Args, Debug)]
pub struct ScoreArgs {
    /// Episode summary files: JSON, one summary object or an array of them each.
    #[arg(required = true, value_name = "FILE")]
    pub files: Vec<PathBuf>,

    /// Print {"protocol", "episodes": [{rc, is, ds, success}...], "mean": {rc, is, ds}} as JSON.
    #[arg(long)]
    pub json: bool,

    /// Scoring protocol: paper, leaderboard-1.0 or leaderboard-2.0.
    #[arg(long, value_name = "NAME", default_value = "paper")]
    pub preset: ScoringPreset,
}

/// One scored episode with where it came from (file, 0-based index in the file).
struct Scored {
    file: String,
    index: usize,
    score: RouteScore,
}

#[derive(Serialize)]
struct JsonReport<'a> {
    protocol: &'a str,
    episodes: Vec<RouteScore>,
    mean: MeanScore,
}

/// Reads, scores and prints every file; any read or parse error aborts with the
/// file and field named (main prints it and exits 1).
pub fn run(args: ScoreArgs) -> Result<ExitCode> {
    let protocol = ScoringProtocol::preset(args.preset);
    let mut scored = Vec::new();
    for path in &args.files {
        let name = path.display().to_string();
        let summaries = read_file(path, &name)?;
        scored.extend(summaries.iter().enumerate().map(|(index, s)| Scored {
            file: name.clone(),
            index,
            score: protocol.score(s),
        }));
    }
    let scores: Vec<RouteScore> = scored.iter().map(|s| s.score).collect();
    let mean = mean_scores(&scores);

    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    if args.json {
        let report = JsonReport {
            protocol: &protocol.name,
            episodes: scores,
            mean,
        };
        serde_json::to_writer_pretty(&mut out, &report).context("writing the JSON report")?;
        writeln!(out).context("writing to stdout")?;
    } else {
        write_table(&mut out, &protocol, &scored, &mean).context("writing to stdout")?;
    }
    out.flush().context("writing to stdout")?;
    Ok(ExitCode::SUCCESS)
}

fn read_file(path: &std::path::Path, name: &str) -> Result<Vec<EpisodeSummary>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("{name}: cannot read file"))?;
    // The scoring error already starts with the file name.
    let summaries = parse_summaries(&text, name)?;
    if summaries.is_empty() {
        bail!("{name}: holds no episode summaries (empty array)");
    }
    Ok(summaries)
}

fn write_table(
    out: &mut impl Write,
    protocol: &ScoringProtocol,
    rows: &[Scored],
    mean: &MeanScore,
) -> std::io::Result<()> {
    let width = rows
        .iter()
        .map(|r| r.file.chars().count())
        .max()
        .unwrap_or(0)
        .max("file".len());
    let successes = rows.iter().filter(|r| r.score.success).count();
    writeln!(out, "protocol: {}", protocol.name)?;
    writeln!(
        out,
        "{:<width$}  {:>7}  {:>8}  {:>6}  {:>8}  success",
        "file", "episode", "rc", "is", "ds"
    )?;
    for r in rows {
        let s = &r.score;
        writeln!(
            out,
            "{:<width$}  {:>7}  {:>8.3}  {:>6.4}  {:>8.3}  {}",
            r.file,
            r.index,
            s.rc,
            s.is,
            s.ds,
            if s.success { "yes" } else { "no" }
        )?;
    }
    writeln!(
        out,
        "{:<width$}  {:>7}  {:>8.3}  {:>6.4}  {:>8.3}  {successes}/{}",
        "mean",
        "",
        mean.rc,
        mean.is,
        mean.ds,
        rows.len()
    )
}
