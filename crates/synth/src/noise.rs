//! Seeded procedural noise: integer hashing, value and gradient noise, fractal sums, cellular noise.
//!
//! Everything is a pure function of (seed, position), so any point of a world can be evaluated in any
//! order, on any thread, with the same result (the generator's determinism rests on this).

use terramesh_mesh::glam::{DVec2, DVec3};

/// Mixes a 64-bit value (SplitMix64 finaliser): consecutive inputs give unrelated outputs.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of a seed and up to three integer coordinates: one multiply per coordinate, then one
/// [`mix64`] round (texture noise evaluates millions of these per image).
#[inline]
pub fn hash3(seed: u64, x: i64, y: i64, z: i64) -> u64 {
    mix64(
        seed ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
            ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9),
    )
}

/// A uniform number in [0, 1) from a hash.
#[inline]
pub fn unit(h: u64) -> f64 {
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Derives an independent seed for a named sub-stream (e.g. one per sequence or per material).
pub fn derive_seed(seed: u64, stream: u64) -> u64 {
    mix64(mix64(seed) ^ mix64(stream.wrapping_mul(0xA24B_AED4_963E_E407)))
}

#[inline]
fn quintic(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

#[inline]
fn lerp(a: f64, b: f64, t: f64) -> f64 {
    a + (b - a) * t
}

/// 2-D value noise in [-1, 1]: random values on the integer lattice, quintic interpolation.
pub fn value2(seed: u64, p: DVec2) -> f64 {
    let (fx, fy) = (p.x.floor(), p.y.floor());
    let (ix, iy) = (fx as i64, fy as i64);
    let (tx, ty) = (quintic(p.x - fx), quintic(p.y - fy));
    let v = |dx: i64, dy: i64| unit(hash3(seed, ix + dx, iy + dy, 0)) * 2.0 - 1.0;
    lerp(lerp(v(0, 0), v(1, 0), tx), lerp(v(0, 1), v(1, 1), tx), ty)
}

/// 3-D value noise in [-1, 1].
pub fn value3(seed: u64, p: DVec3) -> f64 {
    let f = p.floor();
    let (ix, iy, iz) = (f.x as i64, f.y as i64, f.z as i64);
    let t = p - f;
    let (tx, ty, tz) = (quintic(t.x), quintic(t.y), quintic(t.z));
    let v = |dx: i64, dy: i64, dz: i64| unit(hash3(seed, ix + dx, iy + dy, iz + dz)) * 2.0 - 1.0;
    let z0 = lerp(lerp(v(0, 0, 0), v(1, 0, 0), tx), lerp(v(0, 1, 0), v(1, 1, 0), tx), ty);
    let z1 = lerp(lerp(v(0, 0, 1), v(1, 0, 1), tx), lerp(v(0, 1, 1), v(1, 1, 1), tx), ty);
    lerp(z0, z1, tz)
}

/// 2-D gradient (Perlin) noise, roughly in [-1, 1]; smoother and more isotropic than value noise,
/// which is why terrain relief uses it.
pub fn gradient2(seed: u64, p: DVec2) -> f64 {
    let (fx, fy) = (p.x.floor(), p.y.floor());
    let (ix, iy) = (fx as i64, fy as i64);
    let (rx, ry) = (p.x - fx, p.y - fy);
    let g = |dx: i64, dy: i64| {
        let a = unit(hash3(seed, ix + dx, iy + dy, 1)) * std::f64::consts::TAU;
        a.cos() * (rx - dx as f64) + a.sin() * (ry - dy as f64)
    };
    let (tx, ty) = (quintic(rx), quintic(ry));
    // A unit-gradient lattice gives at most sqrt(2)/2 in magnitude; scale to about [-1, 1].
    std::f64::consts::SQRT_2 * lerp(lerp(g(0, 0), g(1, 0), tx), lerp(g(0, 1), g(1, 1), tx), ty)
}

/// Fractal sum of `octaves` layers of [`value2`], each at `lacunarity` times the frequency and `gain`
/// times the amplitude of the last; normalised to about [-1, 1].
pub fn fbm2(seed: u64, p: DVec2, octaves: u32, lacunarity: f64, gain: f64) -> f64 {
    fbm2_of(value2, seed, p, octaves, lacunarity, gain)
}

/// Fractal sum of [`gradient2`] layers (see [`fbm2`]).
pub fn fbm_gradient2(seed: u64, p: DVec2, octaves: u32, lacunarity: f64, gain: f64) -> f64 {
    fbm2_of(gradient2, seed, p, octaves, lacunarity, gain)
}

/// The octave loop of [`fbm2`] over any 2-D basis noise.
fn fbm2_of(basis: fn(u64, DVec2) -> f64, seed: u64, p: DVec2, octaves: u32, lacunarity: f64, gain: f64) -> f64 {
    let (mut sum, mut amp, mut norm, mut q) = (0.0, 1.0, 0.0, p);
    for o in 0..octaves {
        sum += amp * basis(seed.wrapping_add(o as u64 * 0x9E37), q);
        norm += amp;
        amp *= gain;
        // A rotation between octaves hides the lattice's axis alignment.
        q = DVec2::new(0.8 * q.x - 0.6 * q.y, 0.6 * q.x + 0.8 * q.y) * lacunarity;
    }
    sum / norm
}

/// Fractal sum of [`value3`] layers (see [`fbm2`]).
pub fn fbm3(seed: u64, p: DVec3, octaves: u32, lacunarity: f64, gain: f64) -> f64 {
    let (mut sum, mut amp, mut norm, mut q) = (0.0, 1.0, 0.0, p);
    for o in 0..octaves {
        sum += amp * value3(seed.wrapping_add(o as u64 * 0x9E37), q);
        norm += amp;
        amp *= gain;
        q = DVec3::new(0.8 * q.x - 0.6 * q.y, 0.6 * q.x + 0.8 * q.y, q.z) * lacunarity;
    }
    sum / norm
}

/// The nearest feature point of a jittered lattice (one point per unit cell): its cell, the distance to
/// it and the distance to the second-nearest one. The gap `f2 - f1` is small near cell borders.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cell {
    /// Integer lattice cell that owns the nearest feature point.
    pub cell: (i64, i64),
    /// The nearest feature point.
    pub point: DVec2,
    /// Distance to the nearest feature point.
    pub f1: f64,
    /// Distance to the second-nearest feature point of the 3 x 3 cell neighbourhood.
    pub f2: f64,
}

/// Cellular (Worley) noise: the Voronoi cell of `p` among one jittered point per unit lattice cell.
///
/// Points are jittered within [0.25, 0.75] of their cell, which keeps the nearest one inside the 3 x 3
/// neighbourhood (own point at most 0.75 * sqrt(2) = 1.06 away, any farther cell's at least 1.25).
pub fn cellular2(seed: u64, p: DVec2) -> Cell {
    let (ix, iy) = (p.x.floor() as i64, p.y.floor() as i64);
    let mut best = Cell { cell: (ix, iy), point: p, f1: f64::INFINITY, f2: f64::INFINITY };
    for dy in -1..=1 {
        for dx in -1..=1 {
            let (cx, cy) = (ix + dx, iy + dy);
            let h = hash3(seed, cx, cy, 2);
            let q = DVec2::new(cx as f64 + 0.25 + 0.5 * unit(h), cy as f64 + 0.25 + 0.5 * unit(mix64(h)));
            let d = q.distance(p);
            if d < best.f1 {
                best.f2 = best.f1;
                best = Cell { cell: (cx, cy), point: q, f1: d, f2: best.f2 };
            } else if d < best.f2 {
                best.f2 = d;
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_deterministic_and_continuous() {
        let mut max_jump = 0.0f64;
        for i in 0..2000 {
            let p = DVec2::new(i as f64 * 0.137 - 50.0, (i as f64 * 0.61).sin() * 40.0);
            for v in [value2(7, p), gradient2(7, p), fbm2(7, p, 5, 2.0, 0.5), fbm_gradient2(7, p, 4, 2.0, 0.5)] {
                assert!((-1.0001..=1.0001).contains(&v), "{v} at {p}");
            }
            assert_eq!(value2(7, p), value2(7, p));
            let q = p + DVec2::new(1e-6, 0.0);
            max_jump = max_jump.max((gradient2(7, q) - gradient2(7, p)).abs());
        }
        assert!(max_jump < 1e-4, "noise jumps by {max_jump} over 1e-6");
        assert_ne!(value2(1, DVec2::new(0.5, 0.5)), value2(2, DVec2::new(0.5, 0.5)));
    }

    #[test]
    fn cellular_point_is_the_nearest() {
        for i in 0..500 {
            let p = DVec2::new((i as f64 * 0.77).sin() * 9.0, i as f64 * 0.031);
            let c = cellular2(3, p);
            assert!(c.f1 <= c.f2);
            assert!((c.point.distance(p) - c.f1).abs() < 1e-12);
            // Brute force over a 5 x 5 neighbourhood finds nothing nearer.
            let (ix, iy) = (p.x.floor() as i64, p.y.floor() as i64);
            for dy in -2..=2 {
                for dx in -2..=2 {
                    let (cx, cy) = (ix + dx, iy + dy);
                    let h = hash3(3, cx, cy, 2);
                    let q = DVec2::new(cx as f64 + 0.25 + 0.5 * unit(h), cy as f64 + 0.25 + 0.5 * unit(mix64(h)));
                    assert!(q.distance(p) >= c.f1 - 1e-12);
                }
            }
        }
    }
}
