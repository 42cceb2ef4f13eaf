//! The model configuration, read from and written to a Hugging Face style `config.json`.
//!
//! Accepted: `model_type` `llama` and `qwen2`; rotary settings in the older form
//! (top-level `rope_theta`, optional `rope_scaling`) and in the newer one
//! (`rope_parameters: {"rope_theta": .., "rope_type": ..}`); rotary scaling types
//! `default`, `linear` and `llama3`. Anything else is refused with an error naming the
//! file and the field rather than silently computing something different.

use std::path::Path;

use serde::Deserialize;
use serde_json::{Value, json};

use crate::error::{ModelError, Result};

/// The decoder families this crate implements. They share one forward pass and differ in
/// which projections carry a bias.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Architecture {
    /// Llama: no biases unless `attention_bias` (q/k/v/o) or `mlp_bias` (gate/up/down).
    Llama,
    /// Qwen2: q/k/v projections always carry a bias, o_proj and the MLP never do.
    Qwen2,
}

impl Architecture {
    /// The `model_type` string of `config.json`.
    pub fn model_type(self) -> &'static str {
        match self {
            Architecture::Llama => "llama",
            Architecture::Qwen2 => "qwen2",
        }
    }

    fn class_name(self) -> &'static str {
        match self {
            Architecture::Llama => "LlamaForCausalLM",
            Architecture::Qwen2 => "Qwen2ForCausalLM",
        }
    }
}

/// How the rotary inverse frequencies are derived from `rope_theta`.
#[derive(Clone, Debug, PartialEq)]
pub enum RopeScaling {
    /// Plain RoPE: `inv_freq[i] = theta^(-2i/head_dim)`.
    Default,
    /// Position interpolation: every inverse frequency divided by `factor`.
    Linear { factor: f64 },
    /// Llama 3.1 band-wise scaling: long wavelengths divided by `factor`, short ones kept,
    /// the band in between interpolated.
    Llama3 {
        factor: f64,
        low_freq_factor: f64,
        high_freq_factor: f64,
        original_max_position_embeddings: usize,
    },
}

/// Everything the forward pass needs to know about a checkpoint.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelConfig {
    pub architecture: Architecture,
    pub vocab_size: usize,
    pub hidden_size: usize,
    /// Width of the SwiGLU MLP.
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    /// Query heads.
    pub num_attention_heads: usize,
    /// Key/value heads (grouped-query attention when fewer than the query heads).
    pub num_key_value_heads: usize,
    pub head_dim: usize,
    pub rms_norm_eps: f64,
    pub rope_theta: f64,
    pub rope_scaling: RopeScaling,
    /// Informational: longer sequences still run (RoPE is computed on demand).
    pub max_position_embeddings: usize,
    /// The LM head reuses the input embedding matrix (no `lm_head.weight`).
    pub tie_word_embeddings: bool,
    /// q/k/v projections carry a bias.
    pub qkv_bias: bool,
    /// o_proj carries a bias.
    pub o_bias: bool,
    /// gate/up/down projections carry a bias.
    pub mlp_bias: bool,
    pub bos_token_id: Option<u32>,
    /// End-of-sequence ids (`eos_token_id` may be one id or a list).
    pub eos_token_ids: Vec<u32>,
}

impl ModelConfig {
    /// A Llama configuration with the usual defaults (untied head, no biases, theta 10000).
    pub fn llama(
        vocab_size: usize,
        hidden_size: usize,
        intermediate_size: usize,
        num_hidden_layers: usize,
        num_attention_heads: usize,
        num_key_value_heads: usize,
    ) -> Self {
        ModelConfig {
            architecture: Architecture::Llama,
            vocab_size,
            hidden_size,
            intermediate_size,
            num_hidden_layers,
            num_attention_heads,
            num_key_value_heads,
            head_dim: hidden_size / num_attention_heads.max(1),
            rms_norm_eps: 1e-6,
            rope_theta: 10_000.0,
            rope_scaling: RopeScaling::Default,
            max_position_embeddings: 2048,
            tie_word_embeddings: false,
            qkv_bias: false,
            o_bias: false,
            mlp_bias: false,
            bos_token_id: None,
            eos_token_ids: Vec::new(),
        }
    }

