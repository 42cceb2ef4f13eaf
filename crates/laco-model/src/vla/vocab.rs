//! A word-level vocabulary: fixed special tokens first, then the words the project's
//! templates use (instructions, scene descriptions). Text is split on whitespace; an
//! unknown word becomes `<unk>`.

use std::collections::HashMap;

/// Special tokens, in id order.
pub const SPECIALS: [&str; 13] = [
    "<pad>", "<bos>", "<eos>", "<unk>", "<obs>", "<state>", "<route>", "<inst>", "<ctx>",
    "<agent>", "<desc>", "<act>", "<vis>",
];

/// Ids of the special tokens.
pub mod special {
    pub const PAD: u32 = 0;
    pub const BOS: u32 = 1;
    pub const EOS: u32 = 2;
    pub const UNK: u32 = 3;
    pub const OBS: u32 = 4;
    pub const STATE: u32 = 5;
    pub const ROUTE: u32 = 6;
    pub const INST: u32 = 7;
    pub const CTX: u32 = 8;
    pub const AGENT: u32 = 9;
    pub const DESC: u32 = 10;
    pub const ACT: u32 = 11;
    /// Marks visual tokens received from another vehicle (the visual baseline).
    pub const VIS: u32 = 12;
}

/// Word ↔ id.
#[derive(Clone, Debug, PartialEq)]
pub struct Vocab {
    words: Vec<String>,
    index: HashMap<String, u32>,
}

impl Vocab {
    /// The specials followed by `words` (duplicates and specials among them are dropped,
    /// order kept). Fails on a word with whitespace or an empty word.
    pub fn new<S: AsRef<str>>(words: &[S]) -> Result<Vocab, crate::ModelError> {
        Self::build(words).map_err(crate::ModelError::Input)
    }

    fn build<S: AsRef<str>>(words: &[S]) -> Result<Vocab, String> {
        let mut all: Vec<String> = SPECIALS.iter().map(|s| s.to_string()).collect();
        let mut index: HashMap<String, u32> =
            all.iter().enumerate().map(|(i, w)| (w.clone(), i as u32)).collect();
        for (i, w) in words.iter().enumerate() {
            let w = w.as_ref();
            if w.is_empty() || w.chars().any(char::is_whitespace) {
                return Err(format!("vocabulary word {i} ({w:?}) is empty or contains whitespace"));
            }
            if !index.contains_key(w) {
                index.insert(w.to_string(), all.len() as u32);
                all.push(w.to_string());
            }
        }
        Ok(Vocab { words: all, index })
    }

    pub fn len(&self) -> usize {
        self.words.len()
    }

    pub fn is_empty(&self) -> bool {
        self.words.is_empty()
    }

    /// The non-special words, in id order (what a config stores).
    pub fn words(&self) -> &[String] {
        &self.words[SPECIALS.len()..]
    }

    pub fn id(&self, word: &str) -> Option<u32> {
        self.index.get(word).copied()
    }

    pub fn word(&self, id: u32) -> Option<&str> {
        self.words.get(id as usize).map(String::as_str)
    }

    /// Whitespace-separated words to ids (unknown words → `<unk>`).
    pub fn encode(&self, text: &str) -> Vec<u32> {
        text.split_whitespace().map(|w| self.id(w).unwrap_or(special::UNK)).collect()
    }

    /// Ids to text, stopping at `<eos>`; out-of-range ids read as `<unk>`.
    pub fn decode(&self, ids: &[u32]) -> String {
        ids.iter()
            .take_while(|&&t| t != special::EOS)
            .map(|&t| self.word(t).unwrap_or("<unk>"))
            .collect::<Vec<_>>()
            .join(" ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_specials() {
        let v = Vocab::new(&["vehicle", "ahead", "vehicle", "<act>"]).unwrap();
        assert_eq!(v.len(), SPECIALS.len() + 2);
        assert_eq!(v.id("<act>"), Some(special::ACT));
        assert_eq!(v.words(), &["vehicle".to_string(), "ahead".to_string()]);
        let ids = v.encode("vehicle  ahead zebra");
        assert_eq!(ids, vec![13, 14, special::UNK]);
        assert_eq!(v.decode(&[13, 14, special::EOS, 13]), "vehicle ahead");
        assert_eq!(v.decode(&[999]), "<unk>");
        assert!(Vocab::new(&["two words"]).is_err());
        assert!(Vocab::new(&[""]).is_err());
        assert_eq!(SPECIALS[special::VIS as usize], "<vis>");
        assert_eq!(SPECIALS[special::DESC as usize], "<desc>");
    }
}
