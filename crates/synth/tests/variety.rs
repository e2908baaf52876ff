//! Scene variety: every scene kind holds its elements (checked on exact counts of a fixed world per
//! kind), and each element has the shape it should: parapets above flat roofs, ridges above eaves,
//! courts open to the ground, trees of 5-25 m hiding the ground, level and textureless water, cars
//! on the ground; the same seed gives the same world and the same bytes.

use terramesh_mesh::TriMesh;
use terramesh_mesh::glam::{DVec2, DVec3};
use terramesh_synth::dsm::Dsm;
use terramesh_synth::render::{RenderSettings, render_frame};
use terramesh_synth::trajectory::{Trajectory, TrajectorySpec};
use terramesh_synth::world::cover::{Cover, Pond};
use terramesh_synth::world::objects::{Building, MeshBuilder, PARAPET_WIDTH_M, RoofShape};
use terramesh_synth::world::{Rect, SceneKind, Surface, World, WorldParams};

fn world(kind: SceneKind, seed: u64) -> World {
    World::generate(&WorldParams {
        kind,
        seed,
        extent: Rect::new(DVec2::new(-150.0, -150.0), DVec2::new(150.0, 150.0)),
        terrain_spacing_m: 1.0,
        max_building_m: 40.0,
        family: terramesh_synth::world::AppearanceFamily::Summer,
    })
    .unwrap()
}

/// The highest surface of `mesh` straight above `p` (NaN where there is none): the middle cell of
/// a 5 x 5 DSM centred there.
fn surface_z(mesh: &TriMesh, p: DVec2) -> f64 {
    Dsm::from_mesh(mesh, Rect::new(p - 0.25, p + 0.25), 0.1).unwrap().height_at(p).unwrap_or(f64::NAN)
}

fn building_mesh(b: &Building) -> TriMesh {
    let mut m = MeshBuilder::default();
    b.append_mesh(&mut m, 0, 1);
    TriMesh { vertices: m.vertices, faces: m.faces, colors: None, uvs: None }
}

/// One line of counts per world: roofs, parapets, courtyards, trees (lowest and highest), cars, ponds,
/// lawns / footpaths, car parks, new asphalt, plazas, terrain range.
fn summary(w: &World) -> String {
    let s = w.stats();
    format!(
        "flat {} parapet {} pitched {} court {} trees {} {:.2}-{:.2} m cars {} ponds {} lawns {}/{} parks {} new {} plazas {} terrain {:.2}..{:.2}",
        s.flat_roofs,
        s.parapets,
        s.pitched_roofs,
        s.courtyards,
        w.trees.len(),
        s.tree_height_m[0],
        s.tree_height_m[1],
        s.cars,
        s.ponds,
        s.lawns,
        s.footpaths,
        s.car_parks,
        s.new_asphalt,
        s.plazas,
        s.terrain_m[0],
        s.terrain_m[1],
    )
}

/// The fixture: one world per kind, seeds picked so that each shows its kind's rarer elements (a
/// pond in the urban and suburban worlds, courtyards in the urban one, a pond and new asphalt on the campus, farm
/// buildings in the rural world).
const FIXTURE: [(SceneKind, u64); 4] = [(SceneKind::Urban, 6), (SceneKind::Suburban, 5), (SceneKind::Rural, 5), (SceneKind::Campus, 11)];

#[test]
fn every_scene_kind_has_its_elements() {
    let expect = [
        "flat 274 parapet 47 pitched 25 court 3 trees 216 7.06-21.99 m cars 248 ponds 1 lawns 6/14 parks 7 new 6 plazas 1 terrain -2.03..0.78",
        "flat 14 parapet 5 pitched 114 court 0 trees 174 5.00-20.47 m cars 137 ponds 1 lawns 0/0 parks 0 new 2 plazas 0 terrain -5.90..1.00",
        "flat 0 parapet 0 pitched 4 court 0 trees 451 5.11-24.95 m cars 3 ponds 1 lawns 0/0 parks 0 new 0 plazas 0 terrain -11.14..2.58",
        "flat 85 parapet 19 pitched 21 court 0 trees 168 6.01-24.64 m cars 280 ponds 1 lawns 9/15 parks 8 new 8 plazas 7 terrain -1.15..1.72",
    ];
    let got: Vec<String> = FIXTURE.into_iter().map(|(kind, seed)| summary(&world(kind, seed))).collect();
    assert_eq!(got, expect);
}

