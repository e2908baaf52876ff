//! The robust map is a function of the set of keyframes: any partition of them, mapped apart and merged
//! in any order, gives the map of all of them inserted one by one, down to the bytes of its state and of
//! its DSM. Keyframes: a small analytic terrain seen by nadir cameras at random places and heights, some
//! raised (wrong), with random colours, so cells overlap, views tie in weight and the frame gate fires.

use proptest::prelude::*;
use terramesh_map::{ExportOptions, Fusion, GateSamples, Map, MapConfig, NoProgress, write_outputs};
use terramesh_mesh::glam::{DMat3, DVec3};
use terramesh_mesh::io::RgbTexture;
use terramesh_mesh::{Camera, GridMesh, Pose, TriMesh};

fn ground(x: f64, y: f64) -> f64 {
    3.0 * (x / 7.0).sin() + 2.0 * (y / 5.0).cos()
}

struct Keyframe {
    mesh: TriMesh,
    pose: Pose,
    image: RgbTexture,
}

fn camera() -> Camera {
    Camera::new(24.0, 24.0, 12.0, 12.0, 24, 24).unwrap()
}

/// The terrain seen from (x, y, height), raised by `offset_m`; the image a flat colour from `shade`.
fn keyframe(x: f64, y: f64, height: f64, offset_m: f64, shade: u8) -> Keyframe {
    let camera = camera();
    let grid = GridMesh::new(12, camera.width, camera.height).unwrap();
    let flat = grid.flat(&camera, 1.0).unwrap();
    let down = DMat3::from_cols(DVec3::X, -DVec3::Y, -DVec3::Z);
    let pose = Pose::new(down, DVec3::new(x, y, height)).unwrap();
    let vertices = flat
        .vertices
        .iter()
        .map(|&ray_cam| {
            let ray = pose.transform_vector(ray_cam);
            let mut t = height / -ray.z;
            for _ in 0..30 {
                let p = pose.translation + t * ray;
                t = (height - ground(p.x, p.y) - offset_m) / -ray.z;
            }
            t * ray_cam
        })
        .collect();
    let mesh = TriMesh::new(vertices, flat.faces).unwrap();
    let rgb = (0..camera.width * camera.height).flat_map(|i| [shade, (i % 251) as u8, shade / 2]).collect();
    Keyframe { mesh, pose, image: RgbTexture::new(camera.width, camera.height, rgb).unwrap() }
}

fn config() -> MapConfig {
    MapConfig { resolution_m: 0.5, fusion: Fusion::Robust, keep_merged_mesh: false, params: terramesh_map::FusionParams { frame_gate_min_cells: 5, ..Default::default() }, ..MapConfig::default() }
}

fn map_of(keyframes: &[Keyframe], keys: impl IntoIterator<Item = usize>) -> Map {
    let mut map = Map::new(config()).unwrap();
    for k in keys {
        let f = &keyframes[k];
        map.insert_keyed(k as u32, &f.mesh, &f.pose, Some((&camera(), &f.image))).unwrap();
    }
    map
}

/// Every exported file's bytes.
fn exports(map: &Map) -> Vec<(String, Vec<u8>)> {
    let dir = tempfile::tempdir().unwrap();
    write_outputs(map, dir.path(), &ExportOptions { preview: true, merged_mesh: false, cog: false }, &NoProgress).unwrap();
    let mut files: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    files.into_iter().map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap())).collect()
}

