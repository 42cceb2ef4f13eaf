//! The ceilings, measured in the parent process in the same run: `copy_from_slice` between
//! two buffers of each size (what moving the bytes costs at best), and the receivers'
//! CRC-32 over one (what reading them with the runtime's check costs at best). Both run
//! on warm buffers: a size that fits the caches is copied at cache speed.

use std::hint::black_box;

use laco_bus::isolation::{RunNode, monotonic_ns};

use super::payload::payload_crc;
use super::report::{BenchRow, Part, percentile};
use super::{BenchError, Touch};

/// Bytes each timed sample covers at least (small buffers are copied several times per
/// sample, so that the clock's resolution does not matter).
const SAMPLE_BYTES: usize = 256 << 10;
/// Bytes each operation covers over all samples, at most.
const TOTAL_BYTES: usize = 256 << 20;

/// A memcpy and a crc32 row per size.
pub(crate) fn rows(sizes: &[usize], node: &RunNode) -> Result<Vec<BenchRow>, BenchError> {
    let mut out = Vec::new();
    for &n in sizes {
        if node.termination_requested() {
            return Err(BenchError::Interrupted);
        }
        // Source and destination in one allocation, the destination starting half a page
        // (and a cache line) past a page multiple from the source: two separate allocations
        // of a page multiple lie 16 B past one (4K aliasing), which made every copy of 64,
        // 96 or 128 KiB ~20x slower on the VM this was written on.
        let distance = n.next_multiple_of(4096) + 2048 + 64;
        let mut buf = vec![0u8; distance + n];
        let (head, tail) = buf.split_at_mut(distance);
        let (src, dst) = (&mut head[..n], &mut tail[..n]);
        for (i, b) in src.iter_mut().enumerate() {
            *b = (i as u8) ^ 0x5a;
        }
        out.push(row(Part::Memcpy, "memcpy", n, || {
            dst.copy_from_slice(black_box(&*src));
            black_box(&mut *dst);
        }));
        out.push(row(Part::Crc32, "crc32", n, || {
            black_box(payload_crc(black_box(&*src)));
        }));
    }
    Ok(out)
}

/// Times `op` on `n` bytes: p50 and p99 per operation over [`SAMPLE_BYTES`]-sized samples.
fn row(part: Part, what: &'static str, n: usize, mut op: impl FnMut()) -> BenchRow {
    let per_sample = SAMPLE_BYTES.div_ceil(n.max(1));
    let samples = (TOTAL_BYTES / (n.max(1) * per_sample)).clamp(20, 200);
    let mut ns = Vec::with_capacity(samples);
    for s in 0..samples + 2 {
        let t0 = monotonic_ns();
        for _ in 0..per_sample {
            op();
        }
        let t1 = monotonic_ns();
        // The first two samples fault the pages in and warm the caches.
        if s >= 2 {
            ns.push(t1.saturating_sub(t0));
        }
    }
    ns.sort_unstable();
    let per_op = |p: f64| percentile(&ns, p) as f64 / per_sample as f64 / 1e3;
    let p50 = per_op(50.0);
    let mut r = BenchRow::empty(part, what, n, 1, Touch::All);
    r.iters = Some(samples);
    r.p50_us = Some(p50);
    r.p99_us = Some(per_op(99.0));
    r.set_rate(if p50 > 0.0 { n as f64 / (p50 * 1e-6) } else { 0.0 });
    r
}
