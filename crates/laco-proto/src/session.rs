//! A session: everything each process of a multi-process run needs to rebuild the
//! same episode (written once by the orchestrator, read by the simulator and the agents),
//! as typed values: the communication mode and its options travel as what they are.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use laco_sim::episode::EpisodeConfig;
use laco_sim::map::Map;
use laco_sim::route::Route;
use laco_sim::suite::{RouteEntry, Suite};

use crate::ProtoError;
use crate::mode::CommMode;
use crate::options::CommOptions;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Session {
    pub run_id: String,
    /// Map file; `None` is the built-in town.
    pub map: Option<PathBuf>,
    pub route: RouteEntry,
    pub episode: EpisodeConfig,
    pub comm: CommMode,
    /// The mode's options (LACO's knobs and ablation switches; `None`, written as null:
    /// the defaults, as for the modes without options).
    #[serde(default)]
    pub comm_options: Option<CommOptions>,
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
    /// Where this route's recording goes (`laco run --record`; see `laco_proto::record`).
    #[serde(default)]
    pub record: Option<PathBuf>,
    /// Every junction's signal offset, s, as the episode's world runs it (scenarios may
    /// retime signals): with it an agent drives by the simulator's signals without building
    /// a world ([`Session::driving_map`]). The orchestrator fills it
    /// ([`Session::episode_signal_offsets`]).
    #[serde(default)]
    pub signal_offsets_s: Vec<f64>,
    /// The host of each vehicle's agent when the run is split across hosts (`laco run
    /// --hosts`; empty: one host, and left out of the file). Host 0 is the orchestrator's.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub placement: Vec<u32>,
    /// Where host 0's bridge listens for the other hosts' bridges (a Zenoh endpoint,
    /// `tcp/HOST:PORT`), when the run is split.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hub: Option<String>,
}

impl Session {
    pub fn save(&self, path: &Path) -> Result<(), ProtoError> {
        let file = |message: String| ProtoError::File { path: path.to_path_buf(), message };
        let text = serde_json::to_string_pretty(self).map_err(|e| file(format!("session: {e}")))?;
        std::fs::write(path, text).map_err(|e| file(format!("cannot write: {e}")))
    }

    /// Reads a session and checks the mode's options.
    pub fn load(path: &Path) -> Result<Session, ProtoError> {
        let text = std::fs::read_to_string(path).map_err(|e| ProtoError::File { path: path.to_path_buf(), message: format!("cannot read: {e}") })?;
        Session::parse(&text, path)
    }

    /// A session from its JSON `text` (read from `origin`, which errors name), its mode's
    /// options checked.
    pub fn parse(text: &str, origin: &Path) -> Result<Session, ProtoError> {
        let file = |message: String| ProtoError::File { path: origin.to_path_buf(), message };
        let session: Session = serde_json::from_str(text).map_err(|e| file(e.to_string()))?;
        session.options().map_err(|e| file(e.to_string()))?;
        Ok(session)
    }

    /// The mode's options, checked (`None` in the session: the defaults).
    pub fn options(&self) -> Result<CommOptions, ProtoError> {
        let o = self.comm_options.clone().unwrap_or_default();
        o.check()?;
        Ok(o)
    }

    pub fn load_map(&self) -> Result<Arc<Map>, ProtoError> {
        let map = match &self.map {
            Some(p) => {
                let doc = laco_sim::config::ConfigDoc::read(p).map_err(|e| ProtoError::File { path: p.clone(), message: e.to_string() })?;
                Map::load(&doc).map_err(|e| ProtoError::File { path: p.clone(), message: e.to_string() })?
            }
            None => Map::default_map().map_err(|e| ProtoError::Invalid(format!("the built-in map: {e}")))?,
        };
        Ok(Arc::new(map))
    }

    /// The map as the episode's world uses it (its signals retimed as the session says):
    /// what a driver in another process must drive by to agree with the simulator.
    pub fn driving_map(&self) -> Result<Arc<Map>, ProtoError> {
        let mut map = self.load_map()?;
        if self.signal_offsets_s.len() != map.junctions.len() {
            return Err(ProtoError::Invalid(format!(
                "the session gives {} signal offsets for a map of {} junctions",
                self.signal_offsets_s.len(),
                map.junctions.len()
            )));
        }
        for (j, &offset) in Arc::make_mut(&mut map).junctions.iter_mut().zip(&self.signal_offsets_s) {
            j.signal_offset_s = offset;
        }
        Ok(map)
    }

