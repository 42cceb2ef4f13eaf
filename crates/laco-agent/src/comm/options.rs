//! The options of the model's communication modes (`laco run --comm … --latent-steps …`),
//! recorded in the session and the run results.

use serde::{Deserialize, Serialize};

use crate::laco::sskd::Depth;

/// Element type of transmitted KV caches and visual tokens.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WireDType {
    #[default]
    F32,
    F16,
}

impl std::str::FromStr for WireDType {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(WireDType::F32),
            "f16" => Ok(WireDType::F16),
            _ => Err(format!("dtype `{s}`: f32 or f16")),
        }
    }
}

/// LACO's knobs and the paper's ablation switches; `naive-kv` uses `latent_steps` and
/// `kv_dtype` (it sends every prefill token at every layer by definition).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CommOptions {
    /// ILD latent steps m (0 or `ild: false`: none).
    pub latent_steps: usize,
    /// CHSA retention ratio ρ in (0, 1].
    pub chsa_ratio: f64,
    /// SSKD depth L_comm.
    pub sskd_depth: Depth,
    /// The ablation switches (Table 2): off sends the latent-free / unpruned / all-layer variant.
    pub ild: bool,
    pub chsa: bool,
    pub sskd: bool,
    pub kv_dtype: WireDType,
    /// Longest reasoning text the language mode decodes, words.
    pub max_words: usize,
}

impl Default for CommOptions {
    fn default() -> Self {
        CommOptions { latent_steps: 10, chsa_ratio: 0.3, sskd_depth: Depth::DEFAULT, ild: true, chsa: true, sskd: true, kv_dtype: WireDType::F32, max_words: 160 }
    }
}

impl CommOptions {
    /// Checks the values a user could get wrong.
    pub fn check(&self) -> Result<(), String> {
        if !(self.chsa_ratio > 0.0 && self.chsa_ratio <= 1.0) {
            return Err(format!("--chsa-ratio must be in (0, 1], got {}", self.chsa_ratio));
        }
        if self.latent_steps > 256 {
            return Err(format!("--latent-steps {} is more than 256", self.latent_steps));
        }
        if let Depth::Fraction(f) = self.sskd_depth {
            if !(f > 0.0 && f <= 1.0) {
                return Err(format!("--sskd-depth must be a share in (0, 1] or a layer count, got {f}"));
            }
        }
        if self.max_words == 0 || self.max_words > 512 {
            return Err(format!("language reasoning length must be 1 to 512 words, got {}", self.max_words));
        }
        Ok(())
    }

    /// The latent steps actually run.
    pub fn steps(&self) -> usize {
        if self.ild { self.latent_steps } else { 0 }
    }

    /// From the session's JSON (absent: the defaults).
    pub fn from_json(v: &serde_json::Value) -> Result<CommOptions, String> {
        if v.is_null() {
            return Ok(CommOptions::default());
        }
        let o: CommOptions = serde_json::from_value(v.clone()).map_err(|e| format!("communication options: {e}"))?;
        o.check()?;
        Ok(o)
    }
}
