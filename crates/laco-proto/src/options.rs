//! The options of the model's communication modes (`laco run --comm … --latent-steps …`),
//! recorded in the session and the run results.

use serde::{Deserialize, Serialize};

use crate::ProtoError;

/// Element type of transmitted KV caches and visual tokens.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WireDType {
    #[default]
    F32,
    F16,
}

impl std::str::FromStr for WireDType {
    type Err = ProtoError;
    fn from_str(s: &str) -> Result<Self, ProtoError> {
        match s {
            "f32" => Ok(WireDType::F32),
            "f16" => Ok(WireDType::F16),
            _ => Err(ProtoError::Invalid(format!("dtype `{s}`: f32 or f16"))),
        }
    }
}

/// LACO's knobs and the paper's ablation switches; `naive-kv` uses `latent_steps` and
/// `kv_dtype` (it sends every prefill token at every layer by definition).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
// Fields in alphabetical order: results record these options as JSON, and before this was a
// typed value there they were written from a JSON map (sorted keys); the order keeps them
// byte-identical.
pub struct CommOptions {
    /// CHSA on (off: every prefix token is sent; Table 2's ablation).
    pub chsa: bool,
    /// CHSA retention ratio ρ in (0, 1].
    pub chsa_ratio: f64,
    /// ILD on (off: no latent steps; Table 2's ablation).
    pub ild: bool,
    /// Element type of transmitted KV caches and visual tokens.
    pub kv_dtype: WireDType,
    /// ILD latent steps m (0 or `ild: false`: none).
    pub latent_steps: usize,
    /// Longest reasoning text the language mode decodes, words.
    pub max_words: usize,
    /// SSKD on (off: every layer is sent and fused; Table 2's ablation).
    pub sskd: bool,
    /// SSKD depth L_comm.
    pub sskd_depth: Depth,
}

impl Default for CommOptions {
    fn default() -> Self {
        CommOptions { latent_steps: 10, chsa_ratio: 0.3, sskd_depth: Depth::DEFAULT, ild: true, chsa: true, sskd: true, kv_dtype: WireDType::F32, max_words: 160 }
    }
}

impl CommOptions {
    /// Checks the values a user could get wrong.
    pub fn check(&self) -> Result<(), ProtoError> {
        if !(self.chsa_ratio > 0.0 && self.chsa_ratio <= 1.0) {
            return Err(ProtoError::Invalid(format!("--chsa-ratio must be in (0, 1], got {}", self.chsa_ratio)));
        }
        if self.latent_steps > 256 {
            return Err(ProtoError::Invalid(format!("--latent-steps {} is more than 256", self.latent_steps)));
        }
        if let Depth::Fraction(f) = self.sskd_depth {
            if !(f > 0.0 && f <= 1.0) {
                return Err(ProtoError::Invalid(format!("--sskd-depth must be a share in (0, 1] or a layer count, got {f}")));
            }
        }
        if self.max_words == 0 || self.max_words > 512 {
            return Err(ProtoError::Invalid(format!("language reasoning length must be 1 to 512 words, got {}", self.max_words)));
        }
        Ok(())
    }

    /// The latent steps actually run.
    pub fn steps(&self) -> usize {
        if self.ild { self.latent_steps } else { 0 }
    }
}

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
    type Err = ProtoError;
    /// `10%` or `0.1` (a share of the depth), `2` (layers).
    fn from_str(s: &str) -> std::result::Result<Depth, ProtoError> {
        let bad = || ProtoError::Invalid(format!("SSKD depth `{s}`: give a share of the depth (0.1 or 10%) or a whole number of layers (2)"));
        let t = s.trim();
        let share = |f: f64| if f > 0.0 && f <= 1.0 { Ok(Depth::Fraction(f)) } else { Err(ProtoError::Invalid(format!("SSKD depth `{s}`: a share must be in (0, 1] (0 % to 100 %)"))) };
        if let Some(p) = t.strip_suffix('%') {
            return share(p.trim().parse::<f64>().map_err(|_| bad())? / 100.0);
        }
        if let Ok(n) = t.parse::<usize>() {
            return if n >= 1 { Ok(Depth::Layers(n)) } else { Err(ProtoError::Invalid(format!("SSKD depth `{s}`: at least one layer"))) };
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_serialise_with_sorted_keys_as_the_results_always_wrote_them() {
        // Results written before the options were typed came from a JSON map (sorted keys);
        // the field order keeps the same configuration byte-identical.
        for o in [CommOptions::default(), CommOptions { sskd_depth: Depth::Layers(2), kv_dtype: WireDType::F16, ..CommOptions::default() }] {
            let typed = serde_json::to_string(&o).unwrap();
            let via_map = serde_json::to_string(&serde_json::to_value(&o).unwrap()).unwrap();
            assert_eq!(typed, via_map);
        }
    }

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
