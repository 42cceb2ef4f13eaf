//! FNV-1a, 64 bits: a stable hash of names and configurations (run ids, route seeds,
//! per-sample choices) that does not change between Rust versions or platforms, unlike
//! `std`'s hasher.

const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const PRIME: u64 = 0x0100_0000_01b3;

/// FNV-1a over a sequence of words (each folded in whole: `h = (h ^ w) · prime`).
pub fn fnv1a<I: IntoIterator<Item = u64>>(words: I) -> u64 {
    words.into_iter().fold(OFFSET, |h, w| (h ^ w).wrapping_mul(PRIME))
}

/// FNV-1a over bytes (the usual definition).
pub fn fnv1a_bytes(bytes: &[u8]) -> u64 {
    fnv1a(bytes.iter().map(|&b| u64::from(b)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a_matches_the_published_test_vectors() {
        // From the FNV reference (Fowler, Noll, Vo): FNV-1a 64 of "", "a", "foobar".
        assert_eq!(fnv1a_bytes(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a_bytes(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a_bytes(b"foobar"), 0x8594_4171_f739_67e8);
    }
}
