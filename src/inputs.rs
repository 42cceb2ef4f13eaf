//! What the subcommands load from outside the process: the driving model, the map, a
//! route suite, each checked and named in its error.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Result, bail};
use laco_sim::map::Map;
use laco_sim::suite::Suite;

/// The driving model in `dir`, checked against this build's features.
pub fn load_vla(dir: Option<&std::path::Path>) -> Result<laco_model::vla::Vla> {
    // Named as the user gave it: `--model DIR`.
    laco_agent::drive::load_model(dir).map_err(|e| match dir {
        Some(d) => anyhow::anyhow!("--model {}: {}", d.display(), e.source),
        None => e.into(),
    })
}

/// A route suite by name (`full`, `quick`, `smoke`), file, or `generated:N:SEED`: `N`
/// routes drawn by the training routes' generator from `SEED` (hidden hazards, junctions
/// and traffic layouts as in training, but other routes for any seed but the training
/// run's own): for decisions made outside the built-in suites.
pub fn load_suite(spec: &str, map: &Map) -> Result<Suite> {
    let Some(rest) = spec.strip_prefix("generated:") else { return Ok(Suite::load(spec, map)?) };
    let parsed = rest.split_once(':').and_then(|(n, seed)| Some((n.parse::<usize>().ok()?, seed.parse::<u64>().ok()?)));
    let Some((n, seed)) = parsed.filter(|&(n, _)| (1..=1000).contains(&n)) else {
        bail!("suite `{spec}`: expected generated:N:SEED with N in 1..=1000 routes and an integer seed")
    };
    let routes = laco_lab::dataset::random_routes(map, n, seed);
    if routes.len() < n {
        bail!("suite `{spec}`: the generator found only {} routes that fit the map", routes.len());
    }
    Ok(Suite { name: spec.to_string(), description: format!("{n} generated routes (seed {seed})"), routes })
}

pub fn load_map(path: Option<&PathBuf>) -> Result<Arc<Map>> {
    let map = match path {
        Some(p) => Map::load(&laco_sim::config::ConfigDoc::read(p)?)?,
        None => Map::default_map()?,
    };
    Ok(Arc::new(map))
}
