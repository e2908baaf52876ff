//! Procedural aerial worlds, deterministic by seed: terrain relief with hills and slopes, roads, buildings
//! of varied footprint, height and roof shape with sharp vertical walls (flat roofs with parapets,
//! gabled and hipped roofs, courtyard buildings), irregular trees of mixed height, cars, land cover
//! (ponds, lawns with footpaths, car parks, plazas), procedural materials and a sun. The world's
//! surface is a [`TriMesh`] (terrain grid + building boxes and roofs + canopy blobs + cars), which is
//! both what the camera renders and the ground truth every depth comes from.

pub mod appearance;
pub mod cover;
pub mod objects;
pub mod roads;
pub mod terrain;

mod materials;
mod scene;

use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use terramesh_mesh::TriMesh;
use terramesh_mesh::glam::{DVec2, DVec3};

pub use self::appearance::{Appearance, AppearanceFamily};
use self::cover::{Cover, LandCover};
use self::materials::TextureSeeds;
use self::objects::{Building, Car, MeshBuilder, RoofMaterial, RoofShape, Tree};
use self::roads::{RoadNetwork, RoadSurface};
use self::scene::PatternSeeds;
use self::terrain::Heightfield;
use crate::noise;
use crate::{SynthError, Result};

/// An axis-aligned rectangle in the ground plane (world x, y in metres).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Rect {
    /// Smallest corner.
    pub min: DVec2,
    /// Largest corner.
    pub max: DVec2,
}

impl Rect {
    /// The empty rectangle (the identity of [`Rect::union`]).
    pub const EMPTY: Rect = Rect { min: DVec2::splat(f64::INFINITY), max: DVec2::splat(f64::NEG_INFINITY) };

    /// A rectangle from two corners.
    pub fn new(a: DVec2, b: DVec2) -> Self {
        Self { min: a.min(b), max: a.max(b) }
    }

    /// The smallest rectangle holding all `points`.
    pub fn around(points: impl IntoIterator<Item = DVec2>) -> Self {
        points.into_iter().fold(Self::EMPTY, |r, p| Rect { min: r.min.min(p), max: r.max.max(p) })
    }

    /// Whether `p` is inside (borders included).
    pub fn contains(&self, p: DVec2) -> bool {
        p.x >= self.min.x && p.y >= self.min.y && p.x <= self.max.x && p.y <= self.max.y
    }

    /// Whether `other` lies entirely inside.
    pub fn contains_rect(&self, other: &Rect) -> bool {
        self.contains(other.min) && self.contains(other.max)
    }

    /// Whether the two rectangles share any point.
    pub fn intersects(&self, other: &Rect) -> bool {
        self.min.x <= other.max.x && other.min.x <= self.max.x && self.min.y <= other.max.y && other.min.y <= self.max.y
    }

    /// Smallest rectangle holding both.
    pub fn union(self, other: Rect) -> Rect {
        Rect { min: self.min.min(other.min), max: self.max.max(other.max) }
    }

    /// Grown by `margin` on every side (shrunk when negative).
    pub fn expand(&self, margin: f64) -> Rect {
        Rect { min: self.min - margin, max: self.max + margin }
    }

    /// Centre point.
    pub fn centre(&self) -> DVec2 {
        0.5 * (self.min + self.max)
    }

    /// Area in m² (0 when empty).
    pub fn area(&self) -> f64 {
        let s = (self.max - self.min).max(DVec2::ZERO);
        s.x * s.y
    }
}

/// The character of a scene.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SceneKind {
    /// Street grid, dense blocks of mostly flat-roofed buildings, street trees and parks.
    Urban,
    /// Houses with pitched roofs along residential streets, gardens and many trees.
    Suburban,
    /// Fields, hedgerows, woods, winding roads and tracks, a few farmsteads.
    Rural,
    /// A university campus (as in SensatUrban's Cambridge and Birmingham scans): large buildings,
    /// many round courtyards, with flat parapeted or pitched roofs, lawns crossed by footpaths,
    /// mature trees, car parks, plazas and often a pond.
    Campus,
}

