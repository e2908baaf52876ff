//! Scene layout: where the roads, ponds, buildings, trees, cars, lawns, car parks and plazas of an
//! urban, suburban, rural or campus world go.

mod elements;

use std::collections::HashMap;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use terramesh_mesh::glam::DVec2;

use super::cover::{Area, Cover, SHORE_BULGE};
use super::objects::{Building, Car, Footprint, Lobe, RoofMaterial, RoofShape, Tree};
use super::roads::{Road, RoadNetwork, RoadSurface, segment_distance};
use super::terrain::Heightfield;
use super::{Rect, SceneKind};
use crate::noise;

/// sRGB 8-bit colour to linear RGB.
pub fn srgb(r: u8, g: u8, b: u8) -> [f64; 3] {
    [r, g, b].map(|c| {
        let c = c as f64 / 255.0;
        if c <= 0.04045 { c / 12.92 } else { ((c + 0.055) / 1.055).powf(2.4) }
    })
}

fn jitter(rng: &mut ChaCha8Rng, c: [f64; 3], amount: f64) -> [f64; 3] {
    let k = 1.0 + rng.random_range(-amount..amount);
    c.map(|v| (v * k * (1.0 + rng.random_range(-0.3 * amount..0.3 * amount))).clamp(0.0, 1.0))
}

fn pick<T: Copy>(rng: &mut ChaCha8Rng, items: &[T]) -> T {
    items[rng.random_range(0..items.len())]
}

/// Keeps placed footprints in a uniform grid for overlap and clearance tests.
struct Placer<'a> {
    terrain: &'a Heightfield,
    roads: &'a RoadNetwork,
    extent: Rect,
    footprints: Vec<Footprint>,
    cells: HashMap<(i64, i64), Vec<usize>>,
    /// Footpaths across lawns (ends, half-width): no trunk stands on one.
    paths: Vec<([DVec2; 2], f64)>,
}

const CELL: f64 = 16.0;

impl<'a> Placer<'a> {
    fn new(terrain: &'a Heightfield, roads: &'a RoadNetwork, extent: Rect) -> Self {
        Self { terrain, roads, extent, footprints: Vec::new(), cells: HashMap::new(), paths: Vec::new() }
    }

    fn cells_of(r: Rect) -> impl Iterator<Item = (i64, i64)> {
        let (lo, hi) = ((r.min / CELL).floor(), (r.max / CELL).floor());
        (lo.y as i64..=hi.y as i64).flat_map(move |y| (lo.x as i64..=hi.x as i64).map(move |x| (x, y)))
    }

    /// Whether footprint `f` fits: centred inside the extent (the extent holds every view with a
    /// margin, so what sticks out is never seen, while lots cut off by it would leave the edges of
    /// the views empty), `margin` away from placed footprints and `road_margin` beyond every road's
    /// pavement.
    fn fits(&self, f: &Footprint, margin: f64, road_margin: f64) -> bool {
        let b = f.bounds();
        if !self.extent.contains(f.centre) {
            return false;
        }
        let grown = b.expand(margin);
        for key in Self::cells_of(grown) {
            if self.cells.get(&key).is_some_and(|ids| ids.iter().any(|&i| self.footprints[i].overlaps(f, margin * 0.5))) {
                return false;
            }
        }
        // Sample the outline and the interior every few metres against the roads.
        let c = f.corners();
        let mut probes = vec![f.centre];
        for k in 0..4 {
            let (p, q) = (c[k], c[(k + 1) % 4]);
            let n = (p.distance(q) / 3.0).ceil().max(1.0) as usize;
            probes.extend((0..n).map(|t| p.lerp(q, t as f64 / n as f64)));
            probes.push(p.lerp(f.centre, 0.5));
        }
        probes.iter().all(|&p| self.roads.clearance(p, road_margin + 1.0).is_none_or(|cl| cl >= road_margin))
    }

    fn add(&mut self, f: Footprint) {
        let i = self.footprints.len();
        for key in Self::cells_of(f.bounds()) {
            self.cells.entry(key).or_default().push(i);
        }
        self.footprints.push(f);
    }

    /// Whether a trunk at `p` stays off carriageways and `margin` clear of every building.
    fn tree_fits(&self, p: DVec2, margin: f64) -> bool {
        if !self.extent.contains(p) {
            return false;
        }
        if self.roads.nearest(p).is_some_and(|h| h.distance < self.roads.roads[h.road].half_width + 0.8) {
            return false;
        }
        if self.paths.iter().any(|([a, b], hw)| segment_distance(p, *a, *b).0 < hw + 0.8) {
            return false;
        }
        let probe = Rect { min: p - margin, max: p + margin };
        Self::cells_of(probe).all(|key| {
            self.cells.get(&key).is_none_or(|ids| ids.iter().all(|&i| !self.footprints[i].contains(p, margin)))
        })
    }
}

/// Everything a scene layout decides.
pub(super) struct Layout {
    pub roads: Vec<Road>,
    pub buildings: Vec<Building>,
    pub trees: Vec<Tree>,
    pub cars: Vec<Car>,
    /// Land cover, ponds first.
    pub areas: Vec<Area>,
}