#[test]
fn parapets_rise_above_flat_roofs_ridges_above_eaves_and_courts_are_open() {
    let (mut parapets, mut ridges, mut courts) = (0, 0, 0);
    for (kind, seed) in FIXTURE {
        for b in world(kind, seed).buildings.iter().filter(|b| b.parts.len() == 1) {
            let m = building_mesh(b);
            let f = b.parts[0].long_axis_first();
            let across = f.axis.perp();
            let at = |d: f64| surface_z(&m, f.centre + across * (f.half.y - d));
            if b.parapet_height() > 0.0 {
                // On the coping, then on the deck just inside it.
                assert!((0.5..1.2).contains(&b.parapet_m), "parapet {} m", b.parapet_m);
                assert!((at(0.5 * PARAPET_WIDTH_M) - (b.eave_z + b.parapet_m)).abs() < 1e-9);
                assert!((at(PARAPET_WIDTH_M + 0.2) - b.eave_z).abs() < 1e-9);
                parapets += 1;
            }
            if let Some(w) = b.court_of(0) {
                // Nothing over the middle of the court; the roof over the middle of the wing.
                assert!(surface_z(&m, f.centre).is_nan());
                let rise = if b.roof == RoofShape::Flat { 0.0 } else { 0.5 * w * b.pitch };
                assert!((at(0.5 * w) - (b.eave_z + rise)).abs() < 1e-9);
                courts += 1;
            } else if b.roof != RoofShape::Flat {
                // The ridge (or a hipped square's apex) over the centre, the eave at the long side.
                let (ridge, eave) = (surface_z(&m, f.centre), at(0.05));
                assert!((ridge - (b.eave_z + f.half.y * b.pitch)).abs() < 1e-9);
                assert!((eave - (b.eave_z + 0.05 * b.pitch)).abs() < 1e-9);
                // At least 20 degrees over at least a metre (a garden shed).
                assert!(ridge - eave > 0.3, "ridge {ridge} m, eave {eave} m");
                ridges += 1;
            }
        }
    }
    assert_eq!((parapets, ridges, courts), (71, 133, 3));
}

#[test]
fn trees_of_5_to_25_m_hide_the_ground() {
    let mut above_ground_at_trunks = Vec::new();
    for (kind, seed) in FIXTURE {
        let w = world(kind, seed);
        let dsm = Dsm::from_mesh(&w.mesh().mesh, w.extent, 0.5).unwrap();
        for t in w.trees.iter().filter(|t| w.extent.expand(-1.0).contains(t.position)) {
            let height = t.canopy_top_z() - t.ground_z;
            assert!((5.0 - 1e-9..=25.0 + 1e-9).contains(&height), "{kind:?}: a tree of {height} m");
            // The surface over the trunk is canopy well above the ground.
            let over = dsm.height_at(t.position).unwrap() - w.terrain.height_at(t.position);
            assert!(over > 0.5 * height, "{kind:?}: {over} m of canopy over the trunk of a {height} m tree");
            above_ground_at_trunks.push(over);
        }
    }
    above_ground_at_trunks.sort_by(f64::total_cmp);
    let n = above_ground_at_trunks.len();
    let q = |f: f64| above_ground_at_trunks[((n - 1) as f64 * f) as usize];
    let got = format!("{n} trees, canopy over the trunk {:.2} / {:.2} / {:.2} / {:.2} m (min / median / p90 / max)", q(0.0), q(0.5), q(0.9), q(1.0));
    assert_eq!(got, "1009 trees, canopy over the trunk 4.87 / 12.05 / 21.14 / 24.80 m (min / median / p90 / max)");
}