impl SceneKind {
    /// All kinds, in the order sequences cycle through them.
    pub const ALL: [SceneKind; 4] = [SceneKind::Urban, SceneKind::Suburban, SceneKind::Rural, SceneKind::Campus];

    /// Lower-case name.
    pub fn name(&self) -> &'static str {
        match self {
            SceneKind::Urban => "urban",
            SceneKind::Suburban => "suburban",
            SceneKind::Rural => "rural",
            SceneKind::Campus => "campus",
        }
    }
}

/// Inputs of [`World::generate`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WorldParams {
    /// Scene character.
    pub kind: SceneKind,
    /// Seed; the same parameters always give the same world.
    pub seed: u64,
    /// Ground area the world covers (metres).
    pub extent: Rect,
    /// Terrain grid spacing (metres).
    pub terrain_spacing_m: f64,
    /// Tallest building above its ground (metres); keeps roofs well below a low-flying camera.
    pub max_building_m: f64,
    /// The family the sequence's capture conditions (sun, skylight, season, haze, camera response)
    /// are drawn from with the seed.
    pub family: AppearanceFamily,
}

/// Sun and sky.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lighting {
    /// Unit vector from the ground toward the sun.
    pub to_sun: DVec3,
    /// Direct sun irradiance (linear RGB).
    pub sun: [f64; 3],
    /// Diffuse sky irradiance on an upward-facing surface (linear RGB).
    pub sky: [f64; 3],
}

/// What a face of the world mesh is part of (the index is into [`World::buildings`],
/// [`World::trees`] or [`World::cars`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Surface {
    /// The ground.
    Terrain,
    /// The ground under still water (its surface: ponds are level terrain).
    Water,
    /// A wall (or gable end) of a building.
    Wall(u32),
    /// A roof face of a building.
    Roof(u32),
    /// A tree canopy.
    Canopy(u32),
    /// A tree trunk.
    Trunk(u32),
    /// A car's paintwork.
    Car(u32),
    /// A car's windows.
    CarWindow(u32),
}

/// A piece of the world as a mesh, with what each face is and smooth vertex normals.
#[derive(Clone, Debug)]
pub struct WorldMesh {
    /// World-frame triangles.
    pub mesh: TriMesh,
    /// One surface tag per face.
    pub surfaces: Vec<Surface>,
    /// Area-weighted unit vertex normals (buildings have unshared vertices, so theirs are flat).
    pub normals: Vec<DVec3>,
}

struct ObjectMesh {
    bounds: Rect,
    vertices: Vec<DVec3>,
    faces: Vec<[u32; 3]>,
    surfaces: Vec<Surface>,
}

/// A generated world.
pub struct World {
    /// Scene character.
    pub kind: SceneKind,
    /// The seed it was generated from.
    pub seed: u64,
    /// Ground area covered.
    pub extent: Rect,
    /// Terrain relief.
    pub terrain: Heightfield,
    /// Roads and paths.
    pub roads: RoadNetwork,
    /// Buildings (rooftop structures are buildings standing on a roof).
    pub buildings: Vec<Building>,
    /// Trees.
    pub trees: Vec<Tree>,
    /// Cars.
    pub cars: Vec<Car>,
    /// Ponds, lawns, car parks and plazas.
    pub cover: LandCover,
    /// Sun and sky (from `appearance`).
    pub light: Lighting,
    /// The capture conditions drawn for this world.
    pub appearance: Appearance,
    patterns: PatternSeeds,
    texture_seeds: TextureSeeds,
    objects: Vec<ObjectMesh>,
    top_z: f64,
    /// Top surface (terrain and objects) at [`OCCLUSION_CELL_M`], built on first use by
    /// [`World::sky_visibility`].
    occluders: std::sync::OnceLock<Option<crate::dsm::Dsm>>,
}

/// Cell size of the height grid that ambient occlusion looks up, metres.
pub const OCCLUSION_CELL_M: f64 = 0.5;

/// Most terrain vertices a world may have (about 380 MB of heights beyond this).
const MAX_TERRAIN_VERTICES: f64 = 5.0e7;