/// Cell size of the rural field pattern (metres); the land cover uses the same cells.
pub const FIELD_SIZE: f64 = 75.0;
/// Wavelength of the rural woodland pattern (metres).
pub const WOOD_SCALE: f64 = 140.0;
/// Threshold of the woodland noise above which the ground is woodland.
pub const WOOD_LEVEL: f64 = 0.28;

/// Seeds of the patterns that the layout and the land cover share.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PatternSeeds {
    /// Rural field cells ([`noise::cellular2`] at [`FIELD_SIZE`]).
    pub fields: u64,
    /// Rural woodland ([`noise::fbm2`] at [`WOOD_SCALE`]).
    pub woods: u64,
}

/// What is decided before the terrain is sampled: the roads and the ponds (whose water level the
/// terrain is flattened to).
pub(super) struct Plan {
    roads: RoadPlan,
    /// Water areas.
    pub ponds: Vec<Area>,
}

/// Plans the roads and ponds of a scene of `kind` over `extent`; `height` is the terrain before the
/// ponds are cut in.
pub(super) fn plan(kind: SceneKind, extent: Rect, height: &dyn Fn(DVec2) -> f64, rng: &mut ChaCha8Rng) -> Plan {
    let roads = match kind {
        SceneKind::Urban => grid_plan(extent, rng, (75.0, 115.0), (65.0, 100.0), (5.0, 7.0), 3.0, 0.25),
        SceneKind::Suburban => grid_plan(extent, rng, (160.0, 240.0), (55.0, 75.0), (3.5, 4.5), 1.5, 0.15),
        SceneKind::Rural => RoadPlan { roads: rural_roads(extent, rng), grid: None },
        SceneKind::Campus => grid_plan(extent, rng, (150.0, 230.0), (130.0, 200.0), (3.0, 3.8), 2.0, 0.3),
    };
    // (expected ponds per hectare, at least this chance of one, radius range in metres).
    let (per_ha, chance, radius) = match kind {
        SceneKind::Urban => (0.0, 0.25, (8.0, 16.0)),
        SceneKind::Suburban => (0.0, 0.3, (6.0, 14.0)),
        SceneKind::Rural => (0.12, 0.5, (10.0, 28.0)),
        SceneKind::Campus => (0.0, 0.6, (8.0, 18.0)),
    };
    let network = RoadNetwork::new(roads.roads.clone(), 12.0);
    let wanted = (per_ha * extent.area() / 1e4).floor() as usize + usize::from(rng.random_bool(chance));
    let mut ponds: Vec<Area> = Vec::new();
    for _ in 0..wanted {
        for _ in 0..32 {
            let r = rng.random_range(radius.0..radius.1);
            let half = DVec2::new(r, r * rng.random_range(0.55..1.0)) * SHORE_BULGE;
            let reach = half.x * (1.0 + super::BANK) + 2.0;
            let inner = extent.expand(-reach);
            if inner.area() <= 0.0 {
                break;
            }
            let centre = DVec2::new(rng.random_range(inner.min.x..inner.max.x), rng.random_range(inner.min.y..inner.max.y));
            let axis = DVec2::from_angle(rng.random_range(0.0..std::f64::consts::PI));
            let seed = rng.random();
            let clear = network.clearance(centre, reach + 1.0).is_none_or(|c| c >= reach)
                && ponds.iter().all(|o| o.shape.centre.distance(centre) > reach + o.shape.half.x * (1.0 + super::BANK) + 4.0);
            if !clear {
                continue;
            }
            // The water lies a little below the lowest ground round it.
            let shape = Footprint { centre, axis, half };
            let level_m = (0..49)
                .map(|k| {
                    let (a, b) = ((k % 7) as f64 / 3.0 - 1.0, (k / 7) as f64 / 3.0 - 1.0);
                    height(centre + axis * a * half.x + axis.perp() * b * half.y)
                })
                .fold(f64::INFINITY, f64::min)
                - 0.25;
            ponds.push(Area { shape, cover: Cover::Water { level_m }, seed });
            break;
        }
    }
    Plan { roads, ponds }
}

/// Share of flat roofs that get a parapet, share of conifers among new trees, and kerbside cars per
/// 6 m of kerb, by scene kind.
fn habits(kind: SceneKind) -> (f64, f64, f64) {
    match kind {
        SceneKind::Urban => (0.75, 0.03, 0.35),
        SceneKind::Suburban => (0.4, 0.1, 0.15),
        SceneKind::Rural => (0.3, 0.25, 0.0),
        SceneKind::Campus => (0.85, 0.1, 0.12),
    }
}

