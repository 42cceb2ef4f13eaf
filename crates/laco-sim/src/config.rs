//! Reading TOML configuration with errors that name the file, line and field.
//!
//! Every configuration file of the project (maps, route suites, scenarios, and
//! later channel and fault profiles) goes through [`ConfigDoc`], so a user who
//! mistypes a value is told `file:line:column: field `a.b[2]`: what is wrong`.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

/// A configuration error located in its file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConfigError {
    pub file: String,
    pub line: Option<usize>,
    pub column: Option<usize>,
    /// Dotted path of the offending field, e.g. `route[3].turns[1]` (empty for the whole file).
    pub field: String,
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file)?;
        if let Some(line) = self.line {
            write!(f, ":{line}")?;
            if let Some(col) = self.column {
                write!(f, ":{col}")?;
            }
        }
        if self.field.is_empty() {
            write!(f, ": {}", self.message)
        } else {
            write!(f, ": field `{}`: {}", self.field, self.message)
        }
    }
}

impl std::error::Error for ConfigError {}

/// The text of one configuration file, kept so later (semantic) errors can be located too.
#[derive(Clone, Debug)]
pub struct ConfigDoc {
    name: String,
    path: Option<PathBuf>,
    text: String,
}

impl ConfigDoc {
    /// Reads a file; an unreadable file is a [`ConfigError`] naming it.
    pub fn read(path: &Path) -> Result<Self, ConfigError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            file: name.clone(),
            line: None,
            column: None,
            field: String::new(),
            message: format!("cannot read: {e}"),
        })?;
        Ok(Self { name, path: Some(path.to_path_buf()), text })
    }

    /// A document from text held in memory (built-in defaults, tests).
    pub fn from_text(name: impl Into<String>, text: impl Into<String>) -> Self {
        Self { name: name.into(), path: None, text: text.into() }
    }

    pub fn name(&self) -> &str {
        &self.name
    }
    pub fn path(&self) -> Option<&Path> {
        self.path.as_deref()
    }
    pub fn text(&self) -> &str {
        &self.text
    }

    /// Deserialises the whole document, naming the failing field and its position.
    pub fn parse<T: DeserializeOwned>(&self) -> Result<T, ConfigError> {
        let de = toml::de::Deserializer::parse(&self.text).map_err(|e| self.located(&e, String::new()))?;
        serde_path_to_error::deserialize(de).map_err(|e| {
            let field = format_path(e.path());
            self.located(e.inner(), field)
        })
    }

    fn located(&self, e: &toml::de::Error, field: String) -> ConfigError {
        let (line, column) = match e.span() {
            Some(span) => {
                let (l, c) = line_col(&self.text, span.start);
                (Some(l), Some(c))
            }
            None => (None, None),
        };
        // Fall back to locating the field by its path when the parser gave no span.
        let (line, column) = if line.is_none() && !field.is_empty() {
            match self.locate(&field) {
                Some((l, c)) => (Some(l), Some(c)),
                None => (None, None),
            }
        } else {
            (line, column)
        };
        ConfigError { file: self.name.clone(), line, column, field, message: e.message().trim().to_string() }
    }

    /// An error about a field found valid by the parser but wrong in meaning.
    pub fn error(&self, field: impl Into<String>, message: impl Into<String>) -> ConfigError {
        let field = field.into();
        let (line, column) = match self.locate(&field) {
            Some((l, c)) => (Some(l), Some(c)),
            None => (None, None),
        };
        ConfigError { file: self.name.clone(), line, column, field, message: message.into() }
    }

    /// Line and column (1-based) of the value at a dotted path such as `route[3].turns[1]`.
    /// Falls back to the closest enclosing field that exists.
    pub fn locate(&self, field: &str) -> Option<(usize, usize)> {
        let doc = toml::de::DeTable::parse(&self.text).ok()?;
        let segs = parse_path(field);
        let mut best = None;
        let mut table = Some(doc.get_ref());
        let mut value: Option<&toml::Spanned<toml::de::DeValue<'_>>> = None;
        for seg in segs {
            let next = match (seg, table, value) {
                (Seg::Key(k), Some(t), _) => t.get(k),
                (Seg::Key(k), None, Some(v)) => v.get_ref().as_table().and_then(|t| t.get(k)),
                (Seg::Index(i), _, Some(v)) => v.get_ref().as_array().and_then(|a| a.get(i)),
                _ => None,
            };
            match next {
                Some(v) => {
                    best = Some(v.span().start);
                    value = Some(v);
                    table = None;
                }
                None => break,
            }
        }
        best.map(|pos| line_col(&self.text, pos))
    }
}

enum Seg<'a> {
    Key(&'a str),
    Index(usize),
}

fn parse_path(field: &str) -> Vec<Seg<'_>> {
    let mut out = Vec::new();
    for part in field.split('.') {
        let (key, rest) = match part.find('[') {
            Some(i) => (&part[..i], &part[i..]),
            None => (part, ""),
        };
        if !key.is_empty() {
            out.push(Seg::Key(key));
        }
        for idx in rest.split('[').filter(|s| !s.is_empty()) {
            if let Ok(i) = idx.trim_end_matches(']').parse() {
                out.push(Seg::Index(i));
            }
        }
    }
    out
}

fn format_path(path: &serde_path_to_error::Path) -> String {
    use serde_path_to_error::Segment;
    let mut out = String::new();
    for seg in path.iter() {
        match seg {
            Segment::Seq { index } => out.push_str(&format!("[{index}]")),
            Segment::Map { key } => {
                if !out.is_empty() {
                    out.push('.');
                }
                out.push_str(key);
            }
            Segment::Enum { variant } => {
                if !out.is_empty() {
                    out.push('.');
                }
                out.push_str(variant);
            }
            Segment::Unknown => {}
        }
    }
    out
}

fn line_col(text: &str, pos: usize) -> (usize, usize) {
    let pos = pos.min(text.len());
    let before = &text[..pos];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Inner {
        speed: f64,
    }
    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Doc {
        name: String,
        item: Vec<Inner>,
    }

    #[test]
    fn type_error_names_line_and_field() {
        let doc = ConfigDoc::from_text("x.toml", "name = \"a\"\n\n[[item]]\nspeed = 1.0\n[[item]]\nspeed = \"fast\"\n");
        let err = doc.parse::<Doc>().unwrap_err();
        assert_eq!(err.field, "item[1].speed");
        assert_eq!(err.line, Some(6));
        assert!(err.to_string().starts_with("x.toml:6:"), "{err}");
    }

    #[test]
    fn unknown_field_is_named() {
        let doc = ConfigDoc::from_text("x.toml", "name = \"a\"\nitem = []\nspede = 3\n");
        let err = doc.parse::<Doc>().unwrap_err();
        assert!(err.message.contains("spede"), "{err}");
        assert_eq!(err.line, Some(3));
    }

    #[test]
    fn syntax_error_has_a_line() {
        let doc = ConfigDoc::from_text("x.toml", "name = \"a\"\nitem = [\n");
        let err = doc.parse::<Doc>().unwrap_err();
        assert!(err.line.is_some(), "{err}");
    }

    #[test]
    fn semantic_errors_are_located() {
        let doc = ConfigDoc::from_text("x.toml", "name = \"a\"\n[[item]]\nspeed = 1.0\n[[item]]\nspeed = -3.0\n");
        let err = doc.error("item[1].speed", "must be positive");
        assert_eq!(err.line, Some(5));
        assert_eq!(err.to_string(), "x.toml:5:9: field `item[1].speed`: must be positive");
    }
}
