//! `laco render REC`: draws a route recorded by `laco run --record`, from its MCAP file or
//! its folder (see `laco_proto::record`). The world is rebuilt from the recorded session and replayed with the
//! recorded controls; every replayed pose is checked against the record, so a frame shows
//! what happened in the run. Each frame shows the vehicles, their routes and sensor
//! coverage, and the V2V messages that became readable at that tick (sender → receiver).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use laco_sim::actors::Control;
use laco_sim::geom::Vec2;
use laco_proto::record::{self, TickRecord, V2vRecord};
use laco_lab::render::{self, View};
use laco_proto::Session;

#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// A route's recording: its MCAP file (`laco run --record DIR` writes DIR/<route>.mcap)
    /// or its folder (DIR/<route>/, the JSON-lines files).
    pub recording: PathBuf,
    /// Write PNG frames into this folder.
    #[arg(long, value_name = "DIR")]
    pub frames: Option<PathBuf>,
    /// Write an animated GIF.
    #[arg(long, value_name = "FILE")]
    pub gif: Option<PathBuf>,
    /// A frame every N ticks.
    #[arg(long, default_value_t = 5)]
    pub every: u64,
    /// First and last tick drawn.
    #[arg(long, default_value_t = 0)]
    pub from: u64,
    #[arg(long)]
    pub to: Option<u64>,
    /// Metres shown across a frame, and pixels per metre.
    #[arg(long, default_value_t = 120.0)]
    pub span_m: f64,
    #[arg(long, default_value_t = 4.0)]
    pub px_per_m: f64,
}

/// The session, ticks and V2V events of a recording: an MCAP file or a route's folder.
fn load(path: &std::path::Path) -> Result<(Session, Vec<TickRecord>, Vec<V2vRecord>)> {
    let (session, ticks, v2v) = if path.is_dir() {
        let session = Session::load(&path.join(record::SESSION)).map_err(anyhow::Error::msg)?;
        let ticks: Vec<TickRecord> = record::read_lines(&path.join(record::TICKS)).map_err(anyhow::Error::msg)?;
        (session, ticks, record::read_lines(&path.join(record::V2V)).map_err(anyhow::Error::msg)?)
    } else {
        let r = record::mcap::read_route(path).map_err(anyhow::Error::msg)?;
        (r.session, r.ticks, r.v2v)
    };
    if ticks.is_empty() {
        bail!("{}: no ticks recorded", path.display());
    }
    Ok((session, ticks, v2v))
}

pub fn run(a: RenderArgs) -> Result<ExitCode> {
    if a.frames.is_none() && a.gif.is_none() {
        bail!("nothing to write: give --frames DIR and/or --gif FILE");
    }
    if a.every == 0 {
        bail!("--every must be at least 1");
    }
    if !(a.span_m > 1.0 && a.span_m <= 2000.0 && a.px_per_m > 0.1 && a.px_per_m <= 20.0 && a.span_m * a.px_per_m <= 4096.0) {
        bail!("--span-m {} × --px-per-m {}: frames must be 1 to 4096 pixels wide", a.span_m, a.px_per_m);
    }
    let (session, ticks, v2v) = load(&a.recording)?;
    // Where a tick is named in an error.
    let source = if a.recording.is_dir() { record::TICKS.to_string() } else { a.recording.display().to_string() };
    let map = session.load_map().map_err(anyhow::Error::msg)?;
    let mut world = laco_sim::episode::build_world(map, &session.route, &session.episode).map_err(|e| anyhow::anyhow!("{e}"))?;
    let n = world.cavs.len();
    if let Some(f) = &a.frames {
        std::fs::create_dir_all(f).with_context(|| format!("creating {}", f.display()))?;
    }
    let mut gif_frames: Vec<tiny_skia::Pixmap> = Vec::new();
    let mut written = 0usize;
    for (k, t) in ticks.iter().enumerate() {
        if t.tick != world.tick || t.cavs.len() != n {
            bail!("{source}: record {}: tick {} with {} vehicles, the replay is at tick {} with {n}", k + 1, t.tick, t.cavs.len(), world.tick);
        }
        for c in &t.cavs {
            let Some(cav) = world.cavs.get(c.id as usize) else {
                bail!("{source}: record {}: vehicle {}, the session has {n}", k + 1, c.id);
            };
            let p = cav.state.pose;
            if (p.x - c.pose[0]).abs() > 1e-6 || (p.y - c.pose[1]).abs() > 1e-6 {
                bail!("the replay left the record at tick {}, vehicle {}: recorded ({:.3}, {:.3}), replayed ({:.3}, {:.3})", t.tick, c.id, c.pose[0], c.pose[1], p.x, p.y);
            }
        }
        let draw = t.tick >= a.from && a.to.is_none_or(|to| t.tick <= to) && (t.tick - a.from) % a.every == 0;
        if draw {
            let rig = session.episode.rig.clone();
            let frames: Vec<_> = (0..n).map(|i| world.cavs[i].active().then(|| world.observe(i, &rig).sensor)).collect();
            let view = View::around_cavs(&world, a.span_m, a.px_per_m);
            let pos = |v: u32| world.cavs.get(v as usize).map(|c| c.state.pose.pos()).unwrap_or_else(Vec2::zeros);
            let links: Vec<_> = v2v.iter().filter(|m| m.at_tick == Some(t.tick)).map(|m| (pos(m.sender), pos(m.receiver), render::cav_color(m.sender as usize))).collect();
            let Some(pix) = render::frame(&world, &frames, view) else { bail!("could not draw tick {}", t.tick) };
            let pix = render::draw_links(pix, view, &links);
            if let Some(f) = &a.frames {
                render::save(&pix, &f.join(format!("frame_{:05}.png", t.tick))).map_err(anyhow::Error::msg)?;
            }
            if a.gif.is_some() {
                gif_frames.push(pix);
            }
            written += 1;
        }
        let controls: Vec<Control> = t.cavs.iter().map(|c| c.control.map_or(Control::STOP, |[steer, throttle, brake]| Control { steer, throttle, brake })).collect();
        world.step(&controls);
    }
    if let (Some(path), Some(first)) = (&a.gif, gif_frames.first()) {
        let (w, h) = (first.width() as u16, first.height() as u16);
        let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut enc = gif::Encoder::new(std::io::BufWriter::new(file), w, h, &[]).context("starting the GIF")?;
        enc.set_repeat(gif::Repeat::Infinite).context("writing the GIF")?;
        let delay = (a.every as f64 * session.episode.timing.tick_s() * 100.0).round().max(2.0) as u16;
        for p in &gif_frames {
            let mut rgba = p.data().to_vec();
            let mut frame = gif::Frame::from_rgba_speed(w, h, &mut rgba, 20);
            frame.delay = delay;
            enc.write_frame(&frame).context("writing a GIF frame")?;
        }
    }
    eprintln!("{written} frames of {} ticks", ticks.len());
    Ok(ExitCode::SUCCESS)
}
