//! How vehicles collaborate: the communication modes (`laco run --comm`).

/// How vehicles collaborate (`laco run --comm`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
#[repr(u16)]
pub enum CommMode {
    /// Ego only: nothing is sent.
    Noncollab = 0,
    /// Late fusion: the objects the sender's sensor detects.
    Perception = 1,
    /// Token ids of a generated reasoning text.
    Language = 2,
    /// The sender's projected visual tokens.
    Visual = 3,
    /// Full prefill and latent KV, all layers.
    NaiveKv = 4,
    /// ILD latent trace + CHSA-selected prefill KV of the first L_comm layers.
    Laco = 5,
}

impl CommMode {
    pub const ALL: [CommMode; 6] =
        [CommMode::Noncollab, CommMode::Perception, CommMode::Language, CommMode::Visual, CommMode::NaiveKv, CommMode::Laco];

    pub fn from_u16(v: u16) -> Option<CommMode> {
        Self::ALL.into_iter().find(|m| *m as u16 == v)
    }

    pub fn name(self) -> &'static str {
        match self {
            CommMode::Noncollab => "noncollab",
            CommMode::Perception => "perception",
            CommMode::Language => "language",
            CommMode::Visual => "visual",
            CommMode::NaiveKv => "naive-kv",
            CommMode::Laco => "laco",
        }
    }

    /// Whether this mode exchanges the driving model's payloads (language, visual tokens,
    /// KV caches): its vehicles must be driven by the model, and its options
    /// ([`crate::options::CommOptions`]) apply.
    pub fn uses_model(self) -> bool {
        matches!(self, CommMode::Language | CommMode::Visual | CommMode::NaiveKv | CommMode::Laco)
    }
}

impl std::str::FromStr for CommMode {
    type Err = crate::ProtoError;
    fn from_str(s: &str) -> Result<Self, crate::ProtoError> {
        Self::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Self::ALL.iter().map(|m| m.name()).collect();
            crate::ProtoError::Invalid(format!("unknown communication mode `{s}` (one of {})", names.join(", ")))
        })
    }
}

impl std::fmt::Display for CommMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_round_trip_through_names() {
        for m in CommMode::ALL {
            assert_eq!(m.name().parse::<CommMode>(), Ok(m));
            assert_eq!(CommMode::from_u16(m as u16), Some(m));
        }
        assert!("telepathy".parse::<CommMode>().unwrap_err().to_string().contains("naive-kv"));
    }
}
