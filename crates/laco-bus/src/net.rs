//! The bus between hosts: Zenoh 1.x sessions over TCP, in peer mode, that listen and
//! connect only where they are told.
//!
//! Multicast scouting is off, so a session finds no peer it was not given; gossip stays on
//! and only tells directly connected sessions of each other's listening locators. A
//! [`listening_session`] on loopback takes a free port of `127.0.0.1`: nothing leaves the
//! machine. Who uses it: the bridge of a run split across hosts (`laco_runtime::bridge`)
//! and `laco bench throughput --transports zenoh`.

use zenoh::Wait;

use crate::error::BusError;

/// A Zenoh operation that failed, as the bus's error.
pub fn net_error(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> BusError {
    let what = what.into();
    move |e| BusError::Net { what, reason: e.to_string() }
}

/// A session that listens on `listen` and connects to `connect` only (Zenoh endpoints,
/// `tcp/HOST:PORT`): peer mode, no multicast scouting. Opening does not wait for the
/// other side; whoever needs the link up sends a probe until it is answered.
pub fn session(listen: &[&str], connect: &[&str]) -> Result<zenoh::Session, BusError> {
    let list = |v: &[&str]| format!("[{}]", v.iter().map(|e| format!("{e:?}")).collect::<Vec<_>>().join(","));
    let mut c = zenoh::Config::default();
    for (key, value) in [
        ("mode", "\"peer\"".to_string()),
        ("scouting/multicast/enabled", "false".to_string()),
        ("listen/endpoints", list(listen)),
        ("connect/endpoints", list(connect)),
        ("open/return_conditions/connect_scouted", "false".to_string()),
        // A peer that is not listening yet (the next route's hub) is tried again every 50 ms
        // to 0.5 s, not Zenoh's 1 s to 4 s.
        ("connect/retry", "{period_init_ms: 50, period_max_ms: 500, period_increase_factor: 2}".to_string()),
    ] {
        c.insert_json5(key, &value).map_err(|e| BusError::Net { what: format!("zenoh configuration {key} = {value}"), reason: e.to_string() })?;
    }
    zenoh::open(c).wait().map_err(net_error(format!("opening a zenoh session (listen {listen:?}, connect {connect:?})")))
}

/// A session listening on a free port of `127.0.0.1`, and its endpoint. (Zenoh's stable
/// API does not tell which port `:0` got, so a port the kernel just handed out is taken,
/// and another one if something took it meanwhile.)
pub fn listening_session() -> Result<(zenoh::Session, String), BusError> {
    let mut last = None;
    for _ in 0..5 {
        let endpoint = free_loopback_endpoint()?;
        match session(&[&endpoint], &[]) {
            Ok(s) => return Ok((s, endpoint)),
            Err(e) => last = Some(e),
        }
    }
    Err(last.unwrap_or_else(|| BusError::Net { what: "listening on loopback".into(), reason: "no free port".into() }))
}

/// An endpoint on a port of `127.0.0.1` that the kernel just handed out as free, for a
/// session that another process will open (`tcp/127.0.0.1:PORT`).
pub fn free_loopback_endpoint() -> Result<String, BusError> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map_err(|e| BusError::Net { what: "finding a free loopback port".into(), reason: e.to_string() })?
        .port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

/// Whether `endpoint` is a Zenoh TCP endpoint, `tcp/HOST:PORT` with a port from 1 up.
pub fn is_tcp_endpoint(endpoint: &str) -> bool {
    endpoint
        .strip_prefix("tcp/")
        .and_then(|a| a.rsplit_once(':'))
        .is_some_and(|(_, port)| port.parse::<u16>().is_ok_and(|p| p > 0))
}

/// Whether `endpoint` is a TCP endpoint on loopback (`tcp/127.0.0.1:PORT`).
pub fn is_loopback(endpoint: &str) -> bool {
    endpoint.starts_with("tcp/127.0.0.1:") && is_tcp_endpoint(endpoint)
}

#[cfg(test)]
mod tests {
    #[test]
    fn endpoints_are_told_apart() {
        use super::{is_loopback, is_tcp_endpoint};
        assert!(is_tcp_endpoint("tcp/0.0.0.0:7447") && is_tcp_endpoint("tcp/host-b:1"));
        assert!(!is_tcp_endpoint("0.0.0.0:7447") && !is_tcp_endpoint("tcp/0.0.0.0:0") && !is_tcp_endpoint("tcp/0.0.0.0:x"));
        assert!(is_loopback("tcp/127.0.0.1:7447") && !is_loopback("tcp/10.0.0.1:7447"));
    }
}
