//! SSKD, Shallow-Stream Knowledge Distillation (paper Sec. 4.4): only the first `L_comm`
//! layers of the CHSA cache are transmitted, `P = KV_CHSA^(1:L_comm)`; the deep stream,
//! where the sender's own decision synthesis lives, stays home.

use laco_model::{KvCache, ModelError};

type Result<T> = std::result::Result<T, ModelError>;

/// How deep the shallow stream reaches: a share of the model's layers or a layer count.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Depth {
    /// A share of the depth in (0, 1]; rounded up, at least one layer.
    Fraction(f64),
    /// A number of layers, at least one (capped at the model's depth).
    Layers(usize),
}

impl Depth {
    /// The paper's default: 10 % of the depth.
    pub const DEFAULT: Depth = Depth::Fraction(0.1);

    /// `L_comm` for a model of `layers` layers: `⌈f·L⌉` (at least 1) or the count, capped at `L`.
    pub fn layers_of(self, layers: usize) -> usize {
        let n = match self {
            // The small epsilon keeps 0.3·10 = 3.0000000000000004 at 3.
            Depth::Fraction(f) => (f * layers as f64 - 1e-9).ceil().max(1.0) as usize,
            Depth::Layers(n) => n.max(1),
        };
        n.min(layers.max(1))
    }
}

impl std::str::FromStr for Depth {
    type Err = String;
    /// `10%` or `0.1` (a share of the depth), `2` (layers).
    fn from_str(s: &str) -> std::result::Result<Depth, String> {
        let bad = || format!("SSKD depth `{s}`: give a share of the depth (0.1 or 10%) or a whole number of layers (2)");
        let t = s.trim();
        let share = |f: f64| if f > 0.0 && f <= 1.0 { Ok(Depth::Fraction(f)) } else { Err(format!("SSKD depth `{s}`: a share must be in (0, 1] (0 % to 100 %)")) };
        if let Some(p) = t.strip_suffix('%') {
            return share(p.trim().parse::<f64>().map_err(|_| bad())? / 100.0);
        }
        if let Ok(n) = t.parse::<usize>() {
            return if n >= 1 { Ok(Depth::Layers(n)) } else { Err(format!("SSKD depth `{s}`: at least one layer")) };
        }
        share(t.parse::<f64>().map_err(|_| bad())?)
    }
}

impl std::fmt::Display for Depth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Depth::Fraction(x) => write!(f, "{}%", x * 100.0),
            Depth::Layers(n) => write!(f, "{n} layers"),
        }
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depths_parse_and_round_up() {
        assert_eq!("10%".parse::<Depth>(), Ok(Depth::Fraction(0.1)));
        assert_eq!("0.3".parse::<Depth>(), Ok(Depth::Fraction(0.3)));
        assert_eq!("2".parse::<Depth>(), Ok(Depth::Layers(2)));
        assert_eq!("1.0".parse::<Depth>(), Ok(Depth::Fraction(1.0)));
        for bad in ["0", "0%", "150%", "-1", "deep", "1.5"] {
            assert!(bad.parse::<Depth>().is_err(), "{bad}");
        }
        assert_eq!(Depth::DEFAULT.layers_of(6), 1);
        assert_eq!(Depth::DEFAULT.layers_of(32), 4);
        assert_eq!(Depth::Fraction(0.3).layers_of(10), 3);
        assert_eq!(Depth::Fraction(0.5).layers_of(6), 3);
        assert_eq!(Depth::Fraction(1.0).layers_of(6), 6);
        assert_eq!(Depth::Fraction(0.05).layers_of(6), 1);
        assert_eq!(Depth::Layers(9).layers_of(6), 6);
    }
}
