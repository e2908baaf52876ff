//! The distance transform against brute force on random masks.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use terramesh_data::{distance_transform, squared_distance_transform};

fn brute_force(mask: &[bool], w: usize, h: usize) -> Vec<f64> {
    let on: Vec<(i64, i64)> = (0..w * h).filter(|&i| mask[i]).map(|i| ((i / w) as i64, (i % w) as i64)).collect();
    (0..w * h)
        .map(|i| {
            let (r, c) = ((i / w) as i64, (i % w) as i64);
            on.iter().map(|&(a, b)| ((a - r).pow(2) + (b - c).pow(2)) as f64).fold(f64::INFINITY, f64::min)
        })
        .collect()
}

#[test]
fn squared_edt_equals_brute_force_on_random_masks() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for trial in 0..60 {
        let (w, h) = (rng.random_range(1..40usize), rng.random_range(1..40usize));
        // Densities from a single point to half the pixels, and some empty masks.
        let density = [0.0, 0.002, 0.02, 0.1, 0.5][trial % 5];
        let mut mask: Vec<bool> = (0..w * h).map(|_| rng.random_bool(density)).collect();
        if trial % 7 == 3 {
            mask.iter_mut().for_each(|m| *m = false);
            mask[rng.random_range(0..w * h)] = true;
        }
        let fast = squared_distance_transform(&mask, w as u32, h as u32).unwrap();
        let slow = brute_force(&mask, w, h);
        assert_eq!(fast, slow, "trial {trial}: {w} x {h}, density {density}");
        let d = distance_transform(&mask, w as u32, h as u32).unwrap();
        for (a, b) in d.iter().zip(&slow) {
            assert!(a == &b.sqrt());
        }
    }
}

#[test]
fn edt_of_a_sparse_depth_image() {
    // 1000 measurements in a 512 x 512 image, as the refiner's EDT input channel sees them.
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let (w, h) = (512usize, 512usize);
    let mut mask = vec![false; w * h];
    for _ in 0..1000 {
        mask[rng.random_range(0..w * h)] = true;
    }
    let fast = squared_distance_transform(&mask, w as u32, h as u32).unwrap();
    // Brute force on a sample of pixels (the full image would take seconds).
    let on: Vec<(i64, i64)> = (0..w * h).filter(|&i| mask[i]).map(|i| ((i / w) as i64, (i % w) as i64)).collect();
    for _ in 0..500 {
        let i = rng.random_range(0..w * h);
        let (r, c) = ((i / w) as i64, (i % w) as i64);
        let expect = on.iter().map(|&(a, b)| ((a - r).pow(2) + (b - c).pow(2)) as f64).fold(f64::INFINITY, f64::min);
        assert_eq!(fast[i], expect);
    }
}
