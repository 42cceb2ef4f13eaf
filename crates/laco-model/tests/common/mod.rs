//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

use laco_model::candle_core::{DType, Tensor};

pub const FIXTURES: [&str; 3] = ["llama-tiny", "qwen2-tiny", "llama3-rope-tiny"];

pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// `expected_logits.json` of a fixture (made by scripts/make_model_fixtures.py).
pub struct Expected {
    pub tokens: Vec<u32>,
    pub logits: Vec<Vec<f32>>,
    pub greedy_prompt: Vec<u32>,
    pub greedy_max_new: usize,
    pub greedy_generated: Vec<u32>,
}

pub fn expected(name: &str) -> Expected {
    let text = std::fs::read_to_string(fixture(name).join("expected_logits.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let ids = |v: &serde_json::Value| -> Vec<u32> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|t| t.as_u64().unwrap() as u32)
            .collect()
    };
    Expected {
        tokens: ids(&v["tokens"]),
        logits: v["logits"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| {
                r.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap() as f32)
                    .collect()
            })
            .collect(),
        greedy_prompt: ids(&v["greedy"]["prompt"]),
        greedy_max_new: v["greedy"]["max_new"].as_u64().unwrap() as usize,
        greedy_generated: ids(&v["greedy"]["generated"]),
    }
}

pub fn to_vec(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    to_vec(a)
        .iter()
        .zip(to_vec(b))
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Exact equality of values (bit for bit, as f32).
pub fn bit_identical(a: &Tensor, b: &Tensor) -> bool {
    a.dims() == b.dims()
        && to_vec(a)
            .iter()
            .zip(to_vec(b))
            .all(|(x, y)| x.to_bits() == y.to_bits())
}
