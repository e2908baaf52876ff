//! Memory of the map: a long stream of small keyframes over a bounded area keeps the tile count bounded
//! by the area (the tiles are allocated on first touch), however many keyframes arrive.

use terramesh_map::{Fusion, Map, MapConfig, TILE_CELLS};
use terramesh_mesh::glam::{DMat3, DVec3};
use terramesh_mesh::{Camera, GridMesh, Pose};

/// A seeded linear congruential generator (Knuth's MMIX constants): uniform in [0, 1).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[test]
fn thousands_of_keyframes_over_a_bounded_area_keep_the_tile_count_bounded() {
    let camera = Camera::new(64.0, 64.0, 32.0, 32.0, 64, 64).unwrap();
    let grid = GridMesh::new(8, 64, 64).unwrap();
    // From 40 m up a 64 px, f = 64 camera sees about 40 m (plus the grid's margin).
    let mesh = grid.flat(&camera, 40.0).unwrap();
    let down = DMat3::from_cols(DVec3::X, -DVec3::Y, -DVec3::Z);
    let (area_m, resolution_m) = (300.0, 0.5);
    for fusion in [Fusion::Robust, Fusion::Kalman] {
        let mut map = Map::new(MapConfig { resolution_m, fusion, keep_merged_mesh: false, ..MapConfig::default() }).unwrap();
        let mut rng = Lcg(7);
        let mut after_1000 = 0;
        for k in 0..4000 {
            let centre = DVec3::new(rng.next() * area_m, rng.next() * area_m, 40.0 + 2.0 * rng.next());
            map.insert(&mesh, &Pose::new(down, centre).unwrap()).unwrap();
            if k == 999 {
                after_1000 = map.tile_count();
            }
        }
        // The footprint reaches at most 25 m past the flown area on each side.
        let tile_m = TILE_CELLS as f64 * resolution_m;
        let per_side = ((area_m + 50.0) / tile_m).ceil() as usize + 1;
        assert!(map.tile_count() <= per_side * per_side, "{fusion}: {} tiles > {}", map.tile_count(), per_side * per_side);
        // Three times as many keyframes over the same area: at most the few tiles the first ones missed.
        assert!(map.tile_count() <= after_1000 + per_side, "{fusion}: {} tiles after 4000 keyframes, {after_1000} after 1000", map.tile_count());
        assert_eq!(map.frames(), 4000);
        assert!(map.merged_mesh().vertices.is_empty());
    }
}