/// Lays out a scene of `kind` planned by `plan` over `extent` on `terrain`.
pub(super) fn layout(
    kind: SceneKind,
    plan: Plan,
    extent: Rect,
    terrain: &Heightfield,
    max_building_m: f64,
    seeds: PatternSeeds,
    rng: &mut ChaCha8Rng,
) -> Layout {
    let Plan { roads: plan, ponds } = plan;
    let network = RoadNetwork::new(plan.roads.clone(), 12.0);
    let mut placer = Placer::new(terrain, &network, extent.expand(-2.0));
    // Nothing stands in the water or within a metre of it.
    for p in &ponds {
        placer.add(Footprint { half: super::cover::Pond::of(p).water_half() + 1.0, ..p.shape });
    }
    let (parapet_share, conifer_share, kerb_cars) = habits(kind);
    let mut out = Layout { roads: Vec::new(), buildings: Vec::new(), trees: Vec::new(), cars: Vec::new(), areas: ponds };
    let ponds: Vec<Footprint> = out.areas.iter().map(|a| Footprint { half: super::cover::Pond::of(a).water_half(), ..a.shape }).collect();
    let mut builder = Gen {
        rng,
        max_building_m,
        parapet_share,
        conifer_share,
        ponds,
        buildings: &mut out.buildings,
        trees: &mut out.trees,
        cars: &mut out.cars,
        areas: &mut out.areas,
    };
    match (kind, plan.grid) {
        (SceneKind::Urban, Some(grid)) => builder.urban(&mut placer, &plan.roads, grid),
        (SceneKind::Suburban, Some(grid)) => builder.suburban(&mut placer, &plan.roads, grid),
        (SceneKind::Campus, Some(grid)) => builder.campus(&mut placer, &plan.roads, grid),
        _ => builder.rural(&mut placer, &plan.roads, seeds),
    }
    builder.kerb_cars(&placer, &plan.roads, kerb_cars);
    out.roads = plan.roads;
    out
}

/// Roads and, for grid layouts, the grid they follow.
struct RoadPlan {
    roads: Vec<Road>,
    grid: Option<Grid>,
}

/// A rotated street grid: roads at t = ov + k pv (running along u) and s = ou + k pu (along v).
#[derive(Clone, Copy)]
struct Grid {
    axes: Axes,
    pu: f64,
    pv: f64,
    ou: f64,
    ov: f64,
    /// Half-width of the widest road plus its pavement.
    reach: f64,
}

/// A frame of two perpendicular unit axes for grid layouts.
#[derive(Clone, Copy)]
struct Axes {
    u: DVec2,
    v: DVec2,
}

impl Axes {
    fn random(rng: &mut ChaCha8Rng) -> Self {
        let u = DVec2::from_angle(rng.random_range(0.0..std::f64::consts::PI));
        Self { u, v: u.perp() }
    }

    /// Range of the extent's corners projected on `a`.
    fn span(extent: Rect, a: DVec2) -> (f64, f64) {
        let cs = [extent.min, DVec2::new(extent.max.x, extent.min.y), extent.max, DVec2::new(extent.min.x, extent.max.y)];
        cs.iter().map(|c| c.dot(a)).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)))
    }

    fn point(&self, s: f64, t: f64) -> DVec2 {
        self.u * s + self.v * t
    }
}

/// Grid coordinates of the lines `offset + k * pitch` that cross [lo, hi].
fn grid_lines(lo: f64, hi: f64, pitch: f64, offset: f64) -> Vec<f64> {
    let k0 = ((lo - offset) / pitch).floor() as i64;
    let k1 = ((hi - offset) / pitch).ceil() as i64;
    (k0..=k1).map(|k| offset + k as f64 * pitch).collect()
}

fn grid_plan(
    extent: Rect,
    rng: &mut ChaCha8Rng,
    pitch_u: (f64, f64),
    pitch_v: (f64, f64),
    half_widths: (f64, f64),
    sidewalk: f64,
    new_asphalt: f64,
) -> RoadPlan {
    let axes = Axes::random(rng);
    let (pu, pv) = (rng.random_range(pitch_u.0..pitch_u.1), rng.random_range(pitch_v.0..pitch_v.1));
    let (ou, ov) = (rng.random_range(0.0..pu), rng.random_range(0.0..pv));
    let (su, sv) = (Axes::span(extent, axes.u), Axes::span(extent, axes.v));
    let mut roads = Vec::new();
    // Every third road is a wider avenue.
    for (k, t) in grid_lines(sv.0, sv.1, pv, ov).into_iter().enumerate() {
        let hw = if k % 3 == 0 { half_widths.1 } else { half_widths.0 };
        let pts = vec![axes.point(su.0 - 20.0, t), axes.point(su.1 + 20.0, t)];
        let surface = if rng.random_bool(new_asphalt) { RoadSurface::NewAsphalt } else { RoadSurface::Asphalt };
        roads.push(Road::new(pts, hw, sidewalk, surface));
    }
    for (k, s) in grid_lines(su.0, su.1, pu, ou).into_iter().enumerate() {
        let hw = if k % 3 == 1 { half_widths.1 } else { half_widths.0 };
        let pts = vec![axes.point(s, sv.0 - 20.0), axes.point(s, sv.1 + 20.0)];
        let surface = if rng.random_bool(new_asphalt) { RoadSurface::NewAsphalt } else { RoadSurface::Asphalt };
        roads.push(Road::new(pts, hw, sidewalk, surface));
    }
    RoadPlan { roads, grid: Some(Grid { axes, pu, pv, ou, ov, reach: half_widths.1 + sidewalk }) }
}

