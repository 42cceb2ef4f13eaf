//! A session: everything each process of a multi-process run needs to rebuild the
//! same episode (written once by the orchestrator, read by the simulator and the agents).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::episode::EpisodeConfig;
use crate::map::Map;
use crate::route::Route;
use crate::suite::{RouteEntry, Suite};

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Session {
    pub run_id: String,
    /// Map file; `None` is the built-in town.
    pub map: Option<PathBuf>,
    pub route: RouteEntry,
    pub episode: EpisodeConfig,
    /// Communication mode name (the agents interpret it).
    pub comm: String,
    /// The mode's options (LACO's knobs and ablation switches; the agents interpret them;
    /// null: the defaults).
    #[serde(default)]
    pub comm_options: serde_json::Value,
    /// A vehicle whose agent sends no control for this long (wall clock) ends with a
    /// communication timeout.
    pub comm_timeout_s: f64,
    /// Largest V2V payload, bytes (sizes the shared-memory services).
    pub max_payload_bytes: usize,
    /// V2V payloads a receiver may hold waiting for their delivery (from the channel's expiry).
    pub max_held_payloads: usize,
    /// Where the simulator writes its results.
    pub results: PathBuf,
    /// The driving model's folder when the agents drive with the model (`None`: the
    /// built-in model).
    #[serde(default)]
    pub model: Option<PathBuf>,
    /// Where this route's recording goes (`laco run --record`; see `laco_sim::record`).
    #[serde(default)]
    pub record: Option<PathBuf>,
}

impl Session {
    pub fn save(&self, path: &Path) -> Result<(), String> {
        let text = serde_json::to_string_pretty(self).map_err(|e| format!("session: {e}"))?;
        std::fs::write(path, text).map_err(|e| format!("{}: cannot write: {e}", path.display()))
    }

    pub fn load(path: &Path) -> Result<Session, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
    }

    pub fn load_map(&self) -> Result<Arc<Map>, String> {
        let map = match &self.map {
            Some(p) => Map::load(&crate::config::ConfigDoc::read(p).map_err(|e| e.to_string())?).map_err(|e| e.to_string())?,
            None => Map::default_map().map_err(|e| e.to_string())?,
        };
        Ok(Arc::new(map))
    }

    /// The map as the episode's world uses it (scenarios may retime signals): what a driver
    /// in another process must drive by to agree with the simulator.
    pub fn driving_map(&self) -> Result<Arc<Map>, String> {
        let world = crate::episode::build_world(self.load_map()?, &self.route, &self.episode).map_err(|e| e.to_string())?;
        Ok(world.map.clone())
    }

    /// The planned routes of every vehicle (the agents need their own).
    pub fn routes(&self, map: &Map) -> Result<Vec<Route>, String> {
        Suite::plan_vehicles(map, &self.route, self.episode.vehicles)
    }
}
