//! Channel profiles (`config/channels/*.toml`) and fault files (`config/faults/*.toml`),
//! loaded with errors that name the file, line and field, and merged with command-line
//! overrides before any process starts.

use std::path::Path;

use serde::{Deserialize, Serialize};

use laco_sim::config::{ConfigDoc, ConfigError};

use crate::orchestrator::channel::{ChannelConfig, Corruption, Latency, Loss, Outage};
use crate::orchestrator::{HostKind, Hosts};

/// Channel profiles built into the binary.
pub const BUILTIN_CHANNELS: [(&str, &str); 2] = [
    ("default", include_str!("../../../../config/channels/default.toml")),
    ("urban", include_str!("../../../../config/channels/urban.toml")),
];

/// What a process fault does to an agent.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProcessFaultKind {
    /// SIGKILL: the process dies at once.
    Kill,
    /// SIGSTOP: the process hangs (and is detected by the communication timeout).
    Hang,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessFault {
    pub kind: ProcessFaultKind,
    /// The vehicle whose agent it hits (a fault names a vehicle or a host).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicle: Option<u32>,
    /// The host whose bridge it hits, in a run split across hosts (`laco run --hosts`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub host: Option<u32>,
    /// Simulation time at which it happens.
    pub at_s: f64,
}

/// A fault file: process faults, channel outages and corruption.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Faults {
    #[serde(default, rename = "process")]
    pub processes: Vec<ProcessFault>,
    #[serde(default, rename = "outage")]
    pub outages: Vec<Outage>,
    #[serde(default)]
    pub corruption: Option<Corruption>,
}

/// Command-line overrides of the channel profile.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ChannelOverrides {
    pub range_m: Option<f64>,
    pub latency: Option<Latency>,
    pub drop: Option<f64>,
    pub bandwidth_mbps: Option<f64>,
}

fn located(doc: &ConfigDoc, (field, message): (String, String)) -> ConfigError {
    doc.error(field, message)
}

/// A built-in profile by name, or a profile file.
pub fn load_channel(name_or_path: &str) -> Result<ChannelConfig, ConfigError> {
    let doc = match BUILTIN_CHANNELS.iter().find(|(n, _)| *n == name_or_path) {
        Some((n, text)) => ConfigDoc::from_text(format!("config/channels/{n}.toml"), *text),
        None => ConfigDoc::read(Path::new(name_or_path))?,
    };
    let cfg: ChannelConfig = doc.parse()?;
    cfg.validate().map_err(|e| located(&doc, e))?;
    Ok(cfg)
}

/// A fault file; `vehicles` and `hosts` bound the vehicle and host ids it may name.
pub fn load_faults(path: &Path, vehicles: usize, hosts: usize) -> Result<Faults, ConfigError> {
    let doc = ConfigDoc::read(path)?;
    let f: Faults = doc.parse()?;
    for (k, p) in f.processes.iter().enumerate() {
        match (p.vehicle, p.host) {
            (Some(v), None) if v as usize >= vehicles => {
                return Err(doc.error(format!("process[{k}].vehicle"), format!("the run has {vehicles} vehicles (0 to {})", vehicles.saturating_sub(1))));
            }
            (None, Some(h)) if hosts < 2 => {
                return Err(doc.error(format!("process[{k}].host"), format!("names the bridge of host {h}, but the run is not split across hosts (--hosts)")));
            }
            (None, Some(h)) if h as usize >= hosts => {
                return Err(doc.error(format!("process[{k}].host"), format!("the run has {hosts} hosts (0 to {})", hosts - 1)));
            }
            (Some(_), Some(_)) | (None, None) => {
                return Err(doc.error(format!("process[{k}]"), "names the vehicle whose agent it hits or the host whose bridge it hits: one of `vehicle` and `host`"));
            }
            _ => {}
        }
        if !(p.at_s.is_finite() && p.at_s >= 0.0) {
            return Err(doc.error(format!("process[{k}].at_s"), "must be a non-negative time in seconds"));
        }
    }
    // Outages and corruption are validated as part of a channel.
    let probe = ChannelConfig { outages: f.outages.clone(), corruption: f.corruption.unwrap_or_default(), ..ChannelConfig::default() };
    probe.validate().map_err(|e| located(&doc, e))?;
    for (k, o) in f.outages.iter().enumerate() {
        for v in o.vehicle.into_iter().chain(o.link.into_iter().flatten()) {
            if v as usize >= vehicles {
                return Err(doc.error(format!("outage[{k}]"), format!("names vehicle {v}, but the run has {vehicles}")));
            }
        }
    }
    Ok(f)
}

/// A hosts file (`laco run --hosts FILE`, see `config/hosts/`): where host 0's bridge
/// listens, and every host's kind, host 0 (this machine) first.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct HostsFile {
    hub: String,
    hosts: Vec<HostKind>,
}

/// A hosts file, checked: host 0 is this machine (`local`), the hub a TCP endpoint.
pub fn load_hosts(path: &Path) -> Result<Hosts, ConfigError> {
    let doc = ConfigDoc::read(path)?;
    let f: HostsFile = doc.parse()?;
    if f.hosts.first() != Some(&HostKind::Local) {
        return Err(doc.error("hosts", "host 0 is this machine, where `laco run` runs the orchestrator and the simulator: it must be \"local\""));
    }
    if !laco_bus::net::is_tcp_endpoint(&f.hub) {
        return Err(doc.error("hub", format!("{:?} is not a Zenoh TCP endpoint (tcp/HOST:PORT, e.g. tcp/0.0.0.0:7447)", f.hub)));
    }
    Ok(Hosts { hosts: f.hosts, hub: Some(f.hub) })
}