/// A winding road: a random walk of the heading, entering on one side of the extent.
fn winding_road(extent: Rect, rng: &mut ChaCha8Rng, half_width: f64, surface: RoadSurface) -> Road {
    let c = extent.centre();
    let size = extent.max - extent.min;
    let heading0 = rng.random_range(0.0..std::f64::consts::TAU);
    let dir0 = DVec2::from_angle(heading0);
    // Start outside the extent, aimed roughly at a point near the centre.
    let aim = c + DVec2::new(rng.random_range(-0.3..0.3) * size.x, rng.random_range(-0.3..0.3) * size.y);
    let reach = size.length();
    let mut p = aim - dir0 * reach * 0.6;
    let mut heading = heading0;
    let mut turn = 0.0f64;
    let mut pts = vec![p];
    let step = 8.0;
    for _ in 0..((reach * 1.3) / step) as usize {
        turn = 0.85 * turn + rng.random_range(-0.05..0.05);
        heading += turn;
        // Pull back toward the original direction so the road crosses the area.
        heading += 0.05 * (heading0 - heading);
        p += DVec2::from_angle(heading) * step;
        pts.push(p);
    }
    Road::new(pts, half_width, 0.0, surface)
}

fn rural_roads(extent: Rect, rng: &mut ChaCha8Rng) -> Vec<Road> {
    let hw = rng.random_range(2.8..3.6);
    let mut roads = vec![winding_road(extent, rng, hw, RoadSurface::Asphalt)];
    let area = extent.area();
    let tracks = 1 + (area / 150_000.0) as usize;
    for _ in 0..tracks {
        let hw = rng.random_range(1.4..2.0);
        roads.push(winding_road(extent, rng, hw, RoadSurface::Dirt));
    }
    roads
}

struct Gen<'r, 'o> {
    rng: &'r mut ChaCha8Rng,
    max_building_m: f64,
    /// Share of flat roofs with a parapet.
    parapet_share: f64,
    /// Share of conifers among new trees.
    conifer_share: f64,
    /// Rectangles round the water of the ponds (an urban block over one becomes a park).
    ponds: Vec<Footprint>,
    buildings: &'o mut Vec<Building>,
    trees: &'o mut Vec<Tree>,
    cars: &'o mut Vec<Car>,
    areas: &'o mut Vec<Area>,
}

const WALLS: [(u8, u8, u8); 7] =
    [(222, 212, 192), (200, 190, 168), (158, 88, 66), (176, 174, 170), (232, 230, 222), (190, 160, 120), (120, 118, 122)];
const TILES: [(u8, u8, u8); 5] = [(170, 82, 52), (126, 72, 52), (84, 88, 94), (150, 62, 46), (110, 100, 90)];
const METALS: [(u8, u8, u8); 5] = [(172, 176, 180), (92, 122, 100), (102, 116, 136), (142, 64, 52), (200, 202, 205)];
const SHINGLES: [(u8, u8, u8); 4] = [(72, 72, 76), (94, 78, 66), (62, 66, 82), (105, 60, 50)];
const CONCRETE: [(u8, u8, u8); 4] = [(160, 160, 156), (186, 184, 178), (132, 134, 136), (200, 196, 188)];
const GRAVEL: [(u8, u8, u8); 3] = [(162, 152, 138), (140, 140, 136), (178, 170, 160)];
const GREEN_ROOFS: [(u8, u8, u8); 3] = [(96, 112, 64), (118, 110, 70), (84, 100, 58)];
/// Sky reflected in glazing (the mirror image of a pale sky, sRGB).
const GLASS: [(u8, u8, u8); 3] = [(170, 186, 204), (150, 168, 190), (196, 204, 212)];
const LEAVES: [(u8, u8, u8); 7] = [(58, 88, 38), (70, 102, 44), (44, 74, 40), (86, 110, 50), (38, 62, 36), (96, 104, 46), (64, 96, 56)];
const NEEDLES: [(u8, u8, u8); 3] = [(34, 58, 40), (42, 66, 44), (30, 50, 38)];

impl Gen<'_, '_> {
    fn roof_material(&mut self, roof: RoofShape) -> (RoofMaterial, [f64; 3]) {
        let (m, c) = match roof {
            RoofShape::Flat => match self.rng.random_range(0..20) {
                0..=7 => (RoofMaterial::Concrete, pick(self.rng, &CONCRETE)),
                8..=12 => (RoofMaterial::Gravel, pick(self.rng, &GRAVEL)),
                13..=14 => (RoofMaterial::Green, pick(self.rng, &GREEN_ROOFS)),
                15..=16 => (RoofMaterial::Solar, pick(self.rng, &CONCRETE)),
                17 => (RoofMaterial::Metal, pick(self.rng, &METALS)),
                _ => (RoofMaterial::Glass, pick(self.rng, &GLASS)),
            },
            _ => match self.rng.random_range(0..10) {
                0..=4 => (RoofMaterial::Tiles, pick(self.rng, &TILES)),
                5..=7 => (RoofMaterial::Shingles, pick(self.rng, &SHINGLES)),
                _ => (RoofMaterial::Metal, pick(self.rng, &METALS)),
            },
        };
        let c = jitter(self.rng, srgb(c.0, c.1, c.2), 0.12);
        (m, c)
    }