/// Largest terrain height above or below the scene centre, metres (a soft limit: heights are
/// compressed smoothly toward it).
pub const MAX_RELIEF_M: f64 = 19.0;

/// The terrain's shape: fractal relief, a hillside (a smooth step of the ground across the scene) and a
/// round hill, all drawn from the seed, with the scene centre (0, 0) at height 0.
#[derive(Clone, Copy, Debug)]
struct Relief {
    seed: u64,
    amp: f64,
    wavelength: f64,
    micro: f64,
    slope_dir: DVec2,
    slope_at: f64,
    slope_width: f64,
    slope_rise: f64,
    hill_centre: DVec2,
    hill_sigma: f64,
    hill_m: f64,
    offset: f64,
}

impl Relief {
    fn new(kind: SceneKind, seed: u64) -> Self {
        // (fractal amplitude, wavelength, micro-relief, hillside rise, hill height), metres.
        let (amp, wavelength, micro, slope_m, hill_m) = match kind {
            SceneKind::Urban => (3.0, 450.0, 0.12, 5.0, 2.0),
            SceneKind::Suburban => (6.0, 350.0, 0.2, 7.0, 5.0),
            SceneKind::Rural => (12.0, 280.0, 0.3, 9.0, 12.0),
            SceneKind::Campus => (2.5, 400.0, 0.1, 4.0, 3.0),
        };
        let h = |k: u64| noise::unit(noise::derive_seed(seed, 100 + k));
        let mut r = Relief {
            seed,
            amp,
            wavelength,
            micro,
            slope_dir: DVec2::from_angle(h(0) * std::f64::consts::TAU),
            slope_at: (h(1) - 0.5) * 160.0,
            slope_width: 50.0 + 110.0 * h(2),
            slope_rise: slope_m * h(3),
            hill_centre: DVec2::new(h(4) - 0.5, h(5) - 0.5) * 300.0,
            hill_sigma: 40.0 + 80.0 * h(6),
            hill_m: hill_m * h(7),
            offset: 0.0,
        };
        r.offset = r.raw(DVec2::ZERO);
        r
    }

    fn raw(&self, p: DVec2) -> f64 {
        let fractal = self.amp * noise::fbm_gradient2(self.seed, p / self.wavelength, 4, 2.0, 0.5)
            + self.micro * noise::fbm2(self.seed ^ 0xF00D, p / 6.0, 3, 2.0, 0.5);
        let slope = 0.5 * self.slope_rise * ((p.dot(self.slope_dir) - self.slope_at) / self.slope_width).tanh();
        let hill = self.hill_m * (-(p - self.hill_centre).length_squared() / (2.0 * self.hill_sigma * self.hill_sigma)).exp();
        fractal + slope + hill
    }

    /// Height before ponds are cut in.
    fn height(&self, p: DVec2) -> f64 {
        MAX_RELIEF_M * ((self.raw(p) - self.offset) / MAX_RELIEF_M).tanh()
    }
}

/// Width of a pond's bank, where the ground blends from the water level to the terrain, in units of
/// the pond's radius (see [`cover::Pond::shore_distance`]).
const BANK: f64 = 0.3;

/// Terrain height at `p` with the ponds of `ponds` cut in: level water, banks blending to the relief.
fn terrain_with_ponds(relief: &Relief, ponds: &[cover::Area], p: DVec2) -> f64 {
    let mut h = relief.height(p);
    for a in ponds {
        let Cover::Water { level_m } = a.cover else { continue };
        if !a.shape.contains(p, 0.5 * BANK * a.shape.half.max_element()) {
            continue;
        }
        let s = cover::Pond::of(a).shore_distance(p);
        if s < BANK {
            let t = (s / BANK).clamp(0.0, 1.0);
            h = level_m + (h - level_m) * t * t * (3.0 - 2.0 * t);
        }
    }
    h
}

