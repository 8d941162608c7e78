//! A stable hash for names and digests that must agree between processes, builds and
//! machines (the standard library's hasher may change between Rust releases).

/// FNV-1a 64 of the bytes (offset basis 0xCBF29CE484222325, prime 0x100000001B3).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xCBF2_9CE4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01B3)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_published_vectors() {
        // FNV-1a 64 test vectors (Fowler–Noll–Vo reference): "" and "a", "foobar".
        assert_eq!(fnv1a64(b""), 0xCBF2_9CE4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xAF63_DC4C_8601_EC8C);
        assert_eq!(fnv1a64(b"foobar"), 0x8594_4171_F739_67E8);
    }
}
