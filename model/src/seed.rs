//! Seeds derived from seeds: one run seed fans out into independent,
//! reproducible streams (per obstacle count, per episode, per environment).

/// One round of SplitMix64: a bijective, well-mixed map of 64-bit words.
pub fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A seed derived from `base` and a path of indices, e.g.
/// `derive(seed, &[obstacles, episode])`. Different paths give unrelated seeds.
pub fn derive(base: u64, path: &[u64]) -> u64 {
    path.iter()
        .fold(splitmix64(base), |acc, &k| splitmix64(acc ^ splitmix64(k)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    #[test]
    fn derived_seeds_are_distinct_and_stable() {
        let mut seen = HashSet::new();
        for n in 1..=16u64 {
            for e in 0..200u64 {
                assert!(seen.insert(derive(7, &[n, e])));
            }
        }
        assert_eq!(derive(7, &[3, 4]), derive(7, &[3, 4]));
        assert_ne!(derive(7, &[3, 4]), derive(7, &[4, 3]));
        assert_ne!(derive(7, &[3, 4]), derive(8, &[3, 4]));
    }
}