/// What a world is made of, counted (recorded per sequence in the manifest).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SceneStats {
    /// Flat roofs (rooftop plant included).
    pub flat_roofs: usize,
    /// Flat roofs with a parapet.
    pub parapets: usize,
    /// Gabled and hipped roofs.
    pub pitched_roofs: usize,
    /// Courtyard buildings.
    pub courtyards: usize,
    /// Lowest and highest tree (top of the canopy above the ground at the trunk), metres.
    pub tree_height_m: [f64; 2],
    /// Cars.
    pub cars: usize,
    /// Ponds.
    pub ponds: usize,
    /// Lawns with footpaths.
    pub lawns: usize,
    /// Footpaths across lawns.
    pub footpaths: usize,
    /// Car parks.
    pub car_parks: usize,
    /// Car parks and roads of new asphalt.
    pub new_asphalt: usize,
    /// Plazas and paved courts.
    pub plazas: usize,
    /// Lowest and highest terrain point, metres.
    pub terrain_m: [f64; 2],
}

impl World {
    /// Generates the world of `params`.
    pub fn generate(params: &WorldParams) -> Result<World> {
        let WorldParams { kind, seed, extent, terrain_spacing_m, max_building_m, family } = *params;
        let size = extent.max - extent.min;
        if !(size.x > 0.0 && size.y > 0.0 && size.is_finite()) {
            return Err(SynthError::bad_parameter("world extent", format!("{extent:?}"), "must be a finite, non-empty rectangle"));
        }
        if !(terrain_spacing_m > 0.0 && terrain_spacing_m.is_finite())
            || (size.x / terrain_spacing_m + 2.0) * (size.y / terrain_spacing_m + 2.0) > MAX_TERRAIN_VERTICES
        {
            return Err(SynthError::bad_parameter(
                "terrain_spacing_m",
                terrain_spacing_m,
                "must be > 0 and give at most 5e7 terrain vertices over the world",
            ));
        }
        if !(max_building_m > 2.0 && max_building_m.is_finite()) {
            return Err(SynthError::bad_parameter("max_building_m", max_building_m, "must be a finite height above 2 m"));
        }
        let relief = Relief::new(kind, noise::derive_seed(seed, 1));
        let patterns = PatternSeeds { fields: noise::derive_seed(seed, 2), woods: noise::derive_seed(seed, 3) };
        let mut rng = ChaCha8Rng::seed_from_u64(noise::derive_seed(seed, 4));
        let plan = scene::plan(kind, extent, &|p| relief.height(p), &mut rng);
        let terrain = Heightfield::sample(extent.expand(2.0 * terrain_spacing_m), terrain_spacing_m, |p| {
            terrain_with_ponds(&relief, &plan.ponds, p)
        });
        let layout = scene::layout(kind, plan, extent, &terrain, max_building_m, patterns, &mut rng);

        let appearance = Appearance::draw(family, noise::derive_seed(seed, 5));
        let light = appearance.lighting();

        let mut objects = Vec::with_capacity(layout.buildings.len() + layout.trees.len() + layout.cars.len());
        let mut top_z = f64::NEG_INFINITY;
        let mut push = |m: MeshBuilder, bounds: Rect, top: f64, tag: &dyn Fn(u32) -> Surface| {
            let surfaces = m.tags.iter().map(|&t| tag(t)).collect();
            top_z = top_z.max(top);
            objects.push(ObjectMesh { bounds, vertices: m.vertices, faces: m.faces, surfaces });
        };
        for (i, b) in layout.buildings.iter().enumerate() {
            let mut m = MeshBuilder::default();
            b.append_mesh(&mut m, 0, 1);
            let i = i as u32;
            push(m, b.bounds(), b.top_z(), &|t| if t == 0 { Surface::Wall(i) } else { Surface::Roof(i) });
        }
        for (i, t) in layout.trees.iter().enumerate() {
            let mut m = MeshBuilder::default();
            t.append_mesh(&mut m, 0, 1);
            let i = i as u32;
            push(m, t.bounds(), t.top_z(), &|k| if k == 0 { Surface::Canopy(i) } else { Surface::Trunk(i) });
        }
        for (i, c) in layout.cars.iter().enumerate() {
            let mut m = MeshBuilder::default();
            c.append_mesh(&mut m, 0, 1);
            let i = i as u32;
            push(m, c.bounds(), c.top_z(), &|k| if k == 0 { Surface::Car(i) } else { Surface::CarWindow(i) });
        }
        let (_, terrain_max) = terrain.range_in(terrain.extent()).unwrap_or((0.0, 0.0));
        Ok(World {
            kind,
            seed,
            extent,
            roads: RoadNetwork::new(layout.roads, 12.0),
            buildings: layout.buildings,
            trees: layout.trees,
            cars: layout.cars,
            cover: LandCover::new(layout.areas),
            light,
            appearance,
            patterns,
            texture_seeds: TextureSeeds::new(seed),
            objects,
            top_z: top_z.max(terrain_max),
            terrain,
            occluders: std::sync::OnceLock::new(),
        })
    }

