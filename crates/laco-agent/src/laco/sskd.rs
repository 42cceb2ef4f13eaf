//! SSKD, Shallow-Stream Knowledge Distillation (paper Sec. 4.4): only the first `L_comm`
//! layers of the CHSA cache are transmitted, `P = KV_CHSA^(1:L_comm)`; the deep stream,
//! where the sender's own decision synthesis lives, stays home.

use laco_model::{KvCache, ModelError};

type Result<T> = std::result::Result<T, ModelError>;

/// The shallow stream: layers `0 .. l_comm` of `cache` (which must start at layer 0).
pub fn distill(cache: &KvCache, l_comm: usize) -> Result<KvCache> {
    if cache.first_layer() != 0 {
        return Err(ModelError::Input(format!("SSKD cuts a cache from layer 0; this one starts at layer {}", cache.first_layer())));
    }
    if l_comm == 0 || l_comm > cache.num_layers() {
        return Err(ModelError::Input(format!("SSKD depth {l_comm} for a cache of {} layers", cache.num_layers())));
    }
    cache.layer_range(0..l_comm)
}
