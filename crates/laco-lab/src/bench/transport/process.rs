//! The peer processes of one measurement: started, watched, and always reaped.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use laco_bus::isolation::RunId;

use super::{BenchError, BenchOptions, PeerPart, Transport};

/// A spawned peer, killed and reaped when dropped unless it exited on its own.
struct PeerProcess {
    child: Option<Child>,
    transport: Transport,
    index: usize,
}

impl PeerProcess {
    fn spawn(opts: &BenchOptions, run: &RunId, t: Transport, part: PeerPart, index: usize, receivers: usize, connect: Option<&str>) -> Result<PeerProcess, BenchError> {
        let mut cmd = Command::new(&opts.peer.program);
        cmd.args(&opts.peer.args).arg("--run-id").arg(run.as_str()).arg("--transport").arg(t.as_str());
        cmd.arg("--part").arg(part.as_str()).arg("--index").arg(index.to_string()).arg("--receivers").arg(receivers.to_string());
        if let Some(c) = connect {
            cmd.arg("--connect").arg(c);
        }
        cmd.stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::inherit());
        let child = cmd.spawn().map_err(|source| BenchError::Io {
            transport: t,
            what: format!("starting the peer {}", opts.peer.program.display()),
            source,
        })?;
        Ok(PeerProcess { child: Some(child), transport: t, index })
    }

    fn name(&self, receivers: usize) -> String {
        if receivers > 1 { format!(" {} of {receivers}", self.index + 1) } else { String::new() }
    }

    /// The peer's exit status if it has exited (it should not have, yet).
    fn exited(&mut self) -> Option<std::process::ExitStatus> {
        let status = self.child.as_mut().and_then(|c| c.try_wait().ok().flatten());
        if status.is_some() {
            self.child = None;
        }
        status
    }

    /// Waits for the peer to exit by itself (after the stop message) and checks its status.
    fn finish(mut self, receivers: usize) -> Result<(), BenchError> {
        let t = self.transport;
        let name = self.name(receivers);
        let Some(mut c) = self.child.take() else { return Ok(()) };
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            match c.try_wait() {
                Ok(Some(status)) if status.success() => return Ok(()),
                Ok(Some(status)) => return Err(BenchError::Peer { transport: t, what: format!("{name} failed ({status})") }),
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(2)),
                Ok(None) => {
                    let _ = c.kill();
                    let _ = c.wait();
                    return Err(BenchError::Peer { transport: t, what: format!("{name} did not exit after the stop message") });
                }
                Err(source) => {
                    let _ = c.kill();
                    let _ = c.wait();
                    return Err(BenchError::Io { transport: t, what: format!("waiting for the peer{name}"), source });
                }
            }
        }
    }
}

impl Drop for PeerProcess {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Every peer of a measurement (each receives every message).
pub(crate) struct Peers {
    procs: Vec<PeerProcess>,
    transport: Transport,
}

impl Peers {
    /// Starts `receivers` peers for `part`, numbered 0 to `receivers - 1`.
    pub(crate) fn spawn(opts: &BenchOptions, run: &RunId, t: Transport, part: PeerPart, receivers: usize, connect: Option<&str>) -> Result<Peers, BenchError> {
        let mut procs = Vec::with_capacity(receivers);
        for index in 0..receivers {
            procs.push(PeerProcess::spawn(opts, run, t, part, index, receivers, connect)?);
        }
        Ok(Peers { procs, transport: t })
    }

    /// Err if a peer has exited (none should have, yet).
    pub(crate) fn check_alive(&mut self) -> Result<(), BenchError> {
        let n = self.procs.len();
        for p in &mut self.procs {
            if let Some(status) = p.exited() {
                return Err(BenchError::Peer { transport: self.transport, what: format!("{} exited early ({status})", p.name(n)) });
            }
        }
        Ok(())
    }

    /// `err`, or a peer's exit if one died (which is then the real cause).
    pub(crate) fn explain(&mut self, err: BenchError) -> BenchError {
        if matches!(err, BenchError::Peer { .. }) {
            return err;
        }
        let n = self.procs.len();
        // A peer that just died may take a moment to be reapable.
        for _ in 0..50 {
            for p in &mut self.procs {
                if let Some(status) = p.exited() {
                    return BenchError::Peer { transport: self.transport, what: format!("{} exited early ({status}): {err}", p.name(n)) };
                }
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        err
    }

    /// Waits for every peer to exit by itself (after the stop message).
    pub(crate) fn finish(self) -> Result<(), BenchError> {
        let n = self.procs.len();
        let mut first = Ok(());
        for p in self.procs {
            let r = p.finish(n);
            if first.is_ok() {
                first = r;
            }
        }
        first
    }
}