    /// A Qwen2 configuration (q/k/v bias, tied head, theta 1e6) of the given size.
    pub fn qwen2(
        vocab_size: usize,
        hidden_size: usize,
        intermediate_size: usize,
        num_hidden_layers: usize,
        num_attention_heads: usize,
        num_key_value_heads: usize,
    ) -> Self {
        ModelConfig {
            architecture: Architecture::Qwen2,
            rope_theta: 1_000_000.0,
            tie_word_embeddings: true,
            qkv_bias: true,
            max_position_embeddings: 32768,
            ..Self::llama(
                vocab_size,
                hidden_size,
                intermediate_size,
                num_hidden_layers,
                num_attention_heads,
                num_key_value_heads,
            )
        }
    }

    /// Reads and validates `path` (a `config.json`).
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|error| ModelError::Io {
            path: path.to_path_buf(),
            error,
        })?;
        Self::from_json_str(&text, path)
    }

    /// Parses and validates a `config.json` document; `origin` only names it in errors.
    pub fn from_json_str(text: &str, origin: &Path) -> Result<Self> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let raw: RawConfig =
            serde_path_to_error::deserialize(de).map_err(|e| ModelError::Json {
                path: origin.to_path_buf(),
                field: e.path().to_string(),
                message: e.inner().to_string(),
            })?;
        let cfg = raw.into_config(origin)?;
        cfg.validate_at(origin)?;
        Ok(cfg)
    }

    /// Checks the internal consistency of the configuration (head counts divide, sizes
    /// nonzero, biases possible for the architecture).
    pub fn validate(&self) -> Result<()> {
        self.validate_at(Path::new("<config>"))
    }

    fn validate_at(&self, path: &Path) -> Result<()> {
        let bad = |field: &str, reason: String| ModelError::Config {
            path: path.to_path_buf(),
            field: field.to_string(),
            reason,
        };
        self.check_sizes(&bad)?;
        self.check_numbers(&bad)?;
        self.check_biases(&bad)
    }

    /// Sizes and head counts: nonzero, dividing, even where rotary positions need it, no overflow.
    fn check_sizes(&self, bad: &dyn Fn(&str, String) -> ModelError) -> Result<()> {
        for (field, v) in [
            ("vocab_size", self.vocab_size),
            ("hidden_size", self.hidden_size),
            ("intermediate_size", self.intermediate_size),
            ("num_hidden_layers", self.num_hidden_layers),
            ("num_attention_heads", self.num_attention_heads),
            ("num_key_value_heads", self.num_key_value_heads),
            ("head_dim", self.head_dim),
        ] {
            if v == 0 {
                return Err(bad(field, "must be at least 1".into()));
            }
        }
        if self.vocab_size > u32::MAX as usize {
            return Err(bad("vocab_size", "token ids must fit in u32".into()));
        }
        if self.num_attention_heads % self.num_key_value_heads != 0 {
            return Err(bad(
                "num_key_value_heads",
                format!(
                    "{} does not divide num_attention_heads {}",
                    self.num_key_value_heads, self.num_attention_heads
                ),
            ));
        }
        if self.head_dim % 2 != 0 {
            return Err(bad(
                "head_dim",
                format!(
                    "{} is odd; rotary positions need an even head_dim",
                    self.head_dim
                ),
            ));
        }
        if self
            .num_attention_heads
            .checked_mul(self.head_dim)
            .is_none()
            || self
                .hidden_size
                .checked_mul(self.intermediate_size)
                .is_none()
            || self.vocab_size.checked_mul(self.hidden_size).is_none()
        {
            return Err(bad("hidden_size", "sizes overflow".into()));
        }
        Ok(())
    }

    /// The norm's epsilon and the rotary embedding's base and scaling.
    fn check_numbers(&self, bad: &dyn Fn(&str, String) -> ModelError) -> Result<()> {
        if !(self.rms_norm_eps.is_finite() && self.rms_norm_eps > 0.0) {
            return Err(bad(
                "rms_norm_eps",
                format!("{} is not a positive number", self.rms_norm_eps),
            ));
        }
        if !(self.rope_theta.is_finite() && self.rope_theta > 0.0) {
            return Err(bad(
                "rope_theta",
                format!("{} is not a positive number", self.rope_theta),
            ));
        }
        match &self.rope_scaling {
            RopeScaling::Default => {}
            RopeScaling::Linear { factor } => {
                if !(factor.is_finite() && *factor > 0.0) {
                    return Err(bad(
                        "rope_scaling.factor",
                        format!("{factor} is not a positive number"),
                    ));
                }
            }
            RopeScaling::Llama3 {
                factor,
                low_freq_factor,
                high_freq_factor,
                original_max_position_embeddings,
            } => {
                for (f, v) in [
                    ("factor", factor),
                    ("low_freq_factor", low_freq_factor),
                    ("high_freq_factor", high_freq_factor),
                ] {
                    if !(v.is_finite() && *v > 0.0) {
                        return Err(bad(
                            &format!("rope_scaling.{f}"),
                            format!("{v} is not a positive number"),
                        ));
                    }
                }
                if high_freq_factor <= low_freq_factor {
                    return Err(bad(
                        "rope_scaling.high_freq_factor",
                        format!("{high_freq_factor} must exceed low_freq_factor {low_freq_factor}"),
                    ));
                }
                if *original_max_position_embeddings == 0 {
                    return Err(bad(
                        "rope_scaling.original_max_position_embeddings",
                        "must be at least 1".into(),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Biases the architecture allows.
    fn check_biases(&self, bad: &dyn Fn(&str, String) -> ModelError) -> Result<()> {
        match self.architecture {
            Architecture::Llama => {
                if self.qkv_bias != self.o_bias {
                    return Err(bad(
                        "attention_bias",
                        "llama biases q, k, v and o together (qkv_bias must equal o_bias)".into(),
                    ));
                }
            }
            Architecture::Qwen2 => {
                if !self.qkv_bias || self.o_bias || self.mlp_bias {
                    return Err(bad(
                        "model_type",
                        "qwen2 has q/k/v biases only (qkv_bias true, o_bias and mlp_bias false)"
                            .into(),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Query heads per key/value head (the grouped-query attention group size).
    pub fn kv_group(&self) -> usize {
        self.num_attention_heads / self.num_key_value_heads.max(1)
    }

    /// The configuration as a Hugging Face `config.json` document (older rotary form:
    /// top-level `rope_theta` plus `rope_scaling`, which both old and new transformers read).
    pub fn to_hf_json(&self) -> Value {
        let rope_scaling = match &self.rope_scaling {
            RopeScaling::Default => Value::Null,
            RopeScaling::Linear { factor } => json!({"rope_type": "linear", "factor": factor}),
            RopeScaling::Llama3 {
                factor,
                low_freq_factor,
                high_freq_factor,
                original_max_position_embeddings,
            } => json!({
                "rope_type": "llama3",
                "factor": factor,
                "low_freq_factor": low_freq_factor,
                "high_freq_factor": high_freq_factor,
                "original_max_position_embeddings": original_max_position_embeddings,
            }),
        };
        let eos = match self.eos_token_ids.as_slice() {
            [] => Value::Null,
            [one] => json!(one),
            many => json!(many),
        };
        let mut doc = json!({
            "architectures": [self.architecture.class_name()],
            "model_type": self.architecture.model_type(),
            "vocab_size": self.vocab_size,
            "hidden_size": self.hidden_size,
            "intermediate_size": self.intermediate_size,
            "num_hidden_layers": self.num_hidden_layers,
            "num_attention_heads": self.num_attention_heads,
            "num_key_value_heads": self.num_key_value_heads,
            "head_dim": self.head_dim,
            "hidden_act": "silu",
            "rms_norm_eps": self.rms_norm_eps,
            "rope_theta": self.rope_theta,
            "rope_scaling": rope_scaling,
            "max_position_embeddings": self.max_position_embeddings,
            "tie_word_embeddings": self.tie_word_embeddings,
            "bos_token_id": self.bos_token_id,
            "eos_token_id": eos,
            "torch_dtype": "float32",
        });
        if let Value::Object(map) = &mut doc {
            match self.architecture {
                Architecture::Llama => {
                    map.insert("attention_bias".into(), json!(self.qkv_bias));
                    map.insert("mlp_bias".into(), json!(self.mlp_bias));
                }
                Architecture::Qwen2 => {
                    map.insert("use_sliding_window".into(), json!(false));
                }
            }
        }
        doc
    }
}

/// `config.json` as written by transformers; every field optional so that absence is
/// reported by name instead of as a generic serde error.
#[derive(Deserialize)]
struct RawConfig {
    model_type: Option<String>,
    vocab_size: Option<usize>,
    hidden_size: Option<usize>,
    intermediate_size: Option<usize>,
    num_hidden_layers: Option<usize>,
    num_attention_heads: Option<usize>,
    num_key_value_heads: Option<usize>,
    head_dim: Option<usize>,
    rms_norm_eps: Option<f64>,
    rope_theta: Option<f64>,
    rope_scaling: Option<RawRope>,
    rope_parameters: Option<RawRope>,
    partial_rotary_factor: Option<f64>,
    max_position_embeddings: Option<usize>,
    tie_word_embeddings: Option<bool>,
    attention_bias: Option<bool>,
    mlp_bias: Option<bool>,
    hidden_act: Option<String>,
    use_sliding_window: Option<bool>,
    layer_types: Option<Vec<String>>,
    bos_token_id: Option<TokenIds>,
    eos_token_id: Option<TokenIds>,
}

#[derive(Deserialize)]
struct RawRope {
    rope_type: Option<String>,
    #[serde(rename = "type")]
    legacy_type: Option<String>,
    rope_theta: Option<f64>,
    factor: Option<f64>,
    low_freq_factor: Option<f64>,
    high_freq_factor: Option<f64>,
    original_max_position_embeddings: Option<usize>,
    partial_rotary_factor: Option<f64>,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum TokenIds {
    One(u32),
    Many(Vec<u32>),
}

fn config_error(path: &Path, field: &str, reason: String) -> ModelError {
    ModelError::Config { path: path.to_path_buf(), field: field.to_string(), reason }
}

impl RawConfig {
    fn into_config(self, path: &Path) -> Result<ModelConfig> {
        let missing = |field: &str| config_error(path, field, "missing".into());
        let bad = |field: &str, reason: String| config_error(path, field, reason);
        let architecture = self.architecture(path)?;
        self.check_supported(&bad)?;
        let hidden_size = self.hidden_size.ok_or_else(|| missing("hidden_size"))?;
        let num_attention_heads = self
            .num_attention_heads
            .ok_or_else(|| missing("num_attention_heads"))?;
        if num_attention_heads == 0 {
            return Err(bad("num_attention_heads", "must be at least 1".into()));
        }
        let head_dim = match self.head_dim {
            Some(h) => h,
            None => {
                if hidden_size % num_attention_heads != 0 {
                    return Err(bad(
                        "hidden_size",
                        format!(
                            "{hidden_size} is not a multiple of num_attention_heads {num_attention_heads} and no head_dim is given"
                        ),
                    ));
                }
                hidden_size / num_attention_heads
            }
        };

        let (rope_theta, rope_scaling) = rope_settings(self.rope_parameters, self.rope_scaling, self.rope_theta, self.max_position_embeddings, path)?;

        let (qkv_bias, o_bias, mlp_bias) = match architecture {
            Architecture::Llama => {
                let b = self.attention_bias.unwrap_or(false);
                (b, b, self.mlp_bias.unwrap_or(false))
            }
            Architecture::Qwen2 => (true, false, false),
        };
        let eos_token_ids = match self.eos_token_id {
            None => Vec::new(),
            Some(TokenIds::One(t)) => vec![t],
            Some(TokenIds::Many(v)) => v,
        };
        let bos_token_id = match self.bos_token_id {
            None => None,
            Some(TokenIds::One(t)) => Some(t),
            Some(TokenIds::Many(v)) => v.first().copied(),
        };

        Ok(ModelConfig {
            architecture,
            vocab_size: self.vocab_size.ok_or_else(|| missing("vocab_size"))?,
            hidden_size,
            intermediate_size: self
                .intermediate_size
                .ok_or_else(|| missing("intermediate_size"))?,
            num_hidden_layers: self
                .num_hidden_layers
                .ok_or_else(|| missing("num_hidden_layers"))?,
            num_attention_heads,
            num_key_value_heads: self.num_key_value_heads.unwrap_or(num_attention_heads),
            head_dim,
            rms_norm_eps: self.rms_norm_eps.unwrap_or(1e-6),
            rope_theta,
            rope_scaling,
            max_position_embeddings: self.max_position_embeddings.unwrap_or(match architecture {
                Architecture::Llama => 2048,
                Architecture::Qwen2 => 32768,
            }),
            tie_word_embeddings: self.tie_word_embeddings.unwrap_or(false),
            qkv_bias,
            o_bias,
            mlp_bias,
            bos_token_id,
            eos_token_ids,
        })
    }

    /// The architecture `model_type` names (llama or qwen2).
    fn architecture(&self, path: &Path) -> Result<Architecture> {
        let missing = |field: &str| config_error(path, field, "missing".into());
        let model_type = self.model_type.clone().ok_or_else(|| missing("model_type"))?;
        Ok(match model_type.as_str() {
            "llama" => Architecture::Llama,
            "qwen2" => Architecture::Qwen2,
            _ => {
                return Err(ModelError::UnsupportedArchitecture {
                    path: path.to_path_buf(),
                    model_type,
                });
            }
        })
    }

    /// Refuses what this implementation does not support: activations other than silu,
    /// sliding windows, other layer types, partial rotary embeddings.
    fn check_supported(&self, bad: &dyn Fn(&str, String) -> ModelError) -> Result<()> {
        if let Some(act) = &self.hidden_act
            && act != "silu"
        {
            return Err(bad(
                "hidden_act",
                format!("`{act}` is not supported (only silu)"),
            ));
        }
        if self.use_sliding_window == Some(true) {
            return Err(bad(
                "use_sliding_window",
                "sliding-window attention is not supported".into(),
            ));
        }
        if let Some(types) = &self.layer_types
            && let Some(t) = types.iter().find(|t| t.as_str() != "full_attention")
        {
            return Err(bad(
                "layer_types",
                format!("layer type `{t}` is not supported (only full_attention)"),
            ));
        }
        if let Some(p) = self.partial_rotary_factor
            && p != 1.0
        {
            return Err(bad(
                "partial_rotary_factor",
                format!("{p} is not supported (only 1.0)"),
            ));
        }
        Ok(())
    }
}

/// Rotary settings: the newer `rope_parameters` wins; else the top-level `rope_theta` plus
/// the older `rope_scaling`.
fn rope_settings(rope_parameters: Option<RawRope>, rope_scaling_raw: Option<RawRope>, rope_theta_top: Option<f64>, max_position_embeddings: Option<usize>, path: &Path) -> Result<(f64, RopeScaling)> {
    let missing = |field: &str| config_error(path, field, "missing".into());
    let bad = |field: &str, reason: String| config_error(path, field, reason);
    let (rope_field, rope) = match (rope_parameters, rope_scaling_raw) {
        (Some(p), _) => ("rope_parameters", Some(p)),
        (None, s) => ("rope_scaling", s),
    };
    let rope_theta = rope
        .as_ref()
        .and_then(|r| r.rope_theta)
        .or(rope_theta_top)
        .unwrap_or(10_000.0);
    let rope_scaling = match rope {
        None => RopeScaling::Default,
        Some(r) => {
            if let Some(p) = r.partial_rotary_factor
                && p != 1.0
            {
                return Err(bad(
                    &format!("{rope_field}.partial_rotary_factor"),
                    format!("{p} is not supported (only 1.0)"),
                ));
            }
            let kind = r
                .rope_type
                .clone()
                .or(r.legacy_type.clone())
                .unwrap_or_else(|| "default".into());
            let need = |v: Option<f64>, f: &str| {
                v.ok_or_else(|| missing(&format!("{rope_field}.{f}")))
            };
            match kind.as_str() {
                "default" => RopeScaling::Default,
                "linear" => RopeScaling::Linear {
                    factor: need(r.factor, "factor")?,
                },
                "llama3" => RopeScaling::Llama3 {
                    factor: need(r.factor, "factor")?,
                    low_freq_factor: need(r.low_freq_factor, "low_freq_factor")?,
                    high_freq_factor: need(r.high_freq_factor, "high_freq_factor")?,
                    original_max_position_embeddings: r
                        .original_max_position_embeddings
                        .or(max_position_embeddings)
                        .ok_or_else(|| {
                            missing(&format!("{rope_field}.original_max_position_embeddings"))
                        })?,
                },
                _ => {
                    return Err(ModelError::UnsupportedRope {
                        path: path.to_path_buf(),
                        field: format!("{rope_field}.rope_type"),
                        rope_type: kind,
                    });
                }
            }
        }
    };
    Ok((rope_theta, rope_scaling))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<ModelConfig> {
        ModelConfig::from_json_str(s, Path::new("dir/config.json"))
    }

    const BASE: &str = r#""vocab_size": 64, "hidden_size": 32, "intermediate_size": 48,
        "num_hidden_layers": 2, "num_attention_heads": 4, "num_key_value_heads": 2"#;

    #[test]
    fn both_rope_forms() {
        let old = parse(&format!(
            r#"{{"model_type": "llama", {BASE}, "rope_theta": 500.0, "rope_scaling": null}}"#
        ))
        .unwrap();
        let new = parse(&format!(
            r#"{{"model_type": "llama", {BASE}, "rope_parameters": {{"rope_theta": 500.0, "rope_type": "default"}}}}"#
        ))
        .unwrap();
        assert_eq!(old, new);
        assert_eq!(old.rope_theta, 500.0);
        assert_eq!(old.head_dim, 8);
        let none = parse(&format!(r#"{{"model_type": "qwen2", {BASE}}}"#)).unwrap();
        assert_eq!(none.rope_theta, 10_000.0);
        assert!(none.qkv_bias && !none.o_bias);
        let legacy_type = parse(&format!(
            r#"{{"model_type": "llama", {BASE}, "rope_scaling": {{"type": "linear", "factor": 2.0}}}}"#
        ))
        .unwrap();
        assert_eq!(
            legacy_type.rope_scaling,
            RopeScaling::Linear { factor: 2.0 }
        );
    }

    #[test]
    fn refuses_unimplemented_rope() {
        let e = parse(&format!(
            r#"{{"model_type": "llama", {BASE}, "rope_parameters": {{"rope_theta": 1.0, "rope_type": "yarn", "factor": 4.0}}}}"#
        ))
        .unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, ModelError::UnsupportedRope { .. }), "{msg}");
        assert!(
            msg.contains("yarn")
                && msg.contains("rope_parameters.rope_type")
                && msg.contains("dir/config.json"),
            "{msg}"
        );
        let e = parse(&format!(r#"{{"model_type": "llama", {BASE}, "rope_scaling": {{"rope_type": "dynamic", "factor": 2.0}}}}"#))
            .unwrap_err();
        assert!(e.to_string().contains("dynamic"), "{e}");
    }

    #[test]
    fn names_bad_fields() {
        let e = parse(&format!(
            r#"{{"model_type": "llama", {BASE}, "hidden_act": "gelu"}}"#
        ))
        .unwrap_err();
        assert!(e.to_string().contains("hidden_act"), "{e}");
        let e = parse(r#"{"model_type": "llama", "vocab_size": 64}"#).unwrap_err();
        assert!(
            e.to_string().contains("hidden_size") && e.to_string().contains("missing"),
            "{e}"
        );
        let e = parse(r#"{"model_type": "llama", "vocab_size": "many"}"#).unwrap_err();
        assert!(
            matches!(e, ModelError::Json { ref field, .. } if field == "vocab_size"),
            "{e}"
        );
        let e = parse(&format!(
            r#"{{"model_type": "llama", {BASE}, "num_key_value_heads": 3}}"#
        ));
        assert!(e.unwrap_err().to_string().contains("num_key_value_heads"));
        let e = parse(&format!(r#"{{"model_type": "mistral", {BASE}}}"#)).unwrap_err();
        assert!(
            matches!(e, ModelError::UnsupportedArchitecture { .. })
                && e.to_string().contains("mistral")
        );
        let e = parse(&format!(
            r#"{{"model_type": "qwen2", {BASE}, "use_sliding_window": true}}"#
        ))
        .unwrap_err();
        assert!(e.to_string().contains("use_sliding_window"), "{e}");
    }

    #[test]
    fn hf_json_round_trips() {
        let mut cfg = ModelConfig::llama(64, 32, 48, 2, 4, 2);
        cfg.rope_scaling = RopeScaling::Llama3 {
            factor: 8.0,
            low_freq_factor: 1.0,
            high_freq_factor: 4.0,
            original_max_position_embeddings: 16,
        };
        cfg.qkv_bias = true;
        cfg.o_bias = true;
        cfg.eos_token_ids = vec![2, 3];
        let text = serde_json::to_string(&cfg.to_hf_json()).unwrap();
        assert_eq!(parse(&text).unwrap(), cfg);
        let q = ModelConfig::qwen2(64, 32, 48, 2, 4, 1);
        assert_eq!(
            parse(&serde_json::to_string(&q.to_hf_json()).unwrap()).unwrap(),
            q
        );
    }
}