fn keyframes_strategy() -> impl Strategy<Value = Vec<(f64, f64, f64, bool, u8)>> {
    // Heights from a few values only, so that views of different keyframes tie in weight.
    prop::collection::vec((-6.0..6.0f64, -6.0..6.0f64, prop::sample::select(vec![20.0, 21.0, 22.0]), prop::bool::weighted(0.15), any::<u8>()), 3..9)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn any_partition_merged_in_any_order_is_the_sequential_map(
        specs in keyframes_strategy(),
        parts in prop::collection::vec(0..4usize, 9),
        seed in any::<u64>(),
    ) {
        // Snap positions to 0.5 m so that tiles, cells and weights repeat between keyframes.
        let keyframes: Vec<Keyframe> = specs.iter().map(|&(x, y, h, wrong, shade)| keyframe((2.0 * x).round() / 2.0, (2.0 * y).round() / 2.0, h, if wrong { 6.0 } else { 0.0 }, shade)).collect();
        let n = keyframes.len();
        let sequential = map_of(&keyframes, 0..n);
        // Parts in a shuffled order, each part's keyframes inserted in reverse.
        let mut maps: Vec<Map> = (0..4).map(|p| map_of(&keyframes, (0..n).rev().filter(|&k| parts[k] == p))).collect();
        let mut state = seed;
        let mut next = |m: usize| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 33) as usize % m
        };
        // Merge random pairs until one map is left (a random merge tree), through bytes half the time.
        while maps.len() > 1 {
            let a = maps.swap_remove(next(maps.len()));
            let b = maps.swap_remove(next(maps.len()));
            let (mut a, b) = if next(2) == 0 { (a, b) } else { (b, a) };
            if next(2) == 0 {
                a = Map::from_bytes(&a.to_bytes().unwrap()).unwrap();
            }
            a.merge(&b).unwrap();
            maps.push(a);
        }
        let merged = maps.pop().unwrap();
        prop_assert_eq!(merged.frames(), n);
        prop_assert_eq!(merged.frame_factors(), sequential.frame_factors());
        prop_assert!(merged.to_bytes().unwrap() == sequential.to_bytes().unwrap(), "states differ");
        prop_assert!(exports(&merged) == exports(&sequential), "exports differ");
    }

    /// Tile blocks finished apart: every keyframe's map split by tile block, each block reduced on its
    /// own, the gate decided from the merged per-block gate samples and pinned, gives the whole map's
    /// estimates in every block and, assembled, its exports byte for byte.
    #[test]
    fn tile_blocks_finished_apart_are_the_whole_map(specs in keyframes_strategy(), block_of in prop::collection::vec(0..3usize, 4)) {
        let keyframes: Vec<Keyframe> = specs.iter().map(|&(x, y, h, wrong, shade)| keyframe((2.0 * x).round() / 2.0, (2.0 * y).round() / 2.0, h, if wrong { 6.0 } else { 0.0 }, shade)).collect();
        let n = keyframes.len();
        let whole = map_of(&keyframes, 0..n);
        let tiles = whole.tiles();
        prop_assert!(tiles.len() >= 2, "{} tiles", tiles.len());
        // Blocks: a random grouping of the tiles (tile index in `tiles` -> block).
        let block = |at: (i64, i64)| block_of[tiles.iter().position(|&t| t == at).unwrap() % block_of.len()];
        let mut samples = GateSamples::default();
        let mut blocks = Vec::new();
        for b in 0..3 {
            let mut reduced: Option<Map> = None;
            for k in (0..n).rev() {
                let mut piece = map_of(&keyframes, [k]);
                piece.retain_tiles(|at| tiles.contains(&at) && block(at) == b);
                let piece = Map::from_bytes(&piece.to_bytes().unwrap()).unwrap();
                match &mut reduced {
                    Some(m) => m.merge(&piece).unwrap(),
                    None => reduced = Some(piece),
                }
            }
            let reduced = reduced.unwrap();
            if reduced.tile_count() > 0 {
                samples.merge(&GateSamples::from_bytes(&reduced.gate_samples().to_bytes()).unwrap());
                blocks.push(reduced);
            }
        }
        prop_assert!(samples == whole.gate_samples());
        let factors = samples.factors(&whole.config().params);
        prop_assert_eq!(&factors, &whole.frame_factors());
        let mut assembled = Map::new(config()).unwrap();
        for mut b in blocks {
            b.pin_frame_factors(factors.clone());
            for at in b.tiles() {
                let (x, y) = (((at.0 * 64) as f64 + 10.25) * 0.5, ((at.1 * 64) as f64 + 20.25) * 0.5);
                prop_assert_eq!(b.height_at(x, y).map(f64::to_bits), whole.height_at(x, y).map(f64::to_bits));
            }
            assembled.merge(&b).unwrap();
        }
        assembled.pin_frame_factors(factors);
        assembled.set_frames(n);
        prop_assert!(exports(&assembled) == exports(&whole), "exports differ");
    }
}