/// Coefficient of variation of the luminance of the ground's albedo over a 2 x 2 m square at
/// `centre`, sampled every 5 cm (`None` if any sample is not on ground covered as `want` says).
fn ground_texture(w: &World, centre: DVec2, want: impl Fn(Option<&Cover>) -> bool) -> Option<f64> {
    let mut l = Vec::new();
    for i in 0..41 * 41 {
        let p = centre + DVec2::new((i % 41) as f64, (i / 41) as f64) * 0.05 - 1.0;
        if !want(w.cover.at(p).map(|a| &a.cover)) || w.roads.nearest(p).is_some() {
            return None;
        }
        let a = w.albedo(Surface::Terrain, p.extend(w.terrain.height_at(p)), DVec3::Z);
        l.push(0.2126 * a[0] + 0.7152 * a[1] + 0.0722 * a[2]);
    }
    let mean = l.iter().sum::<f64>() / l.len() as f64;
    let var = l.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / l.len() as f64;
    Some(var.sqrt() / mean)
}

#[test]
fn ponds_are_level_and_water_and_new_asphalt_have_little_texture() {
    let mut got = Vec::new();
    for (kind, seed) in FIXTURE {
        let w = world(kind, seed);
        for a in &w.cover.areas {
            let Cover::Water { level_m } = a.cover else { continue };
            let pond = Pond::of(a);
            let t = &w.terrain;
            let wet: Vec<f64> = (0..t.ny * t.nx)
                .map(|k| t.vertex(k / t.nx, k % t.nx))
                .filter(|v| pond.shore_distance(v.truncate()) < 0.0)
                .map(|v| v.z)
                .collect();
            assert!(!wet.is_empty() && wet.iter().all(|&z| z == level_m), "{kind:?}: the water is not level");
            let water = ground_texture(&w, a.shape.centre, |c| matches!(c, Some(Cover::Water { .. }))).unwrap();
            got.push(format!("{kind:?} pond {} vertices, texture {water:.4}", wet.len()));
        }
        // The same measure on the first lawn, and on the first new and worn car parks, where a 2 m
        // square fits between paths and lines.
        let mut seen = Vec::new();
        for a in &w.cover.areas {
            let name = match &a.cover {
                Cover::Lawn { .. } => "lawn",
                Cover::CarPark { fresh: true } => "new car park",
                Cover::CarPark { fresh: false } => "worn car park",
                _ => continue,
            };
            if seen.contains(&name) {
                continue;
            }
            // The first aisle of a car park (between two rows of bays, if it has two), or a few
            // places on a lawn off its paths.
            let f = &a.shape;
            let candidates: Vec<DVec2> = match a.cover {
                Cover::CarPark { .. } if f.half.y >= 8.0 => vec![f.centre + f.axis.perp() * (13.0 - f.half.y)],
                Cover::CarPark { .. } => vec![],
                _ => vec![f.centre + f.axis * 0.3 * f.half.x + f.axis.perp() * 0.3 * f.half.y, f.centre - f.axis * 0.3 * f.half.x],
            };
            let same = |c: Option<&Cover>| c.is_some_and(|c| std::mem::discriminant(c) == std::mem::discriminant(&a.cover));
            let off_lines = |p: DVec2| match &a.cover {
                Cover::Lawn { paths, path_half_width_m } => paths.iter().all(|[s, e]| terramesh_synth::world::roads::segment_distance(p, *s, *e).0 > path_half_width_m + 1.6),
                _ => true,
            };
            if let Some(v) = candidates.iter().filter(|&&p| off_lines(p)).find_map(|&p| ground_texture(&w, p, same)) {
                got.push(format!("{kind:?} {name} texture {v:.4}"));
                seen.push(name);
            }
        }
    }
    let expect = [
        "Urban pond 323 vertices, texture 0.0080",
        "Urban lawn texture 0.1731",
        "Urban worn car park texture 0.1407",
        "Suburban pond 283 vertices, texture 0.0026",
        "Rural pond 434 vertices, texture 0.0040",
        "Campus pond 380 vertices, texture 0.0052",
        "Campus lawn texture 0.1728",
        "Campus worn car park texture 0.1483",
        "Campus new car park texture 0.0071",
    ];
    assert_eq!(got, expect);
    // Water and new asphalt have a twelfth of the texture of lawns and worn asphalt, or less.
    let texture = |line: &String| line.rsplit(' ').next().unwrap().parse::<f64>().unwrap();
    let (smooth, rough): (Vec<&String>, Vec<&String>) = got.iter().partition(|l| l.contains("pond") || l.contains("new"));
    let smoothest_rough = rough.iter().map(|l| texture(l)).fold(f64::INFINITY, f64::min);
    assert!(smooth.iter().all(|l| 12.0 * texture(l) < smoothest_rough));
}