    /// What the world is made of, counted.
    pub fn stats(&self) -> SceneStats {
        let mut s = SceneStats::default();
        for b in &self.buildings {
            if b.roof == RoofShape::Flat {
                s.flat_roofs += 1;
                s.parapets += usize::from(b.parapet_height() > 0.0);
            } else {
                s.pitched_roofs += 1;
            }
            s.courtyards += usize::from(b.court_of(0).is_some());
        }
        let heights = self.trees.iter().map(|t| t.canopy_top_z() - t.ground_z);
        s.tree_height_m = heights.fold([f64::INFINITY, f64::NEG_INFINITY], |[lo, hi], h| [lo.min(h), hi.max(h)]);
        if self.trees.is_empty() {
            s.tree_height_m = [0.0, 0.0];
        }
        s.cars = self.cars.len();
        for a in &self.cover.areas {
            match &a.cover {
                Cover::Water { .. } => s.ponds += 1,
                Cover::Lawn { paths, .. } => {
                    s.lawns += 1;
                    s.footpaths += paths.len();
                }
                Cover::CarPark { fresh } => {
                    s.car_parks += 1;
                    s.new_asphalt += usize::from(*fresh);
                }
                Cover::Plaza => s.plazas += 1,
            }
        }
        s.new_asphalt += self.roads.roads.iter().filter(|r| r.surface == RoadSurface::NewAsphalt).count();
        let (lo, hi) = self.terrain.range_in(self.terrain.extent()).unwrap_or((0.0, 0.0));
        s.terrain_m = [lo, hi];
        s
    }

    /// Lowest terrain height and highest point of anything in the world (metres).
    pub fn z_range(&self) -> (f64, f64) {
        let (lo, _) = self.terrain.range_in(self.terrain.extent()).unwrap_or((0.0, 0.0));
        (lo, self.top_z)
    }

    /// The triangles of every terrain cell and object that overlaps `rect`.
    pub fn mesh_in(&self, rect: Rect) -> WorldMesh {
        let (mut vertices, mut faces) = (Vec::new(), Vec::new());
        self.terrain.append_mesh(rect, &mut vertices, &mut faces);
        let mut surfaces: Vec<Surface> = faces
            .iter()
            .map(|f| {
                let c = (vertices[f[0] as usize] + vertices[f[1] as usize] + vertices[f[2] as usize]) / 3.0;
                match self.cover.at(c.truncate()).map(|a| &a.cover) {
                    Some(Cover::Water { .. }) => Surface::Water,
                    _ => Surface::Terrain,
                }
            })
            .collect();
        for o in self.objects.iter().filter(|o| o.bounds.intersects(&rect)) {
            let base = vertices.len() as u32;
            vertices.extend_from_slice(&o.vertices);
            faces.extend(o.faces.iter().map(|f| f.map(|i| i + base)));
            surfaces.extend_from_slice(&o.surfaces);
        }
        let mesh = TriMesh { vertices, faces, colors: None, uvs: None };
        let normals = mesh.vertex_normals();
        WorldMesh { mesh, surfaces, normals }
    }

    /// The whole world as one mesh.
    pub fn mesh(&self) -> WorldMesh {
        self.mesh_in(self.terrain.extent())
    }