/// The channel of a run: the profile, then the fault file's outages and corruption, then the overrides.
pub fn assemble(cfg: ChannelConfig, faults: &Faults, o: &ChannelOverrides) -> Result<ChannelConfig, crate::orchestrator::channel::ChannelSpecError> {
    assembled(cfg, faults, o).map_err(crate::orchestrator::channel::ChannelSpecError)
}

fn assembled(mut cfg: ChannelConfig, faults: &Faults, o: &ChannelOverrides) -> Result<ChannelConfig, String> {
    cfg.outages.extend(faults.outages.iter().cloned());
    if let Some(c) = faults.corruption {
        cfg.corruption = c;
    }
    if let Some(r) = o.range_m {
        cfg.range_m = r;
    }
    if let Some(l) = o.latency {
        cfg.latency = l;
    }
    if let Some(p) = o.drop {
        cfg.loss = Loss::Independent { p };
    }
    if let Some(b) = o.bandwidth_mbps {
        cfg.bandwidth_mbps = Some(b);
    }
    cfg.validate().map_err(|(field, message)| {
        let flag = match field.as_str() {
            "range_m" => "--range-m",
            "loss.p" => "--drop",
            "bandwidth_mbps" => "--bandwidth-mbps",
            f if f.starts_with("latency") => "--latency",
            f => return format!("{f}: {message}"),
        };
        format!("{flag}: {message}")
    })?;
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn built_in_profiles_load() {
        for (name, _) in BUILTIN_CHANNELS {
            load_channel(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
        assert_eq!(load_channel("default").unwrap().range_m, 200.0);
    }

    fn write(name: &str, text: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("laco-orch-profile-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn a_bad_profile_names_file_line_and_field() {
        let p = write("bad_channel.toml", "range_m = 200.0\n\n[loss]\nmodel = \"independent\"\np = 1.5\n");
        let e = load_channel(p.to_str().unwrap()).unwrap_err().to_string();
        assert!(e.contains("bad_channel.toml:5:") && e.contains("loss.p"), "{e}");
        let p = write("bad_channel2.toml", "range_m = \"far\"\n");
        let e = load_channel(p.to_str().unwrap()).unwrap_err().to_string();
        assert!(e.contains(":1:") && e.contains("range_m"), "{e}");
    }

    #[test]
    fn a_bad_fault_file_names_file_line_and_field() {
        let p = write("bad_faults.toml", "[[process]]\nkind = \"kill\"\nvehicle = 7\nat_s = 1.0\n");
        let e = load_faults(&p, 2, 1).unwrap_err().to_string();
        assert!(e.contains("bad_faults.toml:3:") && e.contains("process[0].vehicle"), "{e}");
        let p = write("bad_faults2.toml", "[[process]]\nkind = \"explode\"\nvehicle = 0\nat_s = 1.0\n");
        let e = load_faults(&p, 2, 1).unwrap_err().to_string();
        assert!(e.contains("process[0].kind"), "{e}");
        let p = write("bad_faults3.toml", "[[process]]\nkind = \"kill\"\nhost = 1\nat_s = 1.0\n");
        let e = load_faults(&p, 2, 1).unwrap_err().to_string();
        assert!(e.contains("process[0].host") && e.contains("not split across hosts"), "{e}");
        let e = load_faults(&p, 2, 2).map(|f| f.processes[0].host);
        assert_eq!(e, Ok(Some(1)), "a bridge of a split run");
        let p = write("bad_faults4.toml", "[[process]]\nkind = \"kill\"\nat_s = 1.0\n");
        let e = load_faults(&p, 2, 2).unwrap_err().to_string();
        assert!(e.contains("process[0]") && e.contains("one of `vehicle` and `host`"), "{e}");
    }

    #[test]
    fn a_hosts_file_names_what_is_wrong() {
        let p = write("hosts.toml", "hub = \"tcp/0.0.0.0:7447\"\nhosts = [\"local\", \"remote\"]\n");
        let h = load_hosts(&p).unwrap();
        assert_eq!((h.count(), h.kind(1), h.hub.as_deref()), (2, HostKind::Remote, Some("tcp/0.0.0.0:7447")));
        let p = write("bad_hosts.toml", "hub = \"0.0.0.0:7447\"\nhosts = [\"local\", \"remote\"]\n");
        let e = load_hosts(&p).unwrap_err().to_string();
        assert!(e.contains("bad_hosts.toml:1:") && e.contains("hub") && e.contains("tcp/HOST:PORT"), "{e}");
        let p = write("bad_hosts2.toml", "hub = \"tcp/0.0.0.0:7447\"\nhosts = [\"remote\", \"local\"]\n");
        let e = load_hosts(&p).unwrap_err().to_string();
        assert!(e.contains("bad_hosts2.toml:2:") && e.contains("must be \"local\""), "{e}");
        let p = write("bad_hosts3.toml", "hub = \"tcp/0.0.0.0:7447\"\nhosts = [\"local\", \"cloud\"]\n");
        let e = load_hosts(&p).unwrap_err().to_string();
        assert!(e.contains("bad_hosts3.toml") && e.contains("hosts"), "{e}");
    }

    #[test]
    fn overrides_win_and_are_checked() {
        let base = load_channel("urban").unwrap();
        let o = ChannelOverrides { range_m: Some(50.0), drop: Some(0.0), ..ChannelOverrides::default() };
        let c = assemble(base.clone(), &Faults::default(), &o).unwrap();
        assert_eq!(c.range_m, 50.0);
        assert_eq!(c.loss, Loss::Independent { p: 0.0 });
        let o = ChannelOverrides { drop: Some(2.0), ..ChannelOverrides::default() };
        assert!(assemble(base, &Faults::default(), &o).unwrap_err().0.starts_with("--drop"));
    }
}