    /// Creates a building over `parts`, `height` metres above the highest ground under it.
    fn building(&mut self, placer: &Placer<'_>, parts: Vec<Footprint>, height: f64, roof: RoofShape) -> Building {
        self.building_with(placer, parts, height, roof, None)
    }

    /// [`Gen::building`], round a court with wings `court_wing_m` deep when given. A flat roof gets a
    /// parapet with probability `parapet_share`.
    fn building_with(&mut self, placer: &Placer<'_>, parts: Vec<Footprint>, height: f64, roof: RoofShape, court_wing_m: Option<f64>) -> Building {
        let bounds = parts.iter().map(Footprint::bounds).reduce(Rect::union).unwrap_or(Rect::EMPTY);
        let (lo, hi) = placer.terrain.range_in(bounds).unwrap_or((0.0, 0.0));
        let (roof_material, roof_color) = self.roof_material(roof);
        let wall = pick(self.rng, &WALLS);
        let pitch = match roof {
            RoofShape::Flat => 0.0,
            _ => self.rng.random_range(20f64..42.0).to_radians().tan(),
        };
        let parapet_m = if roof == RoofShape::Flat && self.rng.random_bool(self.parapet_share) {
            self.rng.random_range(0.5..1.2)
        } else {
            0.0
        };
        let mut b = Building {
            parts,
            base_z: lo - 0.6,
            eave_z: hi + height.min(self.max_building_m),
            roof,
            pitch,
            parapet_m,
            court_wing_m,
            roof_material,
            roof_color,
            wall_color: jitter(self.rng, srgb(wall.0, wall.1, wall.2), 0.1),
            storey_m: self.rng.random_range(2.8..3.6),
            seed: self.rng.random(),
        };
        // Keep pitched roofs and parapets under the height cap too.
        let over = b.top_z() - (hi + self.max_building_m);
        if over > 0.0 {
            b.eave_z -= over;
        }
        b
    }

    /// Plants a tree at `p` whose crown is about `radius` wide and whose canopy top is exactly
    /// `height` above the ground (capped at the building height limit); a share of them are conifers
    /// (narrow and tall, one blob), the rest broadleaves with up to three extra crown lobes.
    fn tree(&mut self, placer: &Placer<'_>, p: DVec2, radius: f64, height: f64) {
        let height = height.min(self.max_building_m.max(6.0));
        let ground_z = placer.terrain.height_at(p);
        let conifer = self.rng.random_bool(self.conifer_share);
        let (radius, half_height, lobes, color) = if conifer {
            let r = (radius * self.rng.random_range(0.45..0.65)).max(1.2);
            let c = pick(self.rng, &NEEDLES);
            (r, (0.4 * height).max(1.6 * r), Vec::new(), c)
        } else {
            let hh = (radius * self.rng.random_range(0.65..1.05)).min(0.45 * height);
            let n = if radius > 2.5 { self.rng.random_range(0..=3) } else { self.rng.random_range(0..=1) };
            let lobes = (0..n)
                .map(|_| {
                    let dir = DVec2::from_angle(self.rng.random_range(0.0..std::f64::consts::TAU));
                    let d = radius * self.rng.random_range(0.35..0.7);
                    Lobe {
                        offset: (dir * d).extend(hh * self.rng.random_range(-0.35..0.25)),
                        scale: self.rng.random_range(0.5..0.8),
                    }
                })
                .collect();
            (radius, hh, lobes, pick(self.rng, &LEAVES))
        };
        let mut t = Tree {
            position: p,
            ground_z,
            crown_z: ground_z + (height - half_height).max(half_height + 0.5),
            radius,
            half_height,
            lobes,
            color: jitter(self.rng, srgb(color.0, color.1, color.2), 0.15),
            seed: self.rng.random(),
        };
        t.crown_z += ground_z + height - t.canopy_top_z();
        self.trees.push(t);
    }

    fn scatter_trees(&mut self, placer: &Placer<'_>, count: usize, radius: (f64, f64), height: (f64, f64)) {
        let e = placer.extent;
        for _ in 0..count {
            let p = DVec2::new(self.rng.random_range(e.min.x..e.max.x), self.rng.random_range(e.min.y..e.max.y));
            let r = self.rng.random_range(radius.0..radius.1);
            if placer.tree_fits(p, 0.6 * r) {
                let h = self.rng.random_range(height.0..height.1).max(2.2 * r);
                self.tree(placer, p, r, h);
            }
        }
    }