    /// Albedo (linear RGB in [0, 1]) of `surface` at world point `p` with unit normal `n`, with the
    /// season of [`World::appearance`] applied to the ground's and the crowns' vegetation.
    pub fn albedo(&self, surface: Surface, p: DVec3, n: DVec3) -> [f64; 3] {
        let (base, grain) = match surface {
            Surface::Terrain | Surface::Water => {
                let (albedo, grain) = materials::ground(self, p);
                (self.appearance.vegetation(albedo), grain)
            }
            Surface::Roof(i) => (materials::roof(&self.buildings[i as usize], p, n), 1.0),
            Surface::Wall(i) => (materials::wall(&self.buildings[i as usize], p, n), 1.0),
            Surface::Canopy(i) => (self.appearance.vegetation(materials::canopy(&self.trees[i as usize], p)), 1.0),
            Surface::Trunk(i) => (materials::trunk(&self.trees[i as usize], p), 1.0),
            Surface::Car(i) => (materials::car_paint(&self.cars[i as usize], p, n), 1.0),
            Surface::CarWindow(i) => (materials::car_window(&self.cars[i as usize], p), 1.0),
        };
        if grain <= 0.0 || self.is_glass(surface) {
            return base;
        }
        // Grain at and below the pixel scale of every camera: grit, lichen, wear and dirt, which real
        // photographs have on every surface (1.6x the texture of the materials alone, DESIGN.md).
        let q = p.truncate() + DVec2::splat(p.z * 0.37);
        let k = 1.0
            + grain * (0.2 * noise::value2(self.seed ^ 0x6A1A, q / 0.08) + 0.12 * noise::value2(self.seed ^ 0x6A1B, q / 0.21));
        base.map(|v| (v * k).clamp(0.0, 1.0))
    }

    /// Whether `surface` is glazing that mirrors the sky (glass roofs, car windows): structure from
    /// motion finds few and bad points on it.
    pub fn is_glass(&self, surface: Surface) -> bool {
        match surface {
            Surface::Roof(i) => self.buildings[i as usize].roof_material == RoofMaterial::Glass,
            Surface::CarWindow(_) => true,
            _ => false,
        }
    }

    /// Reflected light (linear RGB) of a Lambertian surface: sky light weighted by how much of the sky
    /// the normal sees and by `sky_visibility` (ambient occlusion, see [`World::sky_visibility`]),
    /// plus sunlight times `sunlit` (1 = fully lit, 0 = in shadow).
    pub fn shade(&self, albedo: [f64; 3], n: DVec3, sunlit: f64, sky_visibility: f64) -> [f64; 3] {
        let sky = (0.55 + 0.45 * n.z.clamp(-1.0, 1.0)) * sky_visibility.clamp(0.0, 1.0);
        let sun = n.dot(self.light.to_sun).max(0.0) * sunlit.clamp(0.0, 1.0);
        let l = &self.light;
        [
            albedo[0] * (l.sky[0] * sky + l.sun[0] * sun),
            albedo[1] * (l.sky[1] * sky + l.sun[1] * sun),
            albedo[2] * (l.sky[2] * sky + l.sun[2] * sun),
        ]
    }

