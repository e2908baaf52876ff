//! The exact Euclidean distance transform of a binary mask in linear time (Felzenszwalb & Huttenlocher,
//! "Distance Transforms of Sampled Functions", 2012): the refiner's EDT input channel E(D) (paper
//! Sec. III-C), the distance from each pixel to the nearest sparse-depth measurement.

use crate::{DataError, Result};

/// Squared distance (in pixels²) from every pixel to the nearest `true` pixel of `mask` (row-major,
/// `width` x `height`); 0 on the mask, `f64::INFINITY` everywhere when the mask is empty.
///
/// Phase one is the exact distance along each column to the nearest mask pixel (a forward and a
/// backward sweep over the rows, cache-friendly); phase two the 1-D lower envelope of parabolas along
/// each row over those squared column distances (Felzenszwalb & Huttenlocher). O(W H); the values are
/// exact integers (sums of squared pixel offsets).
pub fn squared_distance_transform(mask: &[bool], width: u32, height: u32) -> Result<Vec<f64>> {
    let (w, h) = (width as usize, height as usize);
    if w == 0 || h == 0 || mask.len() != w * h {
        return Err(DataError::BufferSize { what: "EDT mask", width, height, expected: w * h, got: mask.len() });
    }
    let mut out = vec![0.0f64; w * h];
    for r in 0..h {
        for c in 0..w {
            let i = r * w + c;
            out[i] = if mask[i] { 0.0 } else if r > 0 { out[i - w] + 1.0 } else { f64::INFINITY };
        }
    }
    for r in (0..h.saturating_sub(1)).rev() {
        for c in 0..w {
            let i = r * w + c;
            out[i] = out[i].min(out[i + w] + 1.0);
        }
    }
    out.iter_mut().for_each(|g| *g *= *g);
    let mut scratch = Envelope::new(w);
    let mut result = vec![0.0; w];
    for r in 0..h {
        let row = &mut out[r * w..(r + 1) * w];
        scratch.transform(row, &mut result);
        row.copy_from_slice(&result);
    }
    Ok(out)
}

/// Euclidean distance (pixels) to the nearest `true` pixel; the square root of
/// [`squared_distance_transform`].
pub fn distance_transform(mask: &[bool], width: u32, height: u32) -> Result<Vec<f64>> {
    let mut d = squared_distance_transform(mask, width, height)?;
    d.iter_mut().for_each(|v| *v = v.sqrt());
    Ok(d)
}

/// Reusable buffers of the 1-D transform.
struct Envelope {
    v: Vec<usize>,
    z: Vec<f64>,
}

impl Envelope {
    fn new(n: usize) -> Self {
        Self { v: vec![0; n], z: vec![0.0; n + 1] }
    }

    /// d(q) = min_p (q - p)² + f(p) over the samples p with finite f.
    fn transform(&mut self, f: &[f64], d: &mut [f64]) {
        let n = f.len();
        let mut k: isize = -1;
        for q in 0..n {
            if !f[q].is_finite() {
                continue;
            }
            let fq = f[q] + (q * q) as f64;
            loop {
                if k < 0 {
                    k = 0;
                    self.v[0] = q;
                    self.z[0] = f64::NEG_INFINITY;
                    self.z[1] = f64::INFINITY;
                    break;
                }
                let p = self.v[k as usize];
                // Intersection of the parabolas rooted at p and q.
                let s = (fq - (f[p] + (p * p) as f64)) / (2.0 * (q as f64 - p as f64));
                if s <= self.z[k as usize] {
                    k -= 1;
                    continue;
                }
                k += 1;
                self.v[k as usize] = q;
                self.z[k as usize] = s;
                self.z[k as usize + 1] = f64::INFINITY;
                break;
            }
        }
        if k < 0 {
            d.iter_mut().for_each(|x| *x = f64::INFINITY);
            return;
        }
        let mut j = 0usize;
        for (q, out) in d.iter_mut().enumerate() {
            while self.z[j + 1] < q as f64 {
                j += 1;
            }
            let p = self.v[j];
            let dq = q as f64 - p as f64;
            *out = dq * dq + f[p];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn single_point_gives_exact_distances() {
        let (w, h) = (7u32, 5u32);
        let mut mask = vec![false; 35];
        mask[2 * 7 + 3] = true;
        let d = squared_distance_transform(&mask, w, h).unwrap();
        for r in 0..5i64 {
            for c in 0..7i64 {
                assert_eq!(d[(r * 7 + c) as usize], ((r - 2).pow(2) + (c - 3).pow(2)) as f64);
            }
        }
    }

    #[test]
    fn empty_mask_is_infinite_and_bad_length_is_an_error() {
        let d = distance_transform(&[false; 6], 3, 2).unwrap();
        assert!(d.iter().all(|v| v.is_infinite()));
        assert!(matches!(distance_transform(&[false; 5], 3, 2), Err(DataError::BufferSize { got: 5, .. })));
    }
}