#[test]
fn the_frame_gate_fires_on_a_wrong_keyframe_in_any_order() {
    // Five keyframes over the same spot, the third raised by 6 m: judged wrong whatever the order.
    let keyframes: Vec<Keyframe> = (0..5).map(|k| keyframe(0.5 * k as f64, 0.0, 20.0, if k == 2 { 6.0 } else { 0.0 }, 9)).collect();
    let forward = map_of(&keyframes, 0..5);
    let backward = map_of(&keyframes, (0..5).rev());
    let factors = forward.frame_factors();
    assert_eq!(factors.keys().copied().collect::<Vec<_>>(), vec![2], "{factors:?}");
    assert_eq!(factors, backward.frame_factors());
    assert_eq!(forward.to_bytes().unwrap(), backward.to_bytes().unwrap());
    // The wrong keyframe does not move the DSM: heights within 0.5 m of the ground wherever 3+ saw.
    let clean = map_of(&keyframes, [0, 1, 3, 4]);
    let (a, b) = (forward.dsm().unwrap(), clean.dsm().unwrap());
    let (mut worst, mut n) = (0.0f64, 0);
    for (row, col) in (0..b.height).flat_map(|r| (0..b.width).map(move |c| (r, c))) {
        let (x, y) = b.cell_centre(row, col);
        if let (Some(h), Some(_)) = (a.height_at(x, y), b.height_at(x, y)) {
            worst = worst.max((h - ground(x, y)).abs());
            n += 1;
        }
    }
    assert!(n > 100 && worst < 0.5, "{n} cells, worst {worst} m");
}

#[test]
fn gate_samples_round_trip_and_bad_bytes_are_refused() {
    let keyframes: Vec<Keyframe> = (0..5).map(|k| keyframe(0.5 * k as f64, 0.0, 20.0, if k == 2 { 6.0 } else { 0.0 }, 9)).collect();
    let map = map_of(&keyframes, 0..5);
    let samples = map.gate_samples();
    assert_eq!(samples.keys(), 5);
    let bytes = samples.to_bytes();
    assert_eq!(GateSamples::from_bytes(&bytes).unwrap(), samples);
    assert_eq!(samples.factors(&map.config().params), map.frame_factors());
    assert_eq!(GateSamples::from_bytes(b"nonsense").unwrap_err().to_string(), "not a map state: at byte 0: does not start with TMGATES1");
    assert!(GateSamples::from_bytes(&bytes[..bytes.len() - 3]).is_err());
    let mut longer = bytes.clone();
    longer.push(0);
    assert!(GateSamples::from_bytes(&longer).unwrap_err().to_string().ends_with("trailing bytes"));
    // A pinned gate overrides the map's own: with nothing judged wrong the raised keyframe moves the DSM.
    let mut pinned = map_of(&keyframes, 0..5);
    pinned.pin_frame_factors(Default::default());
    assert!(pinned.frame_factors().is_empty());
    assert_ne!(exports(&pinned), exports(&map));
}

#[test]
fn states_round_trip_and_bad_bytes_are_refused() {
    let keyframes: Vec<Keyframe> = (0..3).map(|k| keyframe(k as f64, 1.0, 20.0, 0.0, 40)).collect();
    let map = map_of(&keyframes, 0..3);
    let bytes = map.to_bytes().unwrap();
    let back = Map::from_bytes(&bytes).unwrap();
    assert_eq!(back.to_bytes().unwrap(), bytes);
    assert_eq!((back.frames(), back.tile_count(), back.config()), (3, map.tile_count(), map.config()));
    // Bit for bit (NaN marks no data, so `==` on the rasters would never hold).
    let (a, b) = (back.dsm().unwrap(), map.dsm().unwrap());
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!((bits(&a.heights), bits(&a.variance), &a.colors, &a.has_color), (bits(&b.heights), bits(&b.variance), &b.colors, &b.has_color));
    assert_eq!(exports(&back), exports(&map));
    assert_eq!(Map::from_bytes(b"nonsense").err().unwrap().to_string(), "not a map state: at byte 0: does not start with TMMAPST1");
    assert!(Map::from_bytes(&bytes[..bytes.len() - 1]).err().unwrap().to_string().contains("truncated"));
    let mut longer = bytes.clone();
    longer.push(0);
    assert!(Map::from_bytes(&longer).err().unwrap().to_string().ends_with("trailing bytes"));
    // Kalman maps are sequential: neither serialised nor merged.
    let mut kalman = Map::new(MapConfig { fusion: Fusion::Kalman, ..config() }).unwrap();
    assert_eq!(kalman.to_bytes().unwrap_err().to_string(), "a kalman map does not merge: only the robust rule is order-free");
    assert!(kalman.merge(&map).is_err());
    let mut other = Map::new(MapConfig { resolution_m: 1.0, ..config() }).unwrap();
    assert!(other.merge(&map).unwrap_err().to_string().starts_with("cannot merge maps of different configurations"));
}
