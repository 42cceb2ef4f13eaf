//! Asymmetric collaborative inference (paper Sec. 4.5): the receiver concatenates each
//! received `P^(l)` to its own cache at the layers `l < L_comm` only; deeper layers see the
//! ego's own states alone. Several senders are fused side by side (sender order).
//!
//! # Positions
//! Received keys keep the rotary phase the sender computed them with (see
//! [`laco_model::ForeignKv`]): with the same prompt layout on both vehicles a
//! collaborator's observation token j lands at the same relative distance from the ego's
//! query as the ego's own token j. The sender's latent tokens, however, sit at or
//! after the ego's query position `q` (they were computed after the sender's prefill), so
//! they would look like "future" tokens, which a causally trained model never saw. The
//! receiver therefore re-rotates every received token at position ≥ `q` by one common
//! shift so that the last of them sits at `q − 1` (their spacing and order are kept); tokens
//! before `q` are left as they are.

use laco_model::{ForeignKv, KvCache, Model, ModelError};

type Result<T> = std::result::Result<T, ModelError>;

/// The positions a received cache takes in front of an ego query at `query_pos`.
pub fn receiver_positions(positions: &[u32], query_pos: u32) -> Vec<u32> {
    let Some(&last) = positions.iter().max() else { return Vec::new() };
    if last < query_pos {
        return positions.to_vec();
    }
    let shift = last - query_pos.saturating_sub(1);
    positions.iter().map(|&p| if p >= query_pos { p.saturating_sub(shift) } else { p }).collect()
}

/// The foreign KV the ego attends to: each received cache cut to its layers `< depth`
/// (`None`: every layer it carries, naive fusion), moved in front of `query_pos`, merged
/// side by side in the given order.
pub fn fuse(model: &Model, received: &[KvCache], depth: Option<usize>, query_pos: u32) -> Result<ForeignKv> {
    let mut out = ForeignKv::none();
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
        let shallow = if keep < p.num_layers() { p.layer_range(0..keep)? } else { p.clone() };
        let moved = model.reposition(&shallow, &receiver_positions(shallow.positions(), query_pos))?;
        out.merge(&ForeignKv::from_cache(&moved))?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_tokens_at_or_after_the_query_move() {
        assert_eq!(receiver_positions(&[0, 3, 7], 10), vec![0, 3, 7]);
        // Prefill 0..=9 kept in part, tail at 10, latent 11..=13; ego query at 10.
        assert_eq!(receiver_positions(&[2, 5, 10, 11, 12, 13], 10), vec![2, 5, 6, 7, 8, 9]);
        assert_eq!(receiver_positions(&[], 10), Vec::<u32>::new());
        assert_eq!(receiver_positions(&[0, 1], 0), vec![0, 0], "no position below 0");
    }
}