    /// Rooftop plant (stair houses, air handlers) on a flat roof: small boxes standing on it.
    fn rooftop_boxes(&mut self, host: &Footprint, roof_z: f64) {
        // Stair houses and air handlers, and smaller vents and condensers beside them.
        let n = self.rng.random_range(2..=6);
        for k in 0..n {
            let big = k < 2;
            let half = if big {
                DVec2::new(self.rng.random_range(1.0..3.2), self.rng.random_range(1.0..2.5))
            } else {
                DVec2::new(self.rng.random_range(0.4..1.2), self.rng.random_range(0.4..1.0))
            };
            let room = host.half - half - 0.8;
            if room.x <= 0.0 || room.y <= 0.0 {
                continue;
            }
            let off = DVec2::new(self.rng.random_range(-room.x..room.x), self.rng.random_range(-room.y..room.y));
            let centre = host.centre + host.axis * off.x + host.axis.perp() * off.y;
            let c = pick(self.rng, &CONCRETE);
            let color = jitter(self.rng, srgb(c.0, c.1, c.2), 0.1);
            self.buildings.push(Building {
                parts: vec![Footprint { centre, axis: host.axis, half }],
                base_z: roof_z - 0.05,
                eave_z: roof_z + if big { self.rng.random_range(1.2..3.5) } else { self.rng.random_range(0.6..1.6) },
                roof: RoofShape::Flat,
                pitch: 0.0,
                parapet_m: 0.0,
                court_wing_m: None,
                roof_material: RoofMaterial::Metal,
                roof_color: color,
                wall_color: color,
                storey_m: 100.0,
                seed: self.rng.random(),
            });
        }
    }

    fn urban(&mut self, placer: &mut Placer<'_>, roads: &[Road], grid: Grid) {
        let Grid { axes, pu, pv, ou, ov, reach } = grid;
        let (su, sv) = (Axes::span(placer.extent, axes.u), Axes::span(placer.extent, axes.v));
        let setback = reach + 1.0;
        for s0 in grid_lines(su.0, su.1, pu, ou) {
            for t0 in grid_lines(sv.0, sv.1, pv, ov) {
                let block = (s0 + setback, s0 + pu - setback, t0 + setback, t0 + pv - setback);
                let Some(whole) = elements::lot_footprint(axes, block, 0.0) else { continue };
                if self.over_pond(&whole) || self.rng.random_bool(0.12) {
                    self.lawn(placer, whole, 200.0, (8.0, 22.0));
                    continue;
                }
                let block_height = self.rng.random_range(12.0..42.0);
                // A perimeter block: one building round a courtyard.
                if whole.half.min_element() > 22.0 && self.rng.random_bool(0.15) {
                    let f = Footprint { half: whole.half - self.rng.random_range(0.5..2.0), ..whole };
                    let wing = self.rng.random_range(10.0..15.0f64).min(f.half.min_element() - 6.0);
                    let roof = if self.rng.random_bool(0.8) { RoofShape::Flat } else { RoofShape::Hipped };
                    let height = block_height * self.rng.random_range(0.7..1.1);
                    if self.courtyard_building(placer, f, wing, height, roof) {
                        continue;
                    }
                }
                let mut lots = Vec::new();
                split_lots(self.rng, block, (14.0, 34.0), &mut lots);
                for (a0, a1, b0, b1) in lots {
                    if self.rng.random_bool(0.1) {
                        continue;
                    }
                    if self.rng.random_bool(0.08) {
                        if let Some(f) = elements::lot_footprint(axes, (a0, a1, b0, b1), 1.0) {
                            self.car_park(placer, f, 0.4);
                        }
                        continue;
                    }
                    let sb = self.rng.random_range(0.4..2.5);
                    let half = DVec2::new((a1 - a0) / 2.0 - sb, (b1 - b0) / 2.0 - sb);
                    if half.x < 3.0 || half.y < 3.0 {
                        continue;
                    }
                    let centre = axes.point((a0 + a1) / 2.0, (b0 + b1) / 2.0);
                    let f = Footprint { centre, axis: axes.u, half };
                    if !placer.fits(&f, 0.5, 0.5) {
                        continue;
                    }
                    let roof = match self.rng.random_range(0..20) {
                        0..=13 => RoofShape::Flat,
                        14..=16 => RoofShape::Hipped,
                        _ => RoofShape::Gabled,
                    };
                    let height = if roof == RoofShape::Flat {
                        block_height * self.rng.random_range(0.6..1.35)
                    } else {
                        self.rng.random_range(8.0..16.0)
                    };
                    placer.add(f);
                    let mut main = f;
                    if roof == RoofShape::Flat && self.rng.random_bool(0.25) && half.x > 6.0 && half.y > 6.0 {
                        // A tower set back on a podium: the podium is a lower building on the full lot.
                        let podium = self.building(placer, vec![f], height * 0.4, RoofShape::Flat);
                        self.buildings.push(podium);
                        main = Footprint { half: half * self.rng.random_range(0.5..0.8), ..f };
                    }
                    let b = self.building(placer, vec![main], height, roof);
                    let (host, roof_z) = (b.parts[0], b.eave_z);
                    let flat = b.roof == RoofShape::Flat;
                    self.buildings.push(b);
                    if flat && self.rng.random_bool(0.85) {
                        self.rooftop_boxes(&host, roof_z);
                    }
                }
            }
        }
        self.street_trees(placer, roads, 0.7, (2.0, 3.8), (7.0, 13.0));
        let n = (placer.extent.area() / 2500.0) as usize;
        self.scatter_trees(placer, n, (2.0, 4.0), (6.0, 14.0));
    }