    /// The share of the sky that the point `p` sees past nearby walls, crowns and cars (1 = open
    /// ground, less at the foot of a wall or under a crown), scaled by the appearance's occlusion
    /// strength: horizon angles of the top surface in 8 directions out to 6 m, from a height grid
    /// of the whole world built on first use.
    pub fn sky_visibility(&self, p: DVec3) -> f64 {
        let strength = self.appearance.ambient_occlusion;
        let Some(grid) = self.occluders.get_or_init(|| {
            let area = self.terrain.extent();
            crate::dsm::Dsm::from_mesh(&self.mesh().mesh, area, OCCLUSION_CELL_M).ok()
        }) else {
            return 1.0;
        };
        const D: f64 = std::f64::consts::FRAC_1_SQRT_2;
        const DIRS: [(f64, f64); 8] = [(1.0, 0.0), (D, D), (0.0, 1.0), (-D, D), (-1.0, 0.0), (-D, -D), (0.0, -1.0), (D, -D)];
        let mut occlusion = 0.0;
        for (dx, dy) in DIRS {
            let mut best = 0.0f64;
            for d in [0.75, 1.5, 3.0, 6.0] {
                let q = p.truncate() + DVec2::new(dx, dy) * d;
                if let Some(h) = grid.height_at(q) {
                    let rise = h - p.z - 0.15;
                    if rise > 0.0 {
                        best = best.max(rise / (rise * rise + d * d).sqrt());
                    }
                }
            }
            occlusion += best;
        }
        1.0 - strength * occlusion / DIRS.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(kind: SceneKind) -> WorldParams {
        WorldParams {
            kind,
            seed: 42,
            extent: Rect::new(DVec2::new(-120.0, -100.0), DVec2::new(120.0, 100.0)),
            terrain_spacing_m: 1.0,
            max_building_m: 40.0,
            family: AppearanceFamily::Summer,
        }
    }

    #[test]
    fn every_kind_has_its_objects_and_is_deterministic() {
        for kind in SceneKind::ALL {
            let w = World::generate(&params(kind)).unwrap();
            let again = World::generate(&params(kind)).unwrap();
            assert_eq!(w.buildings, again.buildings);
            assert_eq!(w.trees, again.trees);
            assert_eq!(w.terrain, again.terrain);
            assert!(!w.trees.is_empty(), "{kind:?} has no trees");
            if kind != SceneKind::Rural {
                assert!(w.buildings.len() >= 5, "{kind:?} has {} buildings", w.buildings.len());
            }
            let m = w.mesh();
            m.mesh.validate().unwrap();
            assert_eq!(m.surfaces.len(), m.mesh.faces.len());
            let (lo, hi) = w.z_range();
            let bb = m.mesh.bounding_box().unwrap();
            assert!(bb.min.z >= lo - 1.0 && bb.max.z <= hi + 1e-9);
            for b in &w.buildings {
                assert!(b.top_z() - b.base_z <= 40.0 + 40.0, "{}", b.top_z() - b.base_z);
            }
        }
        let other = World::generate(&WorldParams { seed: 43, ..params(SceneKind::Urban) }).unwrap();
        assert_ne!(other.buildings, World::generate(&params(SceneKind::Urban)).unwrap().buildings);
    }

    #[test]
    fn bad_parameters_are_typed_errors() {
        let p = WorldParams { terrain_spacing_m: 0.0, ..params(SceneKind::Rural) };
        assert!(matches!(World::generate(&p), Err(SynthError::BadParameter { name: "terrain_spacing_m", .. })));
        let p = WorldParams { extent: Rect::new(DVec2::ZERO, DVec2::new(0.0, 5.0)), ..params(SceneKind::Rural) };
        assert!(matches!(World::generate(&p), Err(SynthError::BadParameter { .. })));
    }

    #[test]
    fn albedo_is_bounded_and_varies_at_pixel_scale() {
        let w = World::generate(&params(SceneKind::Suburban)).unwrap();
        let m = w.mesh();
        let mut values = Vec::new();
        for (f, s) in m.surfaces.iter().enumerate().step_by(97) {
            let [a, b, c] = m.mesh.face_vertices(f);
            let n = (b - a).cross(c - a).normalize();
            let p = (a + b + c) / 3.0;
            let al = w.albedo(*s, p, n);
            assert!(al.iter().all(|v| (0.0..=1.0).contains(v)), "{al:?}");
            values.push(al[1]);
        }
        // Neighbouring ground points 0.2 m apart differ (texture detail at sub-metre scale).
        let mut diffs = 0;
        for i in 0..200 {
            let p = DVec3::new(-50.0 + i as f64 * 0.5, 20.0, 0.0);
            let a = w.albedo(Surface::Terrain, p, DVec3::Z);
            let b = w.albedo(Surface::Terrain, p + DVec3::new(0.2, 0.0, 0.0), DVec3::Z);
            if (a[1] - b[1]).abs() > 0.003 {
                diffs += 1;
            }
        }
        assert!(diffs > 100, "only {diffs} of 200 neighbouring samples differ");
    }
}
