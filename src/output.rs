//! How the subcommands write: results to stdout ([`emit`]), progress to stderr
//! ([`Progress`]).

use std::process::ExitCode;

use anyhow::{Context, Result};

/// Writes to stdout; a closed pipe surfaces as an io error the binary treats as success.
pub fn emit(text: &str) -> Result<ExitCode> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    out.write_all(text.as_bytes()).context("writing to stdout")?;
    out.flush().context("writing to stdout")?;
    Ok(ExitCode::SUCCESS)
}

/// A progress bar with time remaining on a terminal; plain log lines otherwise.
pub struct Progress {
    bar: Option<indicatif::ProgressBar>,
    what: &'static str,
    /// Without a terminal: when counting started and when the last line was printed.
    started: std::time::Instant,
    printed: std::sync::Mutex<Option<std::time::Instant>>,
    /// Items found already done (a resumed sweep's kept runs): left out of the rate.
    kept: std::sync::atomic::AtomicU64,
}

/// Without a terminal (a sweep under nohup, CI), a progress line at most this often.
const PLAIN_EVERY: std::time::Duration = std::time::Duration::from_secs(30);

impl Progress {
    pub fn new(total: u64, what: &'static str) -> Self {
        use std::io::IsTerminal;
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = indicatif::ProgressBar::new(total);
            if let Ok(style) = indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} {msg} (eta {eta})") {
                bar.set_style(style);
            }
            bar.set_message(what);
            bar
        });
        Self { bar, what, started: std::time::Instant::now(), printed: std::sync::Mutex::new(None), kept: std::sync::atomic::AtomicU64::new(0) }
    }

    /// `done` of `total` finished. Without a terminal this prints a plain line to stderr
    /// (done, elapsed, time remaining at the rate so far) at most every 30 s, for the first
    /// item this process finished itself, and at the end; items found already done print
    /// nothing on their own.
    pub fn set(&self, done: u64, total: u64) {
        match &self.bar {
            Some(b) => b.set_position(done),
            None => {
                let Ok(mut last) = self.printed.lock() else { return };
                let kept = self.kept.load(std::sync::atomic::Ordering::SeqCst);
                let worked = done.saturating_sub(kept);
                let first = worked == 1;
                if done < total && (worked == 0 || (!first && last.is_some_and(|t| t.elapsed() < PLAIN_EVERY))) {
                    return;
                }
                *last = Some(std::time::Instant::now());
                eprintln!("{}", plain_line(self.what, done, total, kept, self.started.elapsed().as_secs_f64()));
            }
        }
    }

    /// One item was found already done (it counts as done, but not towards the rate).
    pub fn kept(&self) {
        self.kept.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    }

    /// Replaces the message after the counts (e.g. the current loss).
    pub fn message(&self, msg: String) {
        match &self.bar {
            Some(b) => b.set_message(msg),
            None => tracing::info!("{}: {msg}", self.what),
        }
    }

    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}

/// `25/132 runs done (24 kept from an earlier run), 9m12s elapsed, eta 3h10m`: the time
/// remaining is the rate of the items finished here, `elapsed` seconds for `done - kept`.
fn plain_line(what: &str, done: u64, total: u64, kept: u64, elapsed: f64) -> String {
    let worked = done.saturating_sub(kept);
    let eta = if done >= total {
        "0s".to_string()
    } else if worked == 0 {
        "unknown".to_string()
    } else {
        clock(elapsed / worked as f64 * total.saturating_sub(done) as f64)
    };
    let kept = if kept > 0 { format!(" ({kept} kept from an earlier run)") } else { String::new() };
    format!("{done}/{total} {what} done{kept}, {} elapsed, eta {eta}", clock(elapsed))
}

/// `1h02m`, `3m05s` or `42s`.
fn clock(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    match (s / 3600, s / 60 % 60, s % 60) {
        (0, 0, sec) => format!("{sec}s"),
        (0, m, sec) => format!("{m}m{sec:02}s"),
        (h, m, _) => format!("{h}h{m:02}m"),
    }
}

#[cfg(test)]
mod tests {
    use super::{clock, plain_line};

    #[test]
    fn durations_read_as_a_clock() {
        assert_eq!(clock(0.2), "0s");
        assert_eq!(clock(42.4), "42s");
        assert_eq!(clock(185.0), "3m05s");
        assert_eq!(clock(3725.0), "1h02m");
        assert_eq!(clock(-3.0), "0s");
    }

    #[test]
    fn the_time_remaining_counts_only_items_finished_here() {
        // 24 kept, 1 run of 600 s finished here: 107 left at 600 s each.
        assert_eq!(plain_line("runs", 25, 132, 24, 600.0), "25/132 runs done (24 kept from an earlier run), 10m00s elapsed, eta 17h50m");
        assert_eq!(plain_line("runs", 24, 132, 24, 3.0), "24/132 runs done (24 kept from an earlier run), 3s elapsed, eta unknown");
        assert_eq!(plain_line("routes", 3, 12, 0, 90.0), "3/12 routes done, 1m30s elapsed, eta 4m30s");
        assert_eq!(plain_line("runs", 132, 132, 132, 2.0), "132/132 runs done (132 kept from an earlier run), 2s elapsed, eta 0s");
    }
}