    fn suburban(&mut self, placer: &mut Placer<'_>, roads: &[Road], grid: Grid) {
        let Grid { axes, pv, .. } = grid;
        // Houses on both sides of every road that runs along u.
        for road in roads.iter().filter(|r| r.half_width > 0.0) {
            let (a, b) = (road.points[0], road.points[road.points.len() - 1]);
            let dir = (b - a).normalize_or_zero();
            if dir.dot(axes.u).abs() < 0.9 {
                continue;
            }
            let len = a.distance(b);
            for side in [-1.0, 1.0] {
                let mut s = self.rng.random_range(0.0..10.0);
                while s < len {
                    let width = self.rng.random_range(8.0..14.0);
                    let depth = self.rng.random_range(8.0..13.0);
                    let setback = road.reach() + self.rng.random_range(4.0..9.0) + depth / 2.0;
                    if setback + depth / 2.0 > pv / 2.0 - 1.0 {
                        s += width + 6.0;
                        continue;
                    }
                    let centre = a + dir * s + dir.perp() * side * setback;
                    let f = Footprint { centre, axis: dir, half: DVec2::new(width / 2.0, depth / 2.0) };
                    let mut parts = vec![f];
                    if self.rng.random_bool(0.3) {
                        // An L wing toward the back garden.
                        let wing_half = DVec2::new(self.rng.random_range(2.5..4.0), self.rng.random_range(3.0..5.0));
                        let end = if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
                        let wc = centre + dir * end * (f.half.x - wing_half.x)
                            + dir.perp() * side * (f.half.y + wing_half.y - 0.5);
                        parts.push(Footprint { centre: wc, axis: dir, half: wing_half });
                    }
                    if parts.iter().all(|p| placer.fits(p, 1.5, 1.0)) {
                        let roof = match self.rng.random_range(0..20) {
                            0..=10 => RoofShape::Gabled,
                            11..=18 => RoofShape::Hipped,
                            _ => RoofShape::Flat,
                        };
                        let height = if self.rng.random_bool(0.55) { 5.6 } else { 3.0 } + self.rng.random_range(-0.3..0.6);
                        for p in &parts {
                            placer.add(*p);
                        }
                        let b = self.building(placer, parts, height, roof);
                        self.buildings.push(b);
                        // A car on the drive beside the house, nose to the road.
                        if self.rng.random_bool(0.6) {
                            let end = if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
                            let c = a + dir * (s + end * (width / 2.0 + 1.7))
                                + dir.perp() * side * (road.reach() + self.rng.random_range(1.5..3.5) + 2.4);
                            let heading = dir.perp() * -side;
                            let drive = Footprint { centre: c, axis: heading, half: DVec2::new(2.5, 1.0) };
                            if placer.fits(&drive, 0.3, 0.3) {
                                placer.add(drive);
                                self.car(placer, c, heading);
                            }
                        }
                        // Garden trees (now and then an old, tall one) and the odd shed behind the house.
                        for _ in 0..self.rng.random_range(0..4) {
                            let back = centre
                                + dir * self.rng.random_range(-width..width)
                                + dir.perp() * side * (depth / 2.0 + self.rng.random_range(3.0..14.0));
                            let (r, h) = if self.rng.random_bool(0.1) {
                                (self.rng.random_range(4.0..6.5), self.rng.random_range(15.0..22.0))
                            } else {
                                (self.rng.random_range(1.8..4.2), self.rng.random_range(5.0..12.0))
                            };
                            if placer.tree_fits(back, 0.6 * r) {
                                self.tree(placer, back, r, h);
                            }
                        }
                        if self.rng.random_bool(0.25) {
                            let sc = centre + dir * self.rng.random_range(-width / 2.0..width / 2.0)
                                + dir.perp() * side * (depth / 2.0 + self.rng.random_range(6.0..10.0));
                            let shed = Footprint {
                                centre: sc,
                                axis: dir,
                                half: DVec2::new(self.rng.random_range(1.3..2.2), self.rng.random_range(1.0..1.8)),
                            };
                            if placer.fits(&shed, 1.0, 1.0) {
                                placer.add(shed);
                                let roof = if self.rng.random_bool(0.5) { RoofShape::Gabled } else { RoofShape::Flat };
                                let b = self.building(placer, vec![shed], 2.2, roof);
                                self.buildings.push(b);
                            }
                        }
                    }
                    s += width + self.rng.random_range(5.0..11.0);
                }
            }
        }
        let n = (placer.extent.area() / 900.0) as usize;
        self.scatter_trees(placer, n, (1.8, 4.5), (5.0, 16.0));
    }