    /// Every junction's signal offset in the episode's world, its scenarios placed (they may
    /// retime signals): what [`Session::signal_offsets_s`] carries to the agents.
    pub fn episode_signal_offsets(&self) -> Result<Vec<f64>, ProtoError> {
        let world = laco_sim::episode::build_world(self.load_map()?, &self.route, &self.episode)
            .map_err(|e| ProtoError::Invalid(format!("route `{}`: {e}", self.route.name)))?;
        Ok(world.map.junctions.iter().map(|j| j.signal_offset_s).collect())
    }

    /// The planned routes of every vehicle (the agents need their own).
    pub fn routes(&self, map: &Map) -> Result<Vec<Route>, ProtoError> {
        Suite::plan_vehicles(map, &self.route, self.episode.vehicles).map_err(|e| ProtoError::Invalid(format!("route `{}`: {e}", self.route.name)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn session(comm: CommMode, comm_options: Option<CommOptions>) -> Session {
        let map = Map::default_map().unwrap();
        let suite = Suite::load("smoke", &map).unwrap();
        Session {
            run_id: "laco_test".into(),
            map: None,
            route: suite.routes[0].clone(),
            episode: EpisodeConfig::default(),
            comm,
            comm_options,
            comm_timeout_s: 60.0,
            max_payload_bytes: 1 << 20,
            max_held_payloads: 8,
            results: "sim_results.json".into(),
            model: None,
            record: None,
            signal_offsets_s: Vec::new(),
            placement: Vec::new(),
            hub: None,
        }
    }

    #[test]
    fn a_session_round_trips_with_its_mode_and_options_typed() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("session.json");
        let opts = CommOptions { latent_steps: 3, sskd_depth: crate::Depth::Layers(2), ..CommOptions::default() };
        session(CommMode::Laco, Some(opts.clone())).save(&path).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("\"comm\": \"laco\""), "{text}");
        let back = Session::load(&path).unwrap();
        assert_eq!((back.comm, back.options().unwrap()), (CommMode::Laco, opts));
        // No options: the defaults.
        session(CommMode::Language, None).save(&path).unwrap();
        assert_eq!(Session::load(&path).unwrap().options().unwrap(), CommOptions::default());
    }

    #[test]
    fn the_driving_map_is_the_episode_worlds_map_without_building_a_world() {
        // A route whose scenario retimes a signal (green on arrival at an occluded junction).
        let map = Map::default_map().unwrap();
        let suite = Suite::load("full", &map).unwrap();
        let mut s = session(CommMode::Laco, None);
        let retimed = suite.routes.iter().find_map(|r| {
            s.route = r.clone();
            let offsets = s.episode_signal_offsets().ok()?;
            (offsets.iter().zip(&map.junctions).any(|(o, j)| *o != j.signal_offset_s)).then_some(offsets)
        });
        let offsets = retimed.expect("a route of the full suite retimes a signal");
        s.signal_offsets_s = offsets.clone();
        let world = laco_sim::episode::build_world(s.load_map().unwrap(), &s.route, &s.episode).unwrap();
        // (Map has no PartialEq; its Debug form prints every field, floats exactly.)
        assert_eq!(format!("{:?}", s.driving_map().unwrap()), format!("{:?}", world.map), "the agent's map is the simulator's");
        // A session without the offsets (or with the wrong count) is refused.
        s.signal_offsets_s.pop();
        assert!(s.driving_map().unwrap_err().to_string().contains("signal offsets"));
    }

    #[test]
    fn a_session_with_bad_options_or_an_unknown_mode_is_refused_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("session.json");
        session(CommMode::Laco, Some(CommOptions { chsa_ratio: 2.0, ..CommOptions::default() })).save(&path).unwrap();
        let e = Session::load(&path).unwrap_err().to_string();
        assert!(e.contains("session.json") && e.contains("--chsa-ratio"), "{e}");
        let text = std::fs::read_to_string(&path).unwrap().replace("\"laco\"", "\"telepathy\"");
        std::fs::write(&path, text).unwrap();
        let e = Session::load(&path).unwrap_err().to_string();
        assert!(e.contains("session.json") && e.contains("telepathy"), "{e}");
    }
}
