//! `laco model logits` against the Hugging Face transformers reference: the fixtures'
//! expected logits were computed by transformers (scripts/make_model_fixtures.py).

use std::path::PathBuf;
use std::process::Command;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("crates/laco-model/tests/fixtures").join(name)
}

fn laco(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_laco")).args(args).output().expect("run laco")
}

fn rows(v: &serde_json::Value) -> Vec<Vec<f64>> {
    v["logits"]
        .as_array()
        .expect("logits array")
        .iter()
        .map(|r| r.as_array().expect("row").iter().map(|x| x.as_f64().expect("number")).collect())
        .collect()
}

#[test]
fn logits_json_matches_the_reference_implementation() {
    for name in ["llama-tiny", "qwen2-tiny", "llama3-rope-tiny"] {
        let dir = fixture(name);
        let expected: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("expected_logits.json")).unwrap()).unwrap();
        let tokens: Vec<String> = expected["tokens"].as_array().unwrap().iter().map(|t| t.to_string()).collect();
        let out = laco(&["model", "logits", "--model", dir.to_str().unwrap(), "--tokens", &tokens.join(","), "--json"]);
        assert!(out.status.success(), "{name}: {}", String::from_utf8_lossy(&out.stderr));
        let got: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
        let (got, want) = (rows(&got), rows(&expected));
        assert_eq!(got.len(), tokens.len(), "{name}: one row per position");
        let mut err = 0.0f64;
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(g.len(), w.len(), "{name}: vocabulary width");
            err = g.iter().zip(w).map(|(a, b)| (a - b).abs()).fold(err, f64::max);
        }
        println!("{name}: max |logit - transformers| = {err:.2e}");
        assert!(err < 1e-4, "{name}: max error {err}");
    }
}

#[test]
fn text_output_has_a_line_per_position() {
    let dir = fixture("llama-tiny");
    let out = laco(&["model", "logits", "--model", dir.to_str().unwrap(), "--tokens", "1, 5,9"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 3);
    assert!(lines[1].starts_with("position 1 (token 5): "));
}

#[test]
fn bad_inputs_are_named() {
    let dir = fixture("llama-tiny");
    let d = dir.to_str().unwrap();
    for (args, needle) in [
        (vec!["--model", d, "--tokens", "1,x"], "token 2 (\"x\")"),
        (vec!["--model", d, "--tokens", "1,100000"], "token id 100000 is out of the vocabulary"),
        (vec!["--model", "/nonexistent-model-dir", "--tokens", "1"], "/nonexistent-model-dir/config.json"),
    ] {
        let mut all = vec!["model", "logits"];
        all.extend(args);
        let out = laco(&all);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "stderr {err:?} lacks {needle:?}");
        assert!(!err.contains("panicked"), "{err}");
    }
}

#[test]
fn info_names_every_state_field_with_its_input_weight() {
    // The built-in model reads laco-world-v12: 34 position floats and 26 named ones.
    let out = laco(&["model", "info", "--inputs"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    let rows: Vec<(&str, f64)> = text
        .lines()
        .skip_while(|l| !l.starts_with("state token:"))
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .map(|l| {
            let (name, norm) = l.trim().rsplit_once(' ').expect("a name and a norm");
            (name.trim(), norm.parse().expect("a norm"))
        })
        .collect();
    assert_eq!(rows.len(), 27, "{text}");
    assert_eq!(rows[0].0, "position");
    assert!(rows.iter().any(|(n, _)| *n == "stop sign: served"));
    assert_eq!(rows.last().map(|r| r.0), Some("kerb walker: speed to pass it"));
    // A trained model reads every field of its own layout.
    assert!(rows.iter().all(|(_, w)| *w > 0.1), "{rows:?}");
    let groups: Vec<&str> = text.lines().skip_while(|l| !l.starts_with("observation token:")).skip(1).collect();
    // v12 as built writes the kerb fields into the last two description slots and leaves
    // v11's kerb floats at 0 (features.rs, module docs).
    assert_eq!(groups.len(), 7, "v12: point, rays, object, unused, description slots 1-4, kerb distance / slot 5, carriageway / slot 6: {text}");
    assert!(groups[3].contains("unused") && groups[3].ends_with("(2 floats)"), "{groups:?}");
    assert!(groups[4].contains("its slot in a description, 1-4") && groups[4].ends_with("(4 floats)"), "{groups:?}");
    assert!(groups[6].contains("on the carriageway; description slot 6") && groups[6].ends_with("(1 float)"), "{groups:?}");
}