    fn rural(&mut self, placer: &mut Placer<'_>, roads: &[Road], seeds: PatternSeeds) {
        let e = placer.extent;
        // Farmsteads next to the main road.
        let farms = 1 + (e.area() / 120_000.0) as usize;
        let main = &roads[0];
        // Along the stretch of the main road inside the extent (it starts and ends outside).
        let inside: Vec<usize> = (0..main.points.len() - 1).filter(|&k| e.contains(main.points[k])).collect();
        for _ in 0..if inside.is_empty() { 0 } else { farms } {
            let k = inside[self.rng.random_range(0..inside.len())];
            let (a, b) = (main.points[k], main.points[k + 1]);
            let dir = (b - a).normalize_or_zero();
            let side = if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let yard = a + dir.perp() * side * self.rng.random_range(25.0..45.0);
            if !e.contains(yard) {
                continue;
            }
            let axis = DVec2::from_angle(dir.to_angle() + self.rng.random_range(-0.15..0.15));
            for i in 0..self.rng.random_range(2..6) {
                let (half, height, roof) = if i == 0 {
                    (DVec2::new(self.rng.random_range(5.0..7.0), self.rng.random_range(4.0..5.5)), 5.5, RoofShape::Hipped)
                } else {
                    (
                        DVec2::new(self.rng.random_range(7.0..16.0), self.rng.random_range(5.0..9.0)),
                        self.rng.random_range(4.0..8.0),
                        RoofShape::Gabled,
                    )
                };
                for _ in 0..12 {
                    let off = DVec2::new(self.rng.random_range(-40.0..40.0), self.rng.random_range(-40.0..40.0));
                    let f = Footprint { centre: yard + axis * off.x + axis.perp() * off.y, axis, half };
                    if placer.fits(&f, 4.0, 3.0) {
                        placer.add(f);
                        let roof = if i > 0 && self.rng.random_bool(0.2) { RoofShape::Flat } else { roof };
                        let b = self.building(placer, vec![f], height, roof);
                        self.buildings.push(b);
                        // The farm's cars in the yard in front of the house.
                        for k in 0..if i == 0 { self.rng.random_range(0..=2) } else { 0 } {
                            let c = f.centre + axis.perp() * (f.half.y + 4.0) + axis * (k as f64 * 3.0 - 1.5);
                            let yard = Footprint { centre: c, axis: axis.perp(), half: DVec2::new(2.5, 1.0) };
                            if placer.fits(&yard, 0.3, 0.5) {
                                placer.add(yard);
                                self.car(placer, c, axis.perp());
                            }
                        }
                        break;
                    }
                }
            }
        }
        // Hedgerows on field borders, woods where a low-frequency field is high, and lone trees.
        let step = 4.5;
        let (nx, ny) = (((e.max.x - e.min.x) / step) as usize, ((e.max.y - e.min.y) / step) as usize);
        for iy in 0..ny {
            for ix in 0..nx {
                let p = e.min + DVec2::new(ix as f64 + self.rng.random_range(0.0..1.0), iy as f64 + self.rng.random_range(0.0..1.0)) * step;
                let cell = noise::cellular2(seeds.fields, p / FIELD_SIZE);
                let hedge = (cell.f2 - cell.f1) * FIELD_SIZE < 2.5;
                let wood = noise::fbm2(seeds.woods, p / WOOD_SCALE, 3, 2.0, 0.5) > WOOD_LEVEL;
                let chance = if wood { 0.85 } else if hedge { 0.5 } else { 0.008 };
                if self.rng.random_bool(chance) {
                    // Woodland of mixed age up to 25 m; hedgerow trees and lone field trees.
                    let (r, h) = if wood {
                        let h: f64 = self.rng.random_range(7.0..25.0);
                        ((0.18 * h + self.rng.random_range(-0.5..1.0)).clamp(2.0, 5.5), h)
                    } else if hedge {
                        (self.rng.random_range(2.0..4.0), self.rng.random_range(5.0..14.0))
                    } else {
                        (self.rng.random_range(3.5..6.5), self.rng.random_range(10.0..22.0))
                    };
                    if placer.tree_fits(p, 0.6 * r) {
                        self.tree(placer, p, r, h);
                    }
                }
            }
        }
    }
}

/// Splits the block (s0, s1, t0, t1) along its longer side until every lot is at most a random size
/// in `size` (metres) along both directions.
fn split_lots(rng: &mut ChaCha8Rng, block: (f64, f64, f64, f64), size: (f64, f64), out: &mut Vec<(f64, f64, f64, f64)>) {
    let (s0, s1, t0, t1) = block;
    let (ds, dt) = (s1 - s0, t1 - t0);
    if ds <= 0.0 || dt <= 0.0 {
        return;
    }
    let limit = rng.random_range(size.0..size.1);
    if ds <= limit && dt <= limit {
        out.push(block);
        return;
    }
    let f = rng.random_range(0.35..0.65);
    if ds >= dt {
        let m = s0 + ds * f;
        split_lots(rng, (s0, m, t0, t1), size, out);
        split_lots(rng, (m, s1, t0, t1), size, out);
    } else {
        let m = t0 + dt * f;
        split_lots(rng, (s0, s1, t0, m), size, out);
        split_lots(rng, (s0, s1, m, t1), size, out);
    }
}
