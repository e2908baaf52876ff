//! Surface colours: procedural albedo (linear RGB) for every kind of surface, evaluated at the exact
//! world point, so texture detail never runs out at any ground sampling distance. The detail scales go
//! down to centimetres because feature matching (SIFT) needs blob and corner structure at the pixel
//! scale of every camera preset.

use terramesh_mesh::glam::{DVec2, DVec3};

use super::cover::{Area, BAY_DEPTH_M, BAY_ROW_PERIOD_M, BAY_WIDTH_M, Cover, Pond};
use super::objects::{Building, Car, PARAPET_WIDTH_M, RoofMaterial, Tree};
use super::roads::{RoadHit, RoadSurface, segment_distance};
use super::scene::{FIELD_SIZE, WOOD_LEVEL, WOOD_SCALE, srgb};
use super::{SceneKind, World};
use crate::noise::{self, cellular2, fbm2, fbm3, hash3, mix64, unit, value2, value3};

#[inline]
fn scale(c: [f64; 3], k: f64) -> [f64; 3] {
    c.map(|v| v * k)
}

#[inline]
fn mix(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    let t = t.clamp(0.0, 1.0);
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

#[inline]
fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

fn clamp01(c: [f64; 3]) -> [f64; 3] {
    c.map(|v| v.clamp(0.0, 1.0))
}

/// Seeds of the independent texture layers of one world.
#[derive(Clone, Copy, Debug)]
pub(super) struct TextureSeeds {
    base: u64,
}

impl TextureSeeds {
    pub(super) fn new(seed: u64) -> Self {
        Self { base: noise::derive_seed(seed, 0x7E57) }
    }
    #[inline]
    fn s(&self, layer: u64) -> u64 {
        self.base.wrapping_add(layer.wrapping_mul(0x9E37_79B9))
    }
}

/// Ground albedo at a world point.
/// Share of the world's grain on freshly laid, nearly textureless surfaces.
const SMOOTH_GRAIN: f64 = 0.03;

/// Ground albedo at a world point, and how much of the world's sub-pixel grain it takes (0 on still
/// water, little on new asphalt, 1 elsewhere).
pub(super) fn ground(world: &World, p: DVec3) -> ([f64; 3], f64) {
    let q = p.truncate();
    let ts = world.texture_seeds;
    if let Some(hit) = world.roads.nearest(q) {
        let road = &world.roads.roads[hit.road];
        let edge = road.half_width + 0.12 * value2(ts.s(1), q * 1.7);
        if hit.distance < edge {
            return match road.surface {
                RoadSurface::Asphalt => (asphalt(world, q, hit, road.half_width), 1.0),
                RoadSurface::NewAsphalt => (new_asphalt(world, q, hit, road.half_width), SMOOTH_GRAIN),
                RoadSurface::Dirt => (dirt_track(world, q, hit), 1.0),
            };
        }
        if road.sidewalk > 0.0 {
            return (sidewalk(world, q, hit, road.half_width), 1.0);
        }
    }
    if let Some(area) = world.cover.at(q) {
        return match &area.cover {
            Cover::Water { .. } => (water(world, q, area), 0.0),
            Cover::Lawn { paths, path_half_width_m } => (lawn(world, q, area, paths, *path_half_width_m), 1.0),
            Cover::CarPark { fresh } => (car_park(world, q, area, *fresh), if *fresh { SMOOTH_GRAIN } else { 1.0 }),
            Cover::Plaza => (plaza(world, q, area), 1.0),
        };
    }
    let albedo = match world.kind {
        SceneKind::Urban => {
            let c = cellular2(ts.s(2), q / 38.0);
            match (unit(hash3(ts.s(3), c.cell.0, c.cell.1, 0)) * 10.0) as u32 {
                0..=3 => pavers(world, q, c.cell),
                4..=5 => parking(world, q, c.cell),
                6..=8 => grass(world, q, srgb(72, 104, 48)),
                _ => gravel(world, q),
            }
        }
        SceneKind::Suburban => {
            let c = cellular2(ts.s(2), q / 46.0);
            match (unit(hash3(ts.s(3), c.cell.0, c.cell.1, 0)) * 20.0) as u32 {
                0..=14 => grass(world, q, srgb(78, 114, 50)),
                15..=16 => grass(world, q, srgb(146, 136, 84)),
                17..=18 => soil(world, q, c.cell),
                _ => pavers(world, q, c.cell),
            }
        }
        SceneKind::Campus => {
            let c = cellular2(ts.s(2), q / 42.0);
            match (unit(hash3(ts.s(3), c.cell.0, c.cell.1, 0)) * 20.0) as u32 {
                0..=13 => mown_grass(world, q, srgb(80, 116, 50)),
                14..=16 => pavers(world, q, c.cell),
                17..=18 => gravel(world, q),
                _ => grass(world, q, srgb(140, 132, 82)),
            }
        }
        SceneKind::Rural => {
            if fbm2(world.patterns.woods, q / WOOD_SCALE, 3, 2.0, 0.5) > WOOD_LEVEL {
                return (forest_floor(world, q), 1.0);
            }
            let c = cellular2(world.patterns.fields, q / FIELD_SIZE);
            if (c.f2 - c.f1) * FIELD_SIZE < 2.5 {
                return (grass(world, q, srgb(84, 104, 50)), 1.0);
            }
            match (unit(hash3(ts.s(3), c.cell.0, c.cell.1, 1)) * 20.0) as u32 {
                0..=6 => crop(world, q, c.cell),
                7..=11 => soil(world, q, c.cell),
                12..=16 => grass(world, q, srgb(88, 118, 52)),
                _ => grass(world, q, srgb(160, 146, 92)),
            }
        }
    };
    (albedo, 1.0)
}

fn grain(world: &World, q: DVec2, layer: u64, size: f64) -> f64 {
    value2(world.texture_seeds.s(layer), q / size)
}

fn asphalt(world: &World, q: DVec2, hit: RoadHit, half_width: f64) -> [f64; 3] {
    let ts = world.texture_seeds;
    let base = srgb(78, 78, 80);
    let mut k = 1.0 + 0.22 * fbm2(ts.s(10), q / 6.0, 3, 2.0, 0.5) + 0.2 * grain(world, q, 11, 0.09)
        + 0.25 * fbm2(ts.s(12), q / 1.5, 3, 2.0, 0.5);
    if fbm2(ts.s(13), q / 9.0, 2, 2.0, 0.5) > 0.42 {
        k *= 0.72;
    }
    let mut c = scale(base, k);
    let wear = 0.75 + 0.25 * grain(world, q, 14, 0.5);
    let paint = srgb(222, 222, 214);
    let a = hit.signed.abs();
    if half_width >= 4.0 {
        let dashed = a < 0.1 && hit.along.rem_euclid(9.0) < 4.5;
        let edge_line = (half_width - 0.45 - a).abs() < 0.08;
        if dashed || edge_line {
            c = mix(c, paint, wear);
        }
    }
    clamp01(c)
}

/// Newly laid asphalt: dark, almost without texture (a few percent of slow variation and fine grain),
/// with crisp markings.
fn new_asphalt(world: &World, q: DVec2, hit: RoadHit, half_width: f64) -> [f64; 3] {
    let ts = world.texture_seeds;
    let k = 1.0 + 0.025 * fbm2(ts.s(15), q / 10.0, 2, 2.0, 0.5) + 0.015 * grain(world, q, 16, 0.09);
    let c = scale(srgb(50, 50, 53), k);
    let a = hit.signed.abs();
    let dashed = half_width >= 3.5 && a < 0.1 && hit.along.rem_euclid(9.0) < 4.5;
    let edge_line = half_width >= 4.0 && (half_width - 0.45 - a).abs() < 0.08;
    clamp01(if dashed || edge_line { srgb(232, 232, 226) } else { c })
}

/// Still water: a dark, nearly uniform surface (a slow sky reflection and sub-percent ripples), with
/// a wet margin of mud and stones along the shore.
fn water(world: &World, q: DVec2, area: &Area) -> [f64; 3] {
    let s = Pond::of(area).shore_distance(q);
    if s > -0.035 {
        return clamp01(scale(srgb(86, 80, 64), 1.0 + 0.25 * grain(world, q, 110, 0.08) + 0.1 * fbm2(area.seed ^ 2, q / 2.0, 2, 2.0, 0.5)));
    }
    let reflection = 0.28 + 0.08 * fbm2(area.seed, q / 25.0, 2, 2.0, 0.5);
    let c = mix(srgb(36, 50, 52), srgb(96, 110, 118), reflection);
    clamp01(scale(c, 1.0 + 0.006 * value2(area.seed ^ 1, q / 0.4)))
}

/// Mown lawn with stripes along the area's axis, crossed by footpaths.
fn lawn(world: &World, q: DVec2, area: &Area, paths: &[[DVec2; 2]], half_width: f64) -> [f64; 3] {
    for [a, b] in paths {
        let (d, _) = segment_distance(q, *a, *b);
        if d < half_width + 0.08 * value2(area.seed ^ 3, q / 0.5) {
            return footpath(world, q, half_width - d);
        }
    }
    let stripe = if (area.local(q).x / 1.6).floor().rem_euclid(2.0) < 1.0 { 1.1 } else { 0.9 };
    clamp01(scale(mown_grass(world, q, srgb(80, 122, 50)), stripe))
}

/// Short-cut grass: more even than [`grass`], no flowers, darker clover and moss patches.
fn mown_grass(world: &World, q: DVec2, base: [f64; 3]) -> [f64; 3] {
    let ts = world.texture_seeds;
    let dry = srgb(140, 136, 80);
    let mut c = mix(base, dry, smoothstep(0.2, 0.7, fbm2(ts.s(40), q / 22.0, 3, 2.0, 0.5)) * 0.3);
    c = mix(c, dry, smoothstep(0.35, 0.6, fbm2(ts.s(45), q / 4.0, 3, 2.0, 0.5)) * 0.35);
    let k = 1.0 + 0.3 * fbm2(ts.s(41), q / 2.5, 4, 2.0, 0.6) + 0.15 * grain(world, q, 42, 0.3);
    c = scale(c, k);
    let cell = cellular2(ts.s(43), q / 1.2);
    if cell.f1 < 0.18 && unit(hash3(ts.s(44), cell.cell.0, cell.cell.1, 0)) < 0.3 {
        c = scale(c, 0.7);
    }
    clamp01(c)
}

/// Self-binding gravel or pale paving of a footpath; `inside` metres from its edge.
fn footpath(world: &World, q: DVec2, inside: f64) -> [f64; 3] {
    let k = 1.0 + 0.2 * grain(world, q, 120, 0.05) + 0.1 * fbm2(world.texture_seeds.s(121), q / 3.0, 3, 2.0, 0.5);
    let edge = if inside < 0.12 { 0.78 } else { 1.0 };
    clamp01(scale(srgb(190, 178, 156), k * edge))
}

/// A car park: asphalt (new or worn) with white bay lines and a concrete kerb round it.
fn car_park(world: &World, q: DVec2, area: &Area, fresh: bool) -> [f64; 3] {
    let l = area.local(q);
    let size = 2.0 * area.shape.half;
    if l.x < 0.25 || l.y < 0.25 || l.x > size.x - 0.25 || l.y > size.y - 0.25 {
        return clamp01(scale(srgb(172, 170, 162), 1.0 + 0.1 * grain(world, q, 131, 0.1)));
    }
    let ts = world.texture_seeds;
    let c = if fresh {
        scale(srgb(50, 50, 53), 1.0 + 0.025 * fbm2(area.seed, q / 10.0, 2, 2.0, 0.5) + 0.015 * grain(world, q, 130, 0.1))
    } else {
        let mut k = 1.0 + 0.2 * grain(world, q, 81, 0.09) + 0.15 * fbm2(ts.s(82), q / 5.0, 3, 2.0, 0.5);
        if fbm2(area.seed ^ 4, q / 7.0, 2, 2.0, 0.5) > 0.38 {
            k *= 0.75;
        }
        scale(srgb(84, 84, 86), k)
    };
    let row = l.y.rem_euclid(BAY_ROW_PERIOD_M);
    let line = row < 2.0 * BAY_DEPTH_M && (l.x.rem_euclid(BAY_WIDTH_M) < 0.1 || (row - BAY_DEPTH_M).abs() < 0.05);
    let wear = if fresh { 1.0 } else { 0.7 + 0.3 * grain(world, q, 14, 0.5) };
    clamp01(if line { mix(c, srgb(226, 226, 218), wear) } else { c })
}

/// A plaza of large pale stone slabs laid along the area's axis.
fn plaza(world: &World, q: DVec2, area: &Area) -> [f64; 3] {
    let l = area.local(q) / 0.9;
    let joint = l.x.rem_euclid(1.0) < 0.04 || l.y.rem_euclid(1.0) < 0.04;
    let slab = unit(hash3(area.seed, l.x.floor() as i64, l.y.floor() as i64, 0));
    let k = if joint { 0.66 } else { 1.0 + 0.16 * (slab - 0.5) + 0.1 * grain(world, q, 140, 0.06) };
    let stain = 1.0 + 0.12 * fbm2(area.seed ^ 5, q / 6.0, 3, 2.0, 0.5);
    clamp01(scale(srgb(196, 188, 172), k * stain))
}

fn dirt_track(world: &World, q: DVec2, hit: RoadHit) -> [f64; 3] {
    let base = srgb(128, 104, 76);
    let mut c = scale(base, 1.0 + 0.3 * grain(world, q, 20, 0.07) + 0.15 * fbm2(world.texture_seeds.s(21), q / 4.0, 3, 2.0, 0.5));
    let a = hit.signed.abs();
    if (a - 0.8).abs() < 0.28 {
        c = scale(c, 0.78);
    }
    if a < 0.3 {
        c = mix(c, grass(world, q, srgb(96, 110, 56)), 0.7);
    }
    clamp01(c)
}

fn sidewalk(world: &World, q: DVec2, hit: RoadHit, half_width: f64) -> [f64; 3] {
    let d = hit.signed.abs() - half_width;
    if d < 0.25 {
        return clamp01(scale(srgb(190, 188, 182), 1.0 + 0.1 * grain(world, q, 30, 0.1)));
    }
    let (a, b) = (hit.along / 1.6, d / 1.6);
    let tile = hash3(world.texture_seeds.s(31), a.floor() as i64, b.floor() as i64, 3);
    let joint = a.rem_euclid(1.0) < 0.035 || b.rem_euclid(1.0) < 0.035;
    let k = if joint { 0.6 } else { 1.0 + 0.16 * (unit(tile) - 0.5) + 0.12 * grain(world, q, 32, 0.08) };
    clamp01(scale(srgb(168, 164, 156), k))
}

fn grass(world: &World, q: DVec2, base: [f64; 3]) -> [f64; 3] {
    let ts = world.texture_seeds;
    let dry = srgb(150, 138, 82);
    let hue = fbm2(ts.s(40), q / 22.0, 3, 2.0, 0.5);
    let mut c = mix(base, dry, smoothstep(0.15, 0.7, hue) * 0.45);
    // Worn and dry spots at metre scale, tufts below it.
    let worn = fbm2(ts.s(45), q / 4.0, 3, 2.0, 0.5);
    c = mix(c, dry, smoothstep(0.3, 0.6, worn) * 0.6);
    let k = 1.0 + 0.45 * fbm2(ts.s(41), q / 2.5, 4, 2.0, 0.6) + 0.2 * grain(world, q, 42, 0.3);
    c = scale(c, k);
    let cell = cellular2(ts.s(43), q / 1.2);
    if cell.f1 < 0.22 {
        let v = unit(hash3(ts.s(44), cell.cell.0, cell.cell.1, 0));
        if v < 0.12 {
            c = mix(c, srgb(226, 214, 120), 0.8);
        } else if v < 0.35 {
            c = scale(c, 0.5);
        }
    }
    clamp01(c)
}

fn soil(world: &World, q: DVec2, cell: (i64, i64)) -> [f64; 3] {
    let ts = world.texture_seeds;
    let h = hash3(ts.s(50), cell.0, cell.1, 0);
    let dir = DVec2::from_angle(unit(h) * std::f64::consts::PI);
    let base = mix(srgb(118, 86, 60), srgb(150, 120, 88), unit(mix64(h)));
    let warp = 2.0 * value2(ts.s(51), q / 5.0);
    let furrow = (std::f64::consts::TAU * q.dot(dir.perp()) / 0.9 + warp).sin();
    // Moisture and tilth vary within a field at metre to decametre scales; stones and clods below.
    let patches = fbm2(ts.s(53), q / 9.0, 4, 2.0, 0.55);
    let k = 1.0 + 0.1 * furrow + 0.22 * grain(world, q, 52, 0.14) + 0.3 * patches;
    let mut c = scale(base, k);
    let stone = cellular2(ts.s(54), q / 0.8);
    if stone.f1 < 0.1 {
        c = scale(c, if unit(hash3(ts.s(55), stone.cell.0, stone.cell.1, 0)) < 0.5 { 1.45 } else { 0.7 });
    }
    clamp01(c)
}

fn crop(world: &World, q: DVec2, cell: (i64, i64)) -> [f64; 3] {
    let ts = world.texture_seeds;
    let h = hash3(ts.s(60), cell.0, cell.1, 0);
    let dir = DVec2::from_angle(unit(h) * std::f64::consts::PI);
    let green = mix(srgb(78, 118, 38), srgb(150, 146, 62), unit(mix64(h)));
    let earth = soil(world, q, cell);
    let row = (std::f64::consts::TAU * q.dot(dir.perp()) / 0.75).sin();
    let plants = 0.5 + 0.5 * value2(ts.s(61), q / 0.3);
    // Growth is uneven: thin patches show the soil, lush ones are darker.
    let growth = fbm2(ts.s(62), q / 7.0, 4, 2.0, 0.55);
    let t = (smoothstep(-0.5, 0.6, row) * (0.45 + 0.35 * plants) + 0.5 * growth).clamp(0.0, 1.0);
    let c = mix(earth, green, t);
    clamp01(scale(c, 1.0 - 0.25 * growth + 0.1 * grain(world, q, 63, 0.12)))
}

fn pavers(world: &World, q: DVec2, cell: (i64, i64)) -> [f64; 3] {
    let ts = world.texture_seeds;
    let h = hash3(ts.s(70), cell.0, cell.1, 0);
    let dir = DVec2::from_angle(unit(h) * std::f64::consts::FRAC_PI_2);
    let size = 0.6 + 0.6 * unit(mix64(h));
    let (a, b) = (q.dot(dir) / size, q.dot(dir.perp()) / size);
    let base = mix(srgb(176, 170, 160), srgb(150, 140, 130), unit(mix64(mix64(h))));
    let joint = a.rem_euclid(1.0) < 0.05 || b.rem_euclid(1.0) < 0.05;
    let tile = unit(hash3(ts.s(71), a.floor() as i64, b.floor() as i64, 0));
    let k = if joint { 0.62 } else { 1.0 + 0.2 * (tile - 0.5) + 0.1 * grain(world, q, 72, 0.06) };
    let stain = 1.0 + 0.12 * fbm2(ts.s(73), q / 8.0, 3, 2.0, 0.5);
    clamp01(scale(base, k * stain))
}

fn parking(world: &World, q: DVec2, cell: (i64, i64)) -> [f64; 3] {
    let h = hash3(world.texture_seeds.s(80), cell.0, cell.1, 0);
    let dir = DVec2::from_angle(unit(h) * std::f64::consts::PI);
    let c = scale(srgb(82, 82, 84), 1.0 + 0.2 * grain(world, q, 81, 0.09) + 0.15 * fbm2(world.texture_seeds.s(82), q / 5.0, 3, 2.0, 0.5));
    let (a, b) = (q.dot(dir), q.dot(dir.perp()));
    let line = (a / 2.6).rem_euclid(1.0) < 0.05 && b.rem_euclid(13.0) < 5.0;
    clamp01(if line { mix(c, srgb(220, 220, 210), 0.85) } else { c })
}

fn gravel(world: &World, q: DVec2) -> [f64; 3] {
    let c = srgb(166, 156, 140);
    let pebble = cellular2(world.texture_seeds.s(90), q / 0.09);
    let k = 1.0 + 0.35 * grain(world, q, 91, 0.05) + 0.25 * (pebble.f1 - 0.4) + 0.1 * fbm2(world.texture_seeds.s(92), q / 6.0, 3, 2.0, 0.5);
    clamp01(scale(c, k))
}

fn forest_floor(world: &World, q: DVec2) -> [f64; 3] {
    let c = mix(srgb(72, 62, 40), srgb(60, 78, 40), 0.5 + 0.5 * fbm2(world.texture_seeds.s(100), q / 3.0, 3, 2.0, 0.5));
    clamp01(scale(c, 1.0 + 0.3 * grain(world, q, 101, 0.12)))
}

/// The part of `b` that contains `q` (the first part otherwise).
fn part_at(b: &Building, q: DVec2) -> usize {
    b.parts.iter().position(|f| f.contains(q, 0.05)).unwrap_or(0)
}

/// Roof albedo at a world point with face normal `n`.
pub(super) fn roof(b: &Building, p: DVec3, n: DVec3) -> [f64; 3] {
    let q = p.truncate();
    let k = part_at(b, q);
    let f = b.parts[k].long_axis_first();
    let d = q - f.centre;
    let (s, t) = (d.dot(f.axis), d.dot(f.axis.perp()));
    // Distance to the nearest roof edge: the outline's, or the court's round a courtyard.
    let mut edge_m = (f.half.x - s.abs()).min(f.half.y - t.abs());
    if let Some(w) = b.court_of(k) {
        edge_m = edge_m.min((s.abs() - (f.half.x - w)).max(t.abs() - (f.half.y - w)));
    }
    let parapet = b.parapet_height() > 0.0;
    if parapet && edge_m < PARAPET_WIDTH_M + 1e-6 {
        // Coping stones on the parapet.
        let coping = mix(b.wall_color, srgb(204, 202, 194), 0.5);
        return clamp01(scale(coping, 1.0 + 0.08 * value2(b.seed ^ 15, q / 0.1)));
    }
    // Courses run across the slope: along the ridge on the main slopes, across it on hip ends.
    let hip_end = n.truncate().dot(f.axis).abs() > n.truncate().dot(f.axis.perp()).abs();
    let (along, across) = if hip_end { (t, s.abs()) } else { (s, t.abs()) };
    let seed = b.seed;
    let fine = value2(seed ^ 1, q / 0.07);
    // Weathering: moss, dirt and sun bleaching at metre scale on every roof.
    let c = scale(b.roof_color, 1.0 + 0.22 * fbm2(seed ^ 11, q / 2.0, 3, 2.0, 0.55));
    // Skylights, hatches and vents on a 2.5 m grid of roof cells (dark glass in a light frame).
    let (ca, cb) = ((along / 2.5).floor(), (across / 2.5).floor());
    let cell_hash = unit(hash3(seed ^ 12, ca as i64, cb as i64, 0));
    let (fa, fb) = ((along / 2.5).rem_euclid(1.0), (across / 2.5).rem_euclid(1.0));
    let plain = matches!(b.roof_material, RoofMaterial::Concrete | RoofMaterial::Gravel | RoofMaterial::Metal);
    let margin_ok = edge_m > 1.0 && plain;
    if margin_ok && !hip_end && cell_hash < 0.07 && (0.2..0.8).contains(&fa) && (0.25..0.75).contains(&fb) {
        let frame = !(0.26..0.74).contains(&fa) || !(0.31..0.69).contains(&fb);
        return if frame { srgb(200, 200, 196) } else { scale(srgb(30, 36, 46), 1.0 + 0.3 * fine) };
    }
    // Dirt gathers along the foot of a parapet.
    let gutter = if parapet && edge_m < PARAPET_WIDTH_M + 0.35 { 0.78 } else { 1.0 };
    let out = match b.roof_material {
        RoofMaterial::Concrete => {
            let joint = (s / 2.5).rem_euclid(1.0) < 0.09 || (t / 2.5).rem_euclid(1.0) < 0.09;
            let edge = !parapet && edge_m < 0.45;
            let stain = 1.0 - 0.35 * smoothstep(0.1, 0.5, fbm2(seed ^ 2, q / 5.0, 4, 2.0, 0.55));
            let slab = unit(hash3(seed ^ 3, (s / 2.5).floor() as i64, (t / 2.5).floor() as i64, 0));
            let k = if edge { 1.15 } else if joint { 0.7 } else { 1.0 + 0.14 * (slab - 0.5) + 0.12 * fine };
            scale(c, k * stain * clutter(seed, q))
        }
        RoofMaterial::Gravel => {
            let k = 1.0 + 0.3 * fine + 0.25 * fbm2(seed ^ 4, q / 1.2, 4, 2.0, 0.55);
            scale(c, k * (1.0 - 0.3 * smoothstep(0.2, 0.5, fbm2(seed ^ 5, q / 6.0, 3, 2.0, 0.5))) * clutter(seed, q))
        }
        RoofMaterial::Tiles | RoofMaterial::Shingles => {
            let (course_m, tile_m, var) =
                if b.roof_material == RoofMaterial::Tiles { (0.34, 0.28, 0.22) } else { (0.2, 0.34, 0.3) };
            let course = (across / course_m).floor();
            let pos = (across / course_m).rem_euclid(1.0);
            let tile = ((along + course * 0.37 * tile_m) / tile_m).floor();
            let h = unit(hash3(seed, course as i64, tile as i64, 5));
            let shadow = if pos > 0.84 { 0.62 } else { 1.0 };
            scale(c, (1.0 + var * (h - 0.5) + 0.1 * fine) * shadow)
        }
        RoofMaterial::Metal => {
            let seam = (along / 0.55).rem_euclid(1.0) < 0.07;
            let streak = value2(seed ^ 6, DVec2::new(along / 0.4, across / 4.0));
            scale(c, if seam { 1.22 } else { 1.0 + 0.1 * streak + 0.06 * fine })
        }
        RoofMaterial::Glass => {
            // Mullions on a 1.5 x 3 m grid over a smooth sky reflection (a slow gradient, no texture).
            let mullion = (along / 1.5).rem_euclid(1.0) < 0.05 || (across / 3.0).rem_euclid(1.0) < 0.03;
            if mullion {
                srgb(70, 74, 78)
            } else {
                scale(b.roof_color, 1.0 + 0.05 * value2(seed ^ 16, q / 25.0))
            }
        }
        RoofMaterial::Green => {
            // Sedum patches (green, reddish in spots), moss and bare substrate, dense at the pixel scale.
            let patch = fbm2(seed ^ 17, q / 0.9, 4, 2.0, 0.6);
            let red = smoothstep(0.25, 0.55, fbm2(seed ^ 18, q / 2.5, 3, 2.0, 0.5));
            let base = mix(b.roof_color, srgb(126, 84, 66), red);
            let bare = smoothstep(0.35, 0.6, value2(seed ^ 19, q / 3.0));
            let k = 1.0 + 0.45 * patch + 0.35 * value2(seed ^ 20, q / 0.18);
            mix(scale(base, k.max(0.2)), srgb(120, 108, 92), 0.5 * bare)
        }
        RoofMaterial::Solar => {
            // Panel rows 1.1 m deep with 0.5 m walkways along the long axis, 1.7 m panels, light frames.
            let row = (across / 1.6).rem_euclid(1.0);
            let panel = (along / 1.75).rem_euclid(1.0);
            if edge_m > 1.2 && row < 0.68 {
                if !(0.03..=0.65).contains(&row) || panel < 0.02 {
                    srgb(178, 180, 182)
                } else {
                    let cell = (across / 0.16).rem_euclid(1.0) < 0.08 || (along / 0.16).rem_euclid(1.0) < 0.08;
                    scale(srgb(22, 28, 44), if cell { 1.6 } else { 1.0 + 0.15 * fine })
                }
            } else {
                scale(c, (1.0 + 0.14 * fine) * clutter(seed, q))
            }
        }
    };
    clamp01(scale(out, gutter))
}

/// Vents, drains, patches and puddle stains scattered over a flat roof: small dark or light spots.
fn clutter(seed: u64, q: DVec2) -> f64 {
    let cell = cellular2(seed ^ 13, q / 1.6);
    if cell.f1 * 1.6 > 0.32 {
        return 1.0;
    }
    match (unit(hash3(seed ^ 14, cell.cell.0, cell.cell.1, 0)) * 10.0) as u32 {
        0..=2 => 0.45,
        3 => 1.35,
        _ => 1.0,
    }
}

/// Wall albedo (windows on a storey grid) at a world point with face normal `n`.
pub(super) fn wall(b: &Building, p: DVec3, n: DVec3) -> [f64; 3] {
    let along = p.x * -n.y + p.y * n.x;
    let storey = (p.z - b.base_z - 0.6) / b.storey_m;
    let in_storey = storey.rem_euclid(1.0);
    let bay = (along / 3.1).rem_euclid(1.0);
    let below_eave = p.z < b.eave_z - 0.6;
    let grain = value2(b.seed ^ 7, DVec2::new(along, p.z) / 0.25);
    if storey >= 0.0 && below_eave && (0.3..0.82).contains(&in_storey) && (0.22..0.78).contains(&bay) {
        let glass = srgb(40, 48, 58);
        return clamp01(scale(glass, 1.0 + 0.4 * value2(b.seed ^ 8, DVec2::new(along, p.z) / 1.5)));
    }
    clamp01(scale(b.wall_color, 1.0 + 0.1 * grain))
}

/// Canopy albedo: leaf clumps with darker gaps.
pub(super) fn canopy(t: &Tree, p: DVec3) -> [f64; 3] {
    let clumps = fbm3(t.seed, p / 1.1, 3, 2.0, 0.55);
    let leaves = value3(t.seed ^ 9, p / 0.3);
    let twigs = value3(t.seed ^ 21, p / 0.14);
    let mut k = 1.0 + 0.7 * clumps + 0.4 * leaves + 0.25 * twigs;
    // Gaps between leaf clumps see into the shaded crown: much darker.
    if clumps < -0.3 {
        k *= 0.35;
    }
    // Sunlit tops of clumps are lighter and yellower.
    let c = if clumps > 0.35 { mix(t.color, srgb(150, 160, 70), 0.25) } else { t.color };
    clamp01(scale(c, k.max(0.06)))
}

/// Car paintwork, with dark tyres and bumpers low on the sides.
pub(super) fn car_paint(c: &Car, p: DVec3, n: DVec3) -> [f64; 3] {
    if p.z - c.ground_z < 0.4 && n.z.abs() < 0.5 {
        return srgb(30, 30, 32);
    }
    clamp01(scale(c.color, 1.0 + 0.04 * value2(c.seed, p.truncate() / 0.2)))
}

/// Car windows: dark glass with soft reflections.
pub(super) fn car_window(c: &Car, p: DVec3) -> [f64; 3] {
    clamp01(scale(srgb(24, 30, 38), 1.0 + 0.3 * value2(c.seed ^ 3, DVec2::new(p.x + p.y, p.z) / 0.5)))
}

/// Bark albedo.
pub(super) fn trunk(t: &Tree, p: DVec3) -> [f64; 3] {
    clamp01(scale(srgb(92, 72, 52), 1.0 + 0.2 * value3(t.seed ^ 10, p / 0.15)))
}
