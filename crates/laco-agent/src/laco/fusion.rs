//! Asymmetric collaborative inference (paper Sec. 4.5): the receiver concatenates each
//! received `P^(l)` to its own cache at the layers `l < L_comm` only; deeper layers see the
//! ego's own states alone. Several senders are fused side by side (sender order).
//!
//! # Positions: one band between the ego's prefix and its query
//! Every received token is moved (one rotary re-rotation per token, [`Model::reposition`])
//! into one band of consecutive positions right after the receiver's own prefix: the
//! first sender's tokens in their order, then the next sender's, and so on. The receiver's
//! query (`<act>`) then takes the first position after the band. So, whatever the
//! senders' and the receiver's prefix lengths, the fused positions are strictly
//! increasing, none of them is a position of the receiver's own tokens, and every received
//! token sits before the query, as a block of foreign context does in a prompt
//! (`tests::the_band_is_strictly_increasing_and_collides_with_nothing`). What a received
//! token means therefore comes from its content (world-frame observation features, the
//! sender's latent steps), not from a position it shares with one of the receiver's tokens.

use laco_model::{ForeignKv, KvCache, Model, ModelError};

type Result<T> = std::result::Result<T, ModelError>;

/// The band's positions for payloads of `lens` tokens (in sender order) after a receiver
/// prefix ending at `start` (its first free position), and the query's position after it.
pub fn band_positions(lens: &[usize], start: u32) -> Result<(Vec<Vec<u32>>, u32)> {
    let mut next = start;
    let mut out = Vec::with_capacity(lens.len());
    for &n in lens {
        let end = u32::try_from(n).ok().and_then(|n| next.checked_add(n)).ok_or_else(|| ModelError::Input("fused positions overflow u32".into()))?;
        out.push((next..end).collect());
        next = end;
    }
    Ok((out, next))
}

/// Received caches fused for one decision.
#[derive(Clone, Debug, Default)]
pub struct Fusion {
    /// What the ego's query attends to beside its own cache.
    pub foreign: ForeignKv,
    /// The band: every fused token's position, in the order fused.
    pub positions: Vec<u32>,
    /// The position of the ego's query (`<act>`): the first after the band.
    pub query_pos: u32,
}

/// [`fuse`] for LACO payloads read by `vla`: then through its foreign adapter, if it has
/// one ([`Vla::adapt_foreign`]), at run time and in training alike.
pub fn fuse_laco(vla: &laco_model::vla::Vla, received: &[KvCache], depth: Option<usize>, prefix_end: u32) -> Result<Fusion> {
    let mut f = fuse(&vla.lm, received, depth, prefix_end)?;
    f.foreign = vla.adapt_foreign(&f.foreign)?;
    Ok(f)
}

/// The foreign KV the ego attends to: each received cache cut to its layers `< depth`
/// (`None`: every layer it carries, naive fusion), moved into the band after the
/// receiver's prefix (which ends at `prefix_end`, its first free position), side by side
/// in the given order.
pub fn fuse(model: &Model, received: &[KvCache], depth: Option<usize>, prefix_end: u32) -> Result<Fusion> {
    let mut kept = Vec::with_capacity(received.len());
    for (i, p) in received.iter().enumerate() {
        if p.is_empty() {
            continue;
        }
        if p.first_layer() != 0 {
            return Err(ModelError::Input(format!("received cache {i} starts at layer {}, not 0", p.first_layer())));
        }
        let keep = depth.map_or(p.num_layers(), |d| d.min(p.num_layers()));
        if keep == 0 {
            continue;
        }
        kept.push(if keep < p.num_layers() { p.layer_range(0..keep)? } else { p.clone() });
    }
    let lens: Vec<usize> = kept.iter().map(KvCache::len).collect();
    let (bands, query_pos) = band_positions(&lens, prefix_end)?;
    let mut foreign = ForeignKv::none();
    for (shallow, band) in kept.iter().zip(&bands) {
        foreign.merge(&ForeignKv::from_cache(&model.reposition(shallow, band)?))?;
    }
    Ok(Fusion { foreign, positions: bands.concat(), query_pos })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_band_is_strictly_increasing_and_collides_with_nothing() {
        // A receiver prefix of 59 tokens (positions 0..=58); senders whose payloads came
        // from prefixes of 57 and 61 tokens, cut by CHSA to 12 + 10 and 14 + 10 tokens,
        // and a third sending nothing.
        let receiver_prefix = 59u32;
        let (bands, query) = band_positions(&[22, 24, 0], receiver_prefix).unwrap();
        let all: Vec<u32> = bands.concat();
        assert_eq!(all.len(), 46);
        assert!(all.windows(2).all(|w| w[0] < w[1]), "strictly increasing across senders");
        assert!(all.iter().all(|&p| p >= receiver_prefix), "no position of the receiver's prefix");
        assert!(all.iter().all(|&p| p < query), "every fused token before the query");
        assert_eq!((bands[0][0], bands[1][0], query), (59, 81, 105));
        assert!(bands[2].is_empty());
        // Nothing received: the query stays where the ego-only step puts it.
        assert_eq!(band_positions(&[], 59).unwrap().1, 59);
        assert!(band_positions(&[10], u32::MAX - 3).is_err());
    }
}
