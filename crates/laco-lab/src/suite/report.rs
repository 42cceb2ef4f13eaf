//! What a sweep's runs add up to: per configuration the mean and standard deviation over
//! seeds ([`Row`]), the experiment's JSON ([`ExperimentReport`]), its Markdown table
//! ([`markdown`]) and its figures ([`plots`]).

use std::path::{Path, PathBuf};

use laco_runtime::orchestrator::RunReport;
use serde::{Deserialize, Serialize};

use super::{Config, Experiment, ExperimentError, Models, Result, command_line};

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

impl RunSummary {
    /// The summary of a finished run of `c` with `seed`, whose command line was `args` and
    /// whose model had the fingerprint `model`.
    pub fn of(c: &Config, seed: u64, args: &[String], model: String, report: &RunReport) -> RunSummary {
        RunSummary {
            label: c.label.clone(),
            x: c.x,
            seed,
            command: format!("laco run {}", args.join(" ")),
            model,
            ds: report.mean.ds,
            rc: report.mean.rc,
            vehicles: report
                .per_vehicle
                .iter()
                .map(|v| VehicleLine { id: v.score.id, ds: v.score.ds, rc: v.score.rc, mean_latency_ms: v.mean_latency_ms, mean_payload_bytes: v.mean_payload_bytes, sent: v.sent })
                .collect(),
            wall_s: report.routes.iter().map(|r| r.wall_s).sum(),
            ticks: report.routes.iter().map(|r| r.ticks).sum(),
        }
    }
}

/// Mean and sample standard deviation.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct Stat {
    pub mean: f64,
    pub std: f64,
}

/// Mean and sample standard deviation of `v` (zeros for none).
pub fn stat(v: &[f64]) -> Stat {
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

/// Each configuration's runs summed up over seeds.
pub fn rows(configs: &[Config], runs: &[RunSummary], suite: &str, models: Models) -> Vec<Row> {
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

pub(crate) fn pm(s: &Stat, digits: usize) -> String {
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
pub fn plots(r: &ExperimentReport, out: &Path) -> Result<Vec<PathBuf>> {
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
        let series: Vec<crate::plot::Series> = labels
            .iter()
            .enumerate()
            .map(|(k, l)| crate::plot::Series {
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
        let x_label = match (r.experiment, g.as_str()) {
            (Experiment::Depth, _) => "SSKD depth L_comm (% of the layers)".to_string(),
            (Experiment::Ratio, _) => "CHSA retention ratio (% of the prefix)".to_string(),
            (Experiment::LatentSteps, _) => "ILD latent steps m".to_string(),
            (Experiment::Scale, _) => "connected vehicles".to_string(),
            (_, "drop") => "drop probability".to_string(),
            (_, "") => r.experiment.name().to_string(),
            _ => g.clone(),
        };
        crate::plot::curve_png(&path, &format!("{}: DS, mean and std over seeds", r.experiment.name()), &x_label, "driving score (DS)", &series, &ticks)?;
        files.push(path);
    }
    Ok(files)
}

/// Writes `OUT/<experiment>.json`, `.md` and its figures; returns the JSON and the Markdown.
pub fn write(r: &ExperimentReport, out: &Path) -> Result<(String, String)> {
    let name = r.experiment.name();
    let json = serde_json::to_string_pretty(r)? + "\n";
    let path = out.join(format!("{name}.json"));
    std::fs::write(&path, &json).map_err(|e| ExperimentError::io(&path, e))?;
    let md = markdown(r);
    let path = out.join(format!("{name}.md"));
    std::fs::write(&path, &md).map_err(|e| ExperimentError::io(&path, e))?;
    plots(r, out)?;
    Ok((json, md))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_are_mean_and_sample_deviation() {
        let s = stat(&[1.0, 2.0, 3.0]);
        assert!((s.mean - 2.0).abs() < 1e-12 && (s.std - 1.0).abs() < 1e-12);
        assert_eq!(stat(&[5.0]).std, 0.0);
    }
}
