//! The `pixel` signal (VLA-Cache's static-patch test, DESIGN §5): per 14×14 patch, the cosine similarity of
//! the current preprocessed 224×224 view against the previous chunk's, computed on the u8 RGB values
//! flattened to f32 (`a·b / (‖a‖‖b‖ + 1e-8)`). A live signal: it needs no attention.

/// Per-patch cosine similarity of two (h, w, 3) u8 images; patches in raster order.
/// Returns `None` if the shapes differ or `patch` does not divide them.
pub fn patch_cosine(cur: &[u8], prev: &[u8], h: usize, w: usize, patch: usize) -> Option<Vec<f32>> {
    if cur.len() != h * w * 3
        || prev.len() != cur.len()
        || patch == 0
        || !h.is_multiple_of(patch)
        || !w.is_multiple_of(patch)
    {
        return None;
    }
    let (gh, gw) = (h / patch, w / patch);
    let mut out = Vec::with_capacity(gh * gw);
    // The sums in integers: each product is ≤ 255², a patch's sum ≤ patch²·3·255² (38 M at 14 × 14, far below
    // 2⁵³), so they are exactly the f64 sums of the formula, at a fraction of the time on the serve path.
    for py in 0..gh {
        for px in 0..gw {
            let (mut ab, mut aa, mut bb) = (0u64, 0u64, 0u64);
            for y in py * patch..(py + 1) * patch {
                let row = (y * w + px * patch) * 3;
                let (c, p) = (&cur[row..row + patch * 3], &prev[row..row + patch * 3]);
                // u32 sums over at most 16384 values (≤ 16384·255² < 2³²), vectorised; u64 across them.
                for (c, p) in c.chunks(16384).zip(p.chunks(16384)) {
                    let (mut sab, mut saa, mut sbb) = (0u32, 0u32, 0u32);
                    for (&a, &b) in c.iter().zip(p) {
                        let (a, b) = (a as u32, b as u32);
                        sab += a * b;
                        saa += a * a;
                        sbb += b * b;
                    }
                    ab += sab as u64;
                    aa += saa as u64;
                    bb += sbb as u64;
                }
            }
            let (ab, aa, bb) = (ab as f64, aa as f64, bb as f64);
            out.push((ab / (aa.sqrt() * bb.sqrt() + 1e-8)) as f32);
        }
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_frames_are_static_and_changes_are_local() {
        let (h, w) = (28, 28);
        let a: Vec<u8> = (0..h * w * 3).map(|i| (i * 7 % 251) as u8 + 1).collect();
        let mut b = a.clone();
        let s = patch_cosine(&a, &b, h, w, 14).unwrap();
        assert!(s.iter().all(|&c| (c - 1.0).abs() < 1e-6));
        // change only patch (1, 0): rows 14..28, cols 0..14
        for y in 14..28 {
            for x in 0..14 {
                let i = (y * w + x) * 3;
                b[i] = 255 - b[i];
            }
        }
        let s = patch_cosine(&a, &b, h, w, 14).unwrap();
        assert!((s[0] - 1.0).abs() < 1e-6 && (s[1] - 1.0).abs() < 1e-6 && (s[3] - 1.0).abs() < 1e-6);
        assert!(s[2] < 0.99);
    }

    /// The integer sums give the bits of the formula summed in f64, as before (a random pair and the extremes).
    #[test]
    fn integer_sums_match_the_f64_formula() {
        let reference = |cur: &[u8], prev: &[u8], h: usize, w: usize, patch: usize| -> Vec<f32> {
            let mut out = Vec::new();
            for py in 0..h / patch {
                for px in 0..w / patch {
                    let (mut ab, mut aa, mut bb) = (0.0f64, 0.0f64, 0.0f64);
                    for y in py * patch..(py + 1) * patch {
                        for i in (y * w + px * patch) * 3..(y * w + (px + 1) * patch) * 3 {
                            let (a, b) = (cur[i] as f64, prev[i] as f64);
                            ab += a * b;
                            aa += a * a;
                            bb += b * b;
                        }
                    }
                    out.push((ab / (aa.sqrt() * bb.sqrt() + 1e-8)) as f32);
                }
            }
            out
        };
        let (h, w) = (56, 42);
        let mut seed = 0x9e37_79b9u32;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 17;
            seed ^= seed << 5;
            (seed >> 24) as u8
        };
        let a: Vec<u8> = (0..h * w * 3).map(|_| next()).collect();
        let b: Vec<u8> = (0..h * w * 3).map(|_| next()).collect();
        let white = vec![255u8; h * w * 3];
        let black = vec![0u8; h * w * 3];
        for (x, y) in [(&a, &b), (&white, &a), (&white, &white), (&black, &a), (&black, &black)] {
            for patch in [7, 14] {
                let got: Vec<u32> = patch_cosine(x, y, h, w, patch).unwrap().iter().map(|v| v.to_bits()).collect();
                let want: Vec<u32> = reference(x, y, h, w, patch).iter().map(|v| v.to_bits()).collect();
                assert_eq!(got, want, "patch {patch}");
            }
        }
    }

    #[test]
    fn mismatched_shapes_are_refused() {
        assert!(patch_cosine(&[0; 12], &[0; 9], 2, 2, 1).is_none());
        assert!(patch_cosine(&[0; 27], &[0; 27], 3, 3, 2).is_none());
    }
}
