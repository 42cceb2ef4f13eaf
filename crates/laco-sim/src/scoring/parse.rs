//! Reading episode summaries from JSON with errors that name file, episode and field.
//!
//! The text is first parsed to a `serde_json::Value` (syntax errors keep serde_json's
//! line and column), then each episode is checked field by field so that the error
//! names the exact path, then deserialised with the derived [`Deserialize`] impl
//! (the single source of truth for the format) and finally validated.

use serde_json::{Map, Value};

use super::error::ScoreError;
use super::summary::{
    COUNT_EXPECTED, EpisodeSummary, InfractionKind, RawNumber, SUMMARY_FIELDS, Termination,
    count_from_number,
};

/// Parses JSON `text` holding one summary object or an array of them, and validates
/// each. `source` (usually the file name) starts every error message; errors inside
/// an array also name the 0-based episode index, e.g.
/// `runs.json: episode 2: field "infractions.red_light": expected a non-negative integer, got -1`.
/// An empty array gives an empty vector; a leading UTF-8 byte-order mark is ignored.
/// Never panics.
pub fn parse_summaries(text: &str, source: &str) -> Result<Vec<EpisodeSummary>, ScoreError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let value: Value = serde_json::from_str(text).map_err(|e| json_error(&e, source))?;
    let at = |episode: Option<usize>, inner: ScoreError| ScoreError::At {
        file: source.to_owned(),
        episode,
        inner: Box::new(inner),
    };
    match value {
        Value::Array(items) => items
            .into_iter()
            .enumerate()
            .map(|(i, item)| summary_from_value(item).map_err(|e| at(Some(i), e)))
            .collect(),
        Value::Object(_) => Ok(vec![summary_from_value(value).map_err(|e| at(None, e))?]),
        other => Err(at(
            None,
            ScoreError::Shape {
                expected: "a summary object or an array of summary objects",
                got: describe(&other),
            },
        )),
    }
}

/// One episode: shape check with precise paths, serde deserialisation, validation.
fn summary_from_value(value: Value) -> Result<EpisodeSummary, ScoreError> {
    let Value::Object(map) = &value else {
        return Err(ScoreError::Shape {
            expected: "a summary object",
            got: describe(&value),
        });
    };
    check_fields(map)?;
    // The checks above cover every way the derived impl can fail; should they ever
    // disagree, the serde message is still reported rather than a panic.
    let summary: EpisodeSummary = serde_json::from_value(value).map_err(|e| ScoreError::Shape {
        expected: "a valid episode summary",
        got: e.to_string(),
    })?;
    summary.validate()?;
    Ok(summary)
}

/// Checks keys and value types of a summary object, naming the offending field.
fn check_fields(map: &Map<String, Value>) -> Result<(), ScoreError> {
    for key in map.keys() {
        if !SUMMARY_FIELDS.contains(&key.as_str()) {
            return Err(ScoreError::field(
                key.as_str(),
                format!(
                    "unknown field; expected one of {}",
                    SUMMARY_FIELDS.join(", ")
                ),
            ));
        }
    }
    for name in ["route_length_m", "traversed_m", "distance_to_target_m"] {
        match map.get(name) {
            None => return Err(ScoreError::field(name, "missing (required number)")),
            Some(v) => expect_number(name, v)?,
        }
    }
    match map.get("termination") {
        None => {
            return Err(ScoreError::field(
                "termination",
                "missing (required string)",
            ));
        }
        Some(Value::String(s)) if Termination::from_key(s).is_some() => {}
        Some(v) => {
            let names: Vec<String> = Termination::ALL
                .iter()
                .map(|t| format!("\"{t}\""))
                .collect();
            return Err(ScoreError::field(
                "termination",
                format!("expected one of {}, got {}", names.join(", "), describe(v)),
            ));
        }
    }
    if let Some(v) = map.get("infractions") {
        check_infractions(v)?;
    }
    if let Some(v) = map.get("outside_route_lanes_pct") {
        expect_number("outside_route_lanes_pct", v)?;
    }
    if let Some(v) = map.get("min_speed_ratios") {
        let Value::Array(items) = v else {
            return Err(ScoreError::field(
                "min_speed_ratios",
                format!("expected an array of numbers, got {}", describe(v)),
            ));
        };
        for (i, item) in items.iter().enumerate() {
            expect_number(&format!("min_speed_ratios[{i}]"), item)?;
        }
    }
    Ok(())
}

fn check_infractions(v: &Value) -> Result<(), ScoreError> {
    let Value::Object(map) = v else {
        return Err(ScoreError::field(
            "infractions",
            format!(
                "expected an object of infraction counts, got {}",
                describe(v)
            ),
        ));
    };
    for (key, count) in map {
        let field = format!("infractions.{key}");
        if InfractionKind::from_key(key).is_none() {
            let keys: Vec<&str> = InfractionKind::ALL.iter().map(|k| k.key()).collect();
            return Err(ScoreError::field(
                field,
                format!(
                    "unknown infraction kind; expected one of {}",
                    keys.join(", ")
                ),
            ));
        }
        let raw = match count {
            Value::Number(n) => match (n.as_u64(), n.as_i64(), n.as_f64()) {
                (Some(u), _, _) => RawNumber::Unsigned(u),
                (None, Some(i), _) => RawNumber::Signed(i),
                (None, None, Some(f)) => RawNumber::Float(f),
                (None, None, None) => {
                    return Err(ScoreError::field(
                        field,
                        format!("{COUNT_EXPECTED}, got {n}"),
                    ));
                }
            },
            other => {
                return Err(ScoreError::field(
                    field,
                    format!("{COUNT_EXPECTED}, got {}", describe(other)),
                ));
            }
        };
        count_from_number(raw).map_err(|reason| ScoreError::field(field, reason))?;
    }
    Ok(())
}

fn expect_number(field: &str, v: &Value) -> Result<(), ScoreError> {
    if v.is_number() {
        Ok(())
    } else {
        Err(ScoreError::field(
            field,
            format!("expected a number, got {}", describe(v)),
        ))
    }
}

/// A short description of a JSON value for error messages.
fn describe(v: &Value) -> String {
    match v {
        Value::Null => "null".to_owned(),
        Value::Bool(b) => b.to_string(),
        Value::Number(n) => n.to_string(),
        Value::String(s) => {
            const MAX: usize = 40;
            if s.chars().count() > MAX {
                let head: String = s.chars().take(MAX).collect();
                format!("the string {:?}...", head)
            } else {
                format!("the string {s:?}")
            }
        }
        Value::Array(_) => "an array".to_owned(),
        Value::Object(_) => "an object".to_owned(),
    }
}

/// A serde_json syntax (or data) error as a [`ScoreError::Json`], without the
/// " at line L column C" suffix serde_json appends to its message.
fn json_error(e: &serde_json::Error, source: &str) -> ScoreError {
    let full = e.to_string();
    let suffix = format!(" at line {} column {}", e.line(), e.column());
    let reason = full.strip_suffix(&suffix).unwrap_or(&full).to_owned();
    ScoreError::Json {
        file: source.to_owned(),
        line: e.line(),
        column: e.column(),
        reason,
    }
}
