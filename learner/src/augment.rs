//! DrQ's image augmentation (Kostrikov et al. 2021): every training picture shifted by a
//! random whole number of pixels in each direction, its edge pixels repeated to fill in
//! (pad by `pad` with replication, then a random crop back to the original size).

use proto::nets::EncoderSpec;
use rand::Rng;
use rayon::prelude::*;

use crate::rng::Rng64;

/// Shifts each of the `batch` images in `images` (channels first) in place: one draw of
/// `(dy, dx)` in `[-pad, pad]²` per image, shared by its channels.
pub fn random_shift(images: &mut [f32], spec: &EncoderSpec, batch: usize, pad: usize, rng: &mut Rng64) {
    let (c, h, w) = (spec.channels, spec.height, spec.width);
    // The draws in image order, then the images in parallel: the same shifts for any thread count.
    let shifts: Vec<(isize, isize)> = (0..batch)
        .map(|_| {
            let dy = rng.random_range(0..=2 * pad) as isize - pad as isize;
            (dy, rng.random_range(0..=2 * pad) as isize - pad as isize)
        })
        .collect();
    images.par_chunks_exact_mut(c * h * w).zip(shifts).for_each(|(img, (dy, dx))| {
        if dy == 0 && dx == 0 {
            return;
        }
        let src = img.to_vec();
        let clamp = |v: isize, n: usize| v.clamp(0, n as isize - 1) as usize;
        for ch in 0..c {
            let plane = &src[ch * h * w..(ch + 1) * h * w];
            let out = &mut img[ch * h * w..(ch + 1) * h * w];
            // Each row: the columns that land inside the picture are one copy, the rest repeat
            // the edge (a clamp per pixel was a few per cent of a small encoder's update).
            let (lo, hi) = (clamp(-dx, w + 1).min(w), clamp(w as isize - dx, w + 1).min(w));
            for y in 0..h {
                let row = &plane[clamp(y as isize + dy, h) * w..][..w];
                let dst = &mut out[y * w..(y + 1) * w];
                if lo < hi {
                    let from = (lo as isize + dx) as usize;
                    dst[lo..hi].copy_from_slice(&row[from..from + hi - lo]);
                }
                dst[..lo].fill(row[0]);
                dst[hi..].fill(row[w - 1]);
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::stream;

    #[test]
    fn a_shift_moves_the_picture_and_repeats_its_edge() {
        let spec = EncoderSpec { channels: 2, height: 5, width: 6, filters: 1, layers: 1, strided: 1, features: 1 };
        let n = 2 * 5 * 6;
        let original: Vec<f32> = (0..n).map(|i| i as f32).collect();
        let mut rng = stream(1, 1);
        let mut seen_shift = false;
        for _ in 0..20 {
            let mut img = original.clone();
            let mut twin = rng.clone();
            random_shift(&mut img, &spec, 1, 2, &mut rng);
            let dy = twin.random_range(0..=4) as isize - 2;
            let dx = twin.random_range(0..=4) as isize - 2;
            for ch in 0..2 {
                for y in 0..5 {
                    for x in 0..6 {
                        let sy = (y as isize + dy).clamp(0, 4) as usize;
                        let sx = (x as isize + dx).clamp(0, 5) as usize;
                        assert_eq!(img[ch * 30 + y * 6 + x], original[ch * 30 + sy * 6 + sx], "dy {dy} dx {dx}");
                    }
                }
            }
            seen_shift |= (dy, dx) != (0, 0);
            // Values are moved, never invented.
            assert!(img.iter().all(|v| original.contains(v)));
        }
        assert!(seen_shift);
    }
}