#[test]
fn cars_stand_on_the_ground_on_roads_drives_and_car_parks() {
    let mut got = Vec::new();
    for (kind, seed) in FIXTURE {
        let w = world(kind, seed);
        let (mut road, mut park, mut other) = (0, 0, 0);
        for c in &w.cars {
            let under: Vec<f64> = c.footprint.corners().iter().map(|&p| w.terrain.height_at(p)).collect();
            assert!(under.iter().all(|&z| c.base_z < z && z <= c.ground_z + 1e-12));
            assert!((1.38..=2.3).contains(&c.height_m) && c.body_m < c.height_m);
            let centre = c.footprint.centre;
            if w.roads.nearest(centre).is_some_and(|h| h.distance < w.roads.roads[h.road].half_width) {
                road += 1;
            } else if w.cover.at(centre).is_some_and(|a| matches!(a.cover, Cover::CarPark { .. })) {
                park += 1;
            } else {
                other += 1;
            }
        }
        got.push(format!("{kind:?}: {road} on roads, {park} in car parks, {other} on drives and yards"));
    }
    let expect = [
        "Urban: 191 on roads, 57 in car parks, 0 on drives and yards",
        "Suburban: 86 on roads, 0 in car parks, 51 on drives and yards",
        "Rural: 2 on roads, 0 in car parks, 1 on drives and yards",
        "Campus: 40 on roads, 240 in car parks, 0 on drives and yards",
    ];
    assert_eq!(got, expect);
}

#[test]
fn the_same_seed_gives_the_same_world_and_image() {
    let (a, b, c) = (world(SceneKind::Campus, 1), world(SceneKind::Campus, 1), world(SceneKind::Campus, 2));
    assert_eq!(a.buildings, b.buildings);
    assert_eq!(a.trees, b.trees);
    assert_eq!(a.cars, b.cars);
    assert_eq!(a.cover.areas, b.cover.areas);
    assert_eq!(a.terrain, b.terrain);
    assert_ne!(a.cars, c.cars);
    let camera = terramesh_mesh::Camera::new(96.0, 96.0, 48.0, 48.0, 96, 96).unwrap();
    let spec = TrajectorySpec { per_row: 2, rows: 1, ..TrajectorySpec::paper() };
    let pose = Trajectory::sweep(&spec, &camera, DVec2::ZERO, 60.0, 3).unwrap().keyframes[0].world_from_camera;
    let settings = RenderSettings { supersample: 2, shadow_map_px: 512, parallel: true };
    let (ra, rb) = (render_frame(&a, &camera, &pose, &settings).unwrap(), render_frame(&b, &camera, &pose, &settings).unwrap());
    assert_eq!(ra, rb);
    assert_ne!(ra.rgb, render_frame(&c, &camera, &pose, &settings).unwrap().rgb);
}
