//! Buildings (oriented boxes with flat, gabled or hipped roofs) and trees (irregular canopy blobs on
//! trunks), and the triangles that represent them.

use terramesh_mesh::glam::{DVec2, DVec3};

use super::Rect;
use crate::noise;

/// An oriented rectangle in the ground plane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Footprint {
    /// Centre (world x, y).
    pub centre: DVec2,
    /// Unit direction of the first half-extent (a building's ridge runs along the longer one).
    pub axis: DVec2,
    /// Half-extents along `axis` and along its left perpendicular.
    pub half: DVec2,
}

impl Footprint {
    /// Corners counter-clockwise seen from above.
    pub fn corners(&self) -> [DVec2; 4] {
        let (u, v) = (self.axis * self.half.x, self.axis.perp() * self.half.y);
        [self.centre - u - v, self.centre + u - v, self.centre + u + v, self.centre - u + v]
    }

    /// Axis-aligned bounds.
    pub fn bounds(&self) -> Rect {
        let c = self.corners();
        Rect { min: c[0].min(c[1]).min(c[2]).min(c[3]), max: c[0].max(c[1]).max(c[2]).max(c[3]) }
    }

    /// Whether `p` lies inside the rectangle grown by `margin`.
    pub fn contains(&self, p: DVec2, margin: f64) -> bool {
        let d = p - self.centre;
        d.dot(self.axis).abs() <= self.half.x + margin && d.dot(self.axis.perp()).abs() <= self.half.y + margin
    }

    /// Whether two rectangles, each grown by `margin`, overlap (separating-axis test).
    pub fn overlaps(&self, other: &Footprint, margin: f64) -> bool {
        let axes = [self.axis, self.axis.perp(), other.axis, other.axis.perp()];
        let project = |f: &Footprint, a: DVec2| {
            let c = f.centre.dot(a);
            let r = f.half.x * f.axis.dot(a).abs() + f.half.y * f.axis.perp().dot(a).abs() + margin;
            (c - r, c + r)
        };
        axes.iter().all(|&a| {
            let (a0, a1) = project(self, a);
            let (b0, b1) = project(other, a);
            a0 <= b1 && b0 <= a1
        })
    }

    /// The same rectangle with the longer half-extent first (the ridge direction of a pitched roof).
    pub fn long_axis_first(&self) -> Footprint {
        if self.half.x >= self.half.y {
            *self
        } else {
            Footprint { centre: self.centre, axis: self.axis.perp(), half: DVec2::new(self.half.y, self.half.x) }
        }
    }
}

/// Roof shape of a building part.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum RoofShape {
    /// Flat roof at eave height.
    Flat,
    /// Two slopes meeting at a ridge along the long axis, vertical gable ends.
    Gabled,
    /// Four slopes: a shortened ridge (or a point, on a square plan).
    Hipped,
}

/// What a roof is covered with (drives its texture).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RoofMaterial {
    /// Concrete slabs with joints and stains.
    Concrete,
    /// Loose gravel ballast.
    Gravel,
    /// Clay or concrete tiles in courses.
    Tiles,
    /// Standing-seam metal sheets.
    Metal,
    /// Asphalt shingles.
    Shingles,
    /// A glazed roof (atria, shopping arcades): mullions over glass that mirrors the sky, nearly
    /// textureless between them, so structure from motion finds few and bad points on it.
    Glass,
    /// A green roof: mottled sedum and moss in patches.
    Green,
    /// A flat roof carrying rows of dark solar panels with light frames.
    Solar,
}

/// Width of a parapet wall (the raised rim round a flat roof), metres.
pub const PARAPET_WIDTH_M: f64 = 0.3;

/// A building: one or more rectangular parts sharing base, eave height and roof.
#[derive(Clone, Debug, PartialEq)]
pub struct Building {
    /// Plan rectangles (an L-shaped building has two).
    pub parts: Vec<Footprint>,
    /// Bottom of the walls (below the lowest terrain point under the footprint).
    pub base_z: f64,
    /// Top of the walls (the roof deck of a flat roof).
    pub eave_z: f64,
    /// Roof shape.
    pub roof: RoofShape,
    /// Roof rise per metre of horizontal run (tan of the pitch) for pitched roofs.
    pub pitch: f64,
    /// Height of the parapet round a flat roof above its deck, metres (0: none; ignored on pitched
    /// roofs). The parapet is [`PARAPET_WIDTH_M`] wide and runs round every edge, the court's too.
    pub parapet_m: f64,
    /// Courtyard building: the first part is a ring of wings this deep (metres) round an open court
    /// (`None`: solid). A pitched courtyard roof is hipped all round: it rises from both eaves to a
    /// ridge along the middle of the wings.
    pub court_wing_m: Option<f64>,
    /// Roof covering.
    pub roof_material: RoofMaterial,
    /// Roof base colour (linear RGB).
    pub roof_color: [f64; 3],
    /// Wall base colour (linear RGB).
    pub wall_color: [f64; 3],
    /// Storey height for the window pattern, metres.
    pub storey_m: f64,
    /// Seed of the building's texture details.
    pub seed: u64,
}

/// Corners of `f` shrunk by `inset` on every side (grown when negative).
fn inset_corners(f: &Footprint, inset: f64) -> [DVec2; 4] {
    Footprint { half: f.half - inset, ..*f }.corners()
}

fn at(p: DVec2, z: f64) -> DVec3 {
    DVec3::new(p.x, p.y, z)
}

/// Vertical walls from `z0` to `z1` along the outline `corners` (counter-clockwise). `solid_inside`:
/// the solid lies toward the outline's centre (an outer wall), else away from it (a court wall, the
/// roof side of a parapet), which decides where the faces point.
fn walls(out: &mut MeshBuilder, corners: [DVec2; 4], centre: DVec2, z0: f64, z1: f64, solid_inside: bool, tag: u32) {
    for k in 0..4 {
        let (p, q) = (corners[k], corners[(k + 1) % 4]);
        let mid = 0.5 * (p + q);
        let toward_centre = (centre - mid).normalize_or_zero();
        let solid = if solid_inside { mid + toward_centre * 0.05 } else { mid - toward_centre * 0.05 };
        out.quad([at(p, z0), at(q, z0), at(q, z1), at(p, z1)], at(solid, 0.5 * (z0 + z1)), tag);
    }
}

/// Upward-facing band between the outlines `outer` at `z_outer` and `inner` at `z_inner` (matching
/// corners, parallel edges, so every piece is a planar trapezoid).
fn band(out: &mut MeshBuilder, outer: [DVec2; 4], inner: [DVec2; 4], z_outer: f64, z_inner: f64, tag: u32) {
    for k in 0..4 {
        let l = (k + 1) % 4;
        let quad = [at(outer[k], z_outer), at(outer[l], z_outer), at(inner[l], z_inner), at(inner[k], z_inner)];
        let below = (quad[0] + quad[1] + quad[2] + quad[3]) / 4.0 - DVec3::Z;
        out.quad(quad, below, tag);
    }
}

/// Upward-facing flat quad over `corners` at `z`.
fn deck(out: &mut MeshBuilder, corners: [DVec2; 4], z: f64, tag: u32) {
    let c = (corners[0] + corners[1] + corners[2] + corners[3]) / 4.0;
    out.quad(corners.map(|p| at(p, z)), at(c, z - 1.0), tag);
}

impl Building {
    /// The court wing depth that applies to part `k` (only the first part of a building can have a
    /// court, and only when a court at least 2 m wide remains).
    pub fn court_of(&self, k: usize) -> Option<f64> {
        let f = self.parts.get(k)?;
        self.court_wing_m.filter(|&w| k == 0 && w > 0.0 && f.half.x.min(f.half.y) - w >= 1.0)
    }

    /// Height of the parapet above the roof deck (0 without one).
    pub fn parapet_height(&self) -> f64 {
        if self.roof == RoofShape::Flat { self.parapet_m.max(0.0) } else { 0.0 }
    }

    /// Highest point of the building.
    pub fn top_z(&self) -> f64 {
        let rise = match self.roof {
            RoofShape::Flat => self.parapet_height(),
            _ => (0..self.parts.len())
                .map(|k| {
                    let p = &self.parts[k];
                    self.court_of(k).map_or(p.half.x.min(p.half.y), |w| 0.5 * w)
                })
                .fold(0.0, f64::max)
                * self.pitch,
        };
        self.eave_z + rise
    }

    /// Plan bounds.
    pub fn bounds(&self) -> Rect {
        self.parts.iter().map(Footprint::bounds).reduce(Rect::union).unwrap_or(Rect::EMPTY)
    }

    /// Appends the building's triangles: walls (and the roof side of parapets) tagged `wall`, roof
    /// faces and parapet tops tagged `roof`. Every planar polygon gets its own vertices, so smoothed
    /// vertex normals equal the face normals (sharp edges).
    pub fn append_mesh(&self, out: &mut MeshBuilder, wall: u32, roof: u32) {
        let parapet = self.parapet_height();
        for (k, part) in self.parts.iter().enumerate() {
            let f = part.long_axis_first();
            let c = f.corners();
            let (b, e) = (self.base_z, self.eave_z);
            let court = self.court_of(k);
            let top = e + parapet;
            walls(out, c, f.centre, b, top, true, wall);
            if let Some(w) = court {
                walls(out, inset_corners(&f, w), f.centre, b, top, false, wall);
            }
            match (self.roof, court) {
                (RoofShape::Flat, court) => {
                    let t = if parapet > 0.0 { PARAPET_WIDTH_M } else { 0.0 };
                    let deck_outer = inset_corners(&f, t);
                    if t > 0.0 {
                        band(out, c, deck_outer, top, top, roof);
                        walls(out, deck_outer, f.centre, e, top, false, wall);
                    }
                    match court {
                        Some(w) => {
                            let deck_inner = inset_corners(&f, w - t);
                            if t > 0.0 {
                                band(out, deck_inner, inset_corners(&f, w), top, top, roof);
                                walls(out, deck_inner, f.centre, e, top, true, wall);
                            }
                            band(out, deck_outer, deck_inner, e, e, roof);
                        }
                        None => deck(out, deck_outer, e, roof),
                    }
                }
                (_, Some(w)) => {
                    let ridge = inset_corners(&f, 0.5 * w);
                    let ridge_z = e + 0.5 * w * self.pitch;
                    band(out, c, ridge, e, ridge_z, roof);
                    band(out, inset_corners(&f, w), ridge, e, ridge_z, roof);
                }
                (RoofShape::Gabled | RoofShape::Hipped, None) => {
                    let [c0, c1, c2, c3] = c;
                    let (u, half) = (f.axis, f.half);
                    let ridge_z = e + half.y * self.pitch;
                    let inset = if self.roof == RoofShape::Hipped { half.y.min(half.x) } else { 0.0 };
                    let r0 = at(f.centre - u * (half.x - inset), ridge_z);
                    let r1 = at(f.centre + u * (half.x - inset), ridge_z);
                    let interior = at(f.centre, e - 0.01);
                    out.quad([at(c0, e), at(c1, e), r1, r0], interior, roof);
                    out.quad([at(c2, e), at(c3, e), r0, r1], interior, roof);
                    // Gable ends are walls; hip ends are roof.
                    let end = if self.roof == RoofShape::Gabled { wall } else { roof };
                    out.triangle([at(c3, e), at(c0, e), r0], interior, end);
                    out.triangle([at(c1, e), at(c2, e), r1], interior, end);
                }
            }
        }
    }
}

/// An extra lobe of a tree crown: a smaller blob beside (and above or below) the main one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lobe {
    /// Offset of its centre from the crown centre, metres.
    pub offset: DVec3,
    /// Its size relative to the main crown.
    pub scale: f64,
}

/// A tree: an irregular crown (a noise-displaced ellipsoid and a few smaller lobes) on a trunk.
#[derive(Clone, Debug, PartialEq)]
pub struct Tree {
    /// Trunk position (world x, y).
    pub position: DVec2,
    /// Terrain height at the trunk.
    pub ground_z: f64,
    /// Height of the main crown's centre.
    pub crown_z: f64,
    /// Horizontal radius of the main crown, metres.
    pub radius: f64,
    /// Vertical half-height of the main crown, metres.
    pub half_height: f64,
    /// Extra crown lobes (none for a conifer or a young tree).
    pub lobes: Vec<Lobe>,
    /// Canopy base colour (linear RGB).
    pub color: [f64; 3],
    /// Seed of its shape and leaf texture.
    pub seed: u64,
}

/// Radial irregularity of a canopy: the largest factor [`Tree::append_mesh`] can scale a radius by.
pub const CANOPY_BULGE: f64 = 1.35;

impl Tree {
    /// The crown blobs: (centre, horizontal radius, half-height, shape seed); the main crown first.
    fn blobs(&self) -> impl Iterator<Item = (DVec3, f64, f64, u64)> + '_ {
        let centre = DVec3::new(self.position.x, self.position.y, self.crown_z);
        std::iter::once((centre, self.radius, self.half_height, self.seed)).chain(self.lobes.iter().enumerate().map(
            move |(k, l)| (centre + l.offset, self.radius * l.scale, self.half_height * l.scale, noise::mix64(self.seed ^ (k as u64 + 1))),
        ))
    }

    /// Plan bounds of the canopy.
    pub fn bounds(&self) -> Rect {
        self.blobs()
            .map(|(c, r, _, _)| {
                let r = r * CANOPY_BULGE;
                Rect { min: c.truncate() - r, max: c.truncate() + r }
            })
            .fold(Rect { min: self.position, max: self.position }, Rect::union)
    }

    /// An upper bound of the canopy's highest point.
    pub fn top_z(&self) -> f64 {
        self.blobs().map(|(c, _, hh, _)| c.z + hh * CANOPY_BULGE).fold(f64::NEG_INFINITY, f64::max)
    }

    /// The exact highest point of the canopy mesh.
    pub fn canopy_top_z(&self) -> f64 {
        let mut m = MeshBuilder::default();
        self.append_mesh(&mut m, 0, 1);
        m.vertices.iter().map(|v| v.z).fold(f64::NEG_INFINITY, f64::max)
    }

    /// Appends the canopy (noise-displaced spheres with shared vertices, so they shade smoothly)
    /// tagged `canopy` and a five-sided trunk tagged `trunk`.
    pub fn append_mesh(&self, out: &mut MeshBuilder, canopy: u32, trunk: u32) {
        const RINGS: usize = 6;
        const SEGMENTS: usize = 11;
        for (centre, radius, half_height, seed) in self.blobs() {
            let shape = |dir: DVec3| {
                let n = 0.22 * noise::value3(seed, dir * 1.6 + 3.0) + 0.1 * noise::value3(seed ^ 1, dir * 3.7);
                let r = (1.0 + n).clamp(0.6, CANOPY_BULGE);
                // The underside is flatter than the top.
                let zs = if dir.z < 0.0 { 0.75 } else { 1.0 };
                centre + DVec3::new(dir.x * radius, dir.y * radius, dir.z * half_height * zs) * r
            };
            let base = out.vertices.len() as u32;
            out.push_vertex(shape(DVec3::Z));
            for ring in 1..=RINGS {
                let theta = std::f64::consts::PI * ring as f64 / (RINGS + 1) as f64;
                let phase = noise::unit(noise::hash3(seed, ring as i64, 0, 7)) * 0.5;
                for s in 0..SEGMENTS {
                    let phi = std::f64::consts::TAU * (s as f64 + phase) / SEGMENTS as f64;
                    out.push_vertex(shape(DVec3::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos())));
                }
            }
            out.push_vertex(shape(-DVec3::Z));
            let ring_v = |ring: usize, s: usize| base + 1 + ((ring - 1) * SEGMENTS + s % SEGMENTS) as u32;
            let bottom = base + 1 + (RINGS * SEGMENTS) as u32;
            for s in 0..SEGMENTS {
                out.face_oriented([base, ring_v(1, s), ring_v(1, s + 1)], centre, canopy);
                out.face_oriented([bottom, ring_v(RINGS, s + 1), ring_v(RINGS, s)], centre, canopy);
                for ring in 1..RINGS {
                    let (a, b) = (ring_v(ring, s), ring_v(ring, s + 1));
                    let (c, d) = (ring_v(ring + 1, s), ring_v(ring + 1, s + 1));
                    out.face_oriented([a, c, d], centre, canopy);
                    out.face_oriented([a, d, b], centre, canopy);
                }
            }
        }
        let r = (0.07 * self.radius).clamp(0.12, 0.45);
        let (z0, z1) = (self.ground_z - 0.3, self.crown_z - 0.5 * self.half_height);
        if z1 > z0 {
            let axis = DVec3::new(self.position.x, self.position.y, 0.5 * (z0 + z1));
            let ring: Vec<DVec2> = (0..5)
                .map(|k| self.position + DVec2::from_angle(std::f64::consts::TAU * k as f64 / 5.0) * r)
                .collect();
            for k in 0..5 {
                let (p, q) = (ring[k], ring[(k + 1) % 5]);
                out.quad(
                    [DVec3::new(p.x, p.y, z0), DVec3::new(q.x, q.y, z0), DVec3::new(q.x, q.y, z1), DVec3::new(p.x, p.y, z1)],
                    axis,
                    trunk,
                );
            }
        }
    }
}

/// A parked or driving car (or van): a body box with a cabin on top whose front and back slope
/// like windscreens.
#[derive(Clone, Debug, PartialEq)]
pub struct Car {
    /// Plan rectangle (`axis` points forward; half-extents: half length, half width).
    pub footprint: Footprint,
    /// Bottom of the body (below the lowest ground under it).
    pub base_z: f64,
    /// Highest ground under it: heights are measured from here.
    pub ground_z: f64,
    /// Top of the body (bonnet and boot), metres above `ground_z`.
    pub body_m: f64,
    /// Top of the cabin (the roof), metres above `ground_z`.
    pub height_m: f64,
    /// Paint colour (linear RGB).
    pub color: [f64; 3],
    /// Seed of its texture details.
    pub seed: u64,
}

impl Car {
    /// Plan bounds.
    pub fn bounds(&self) -> Rect {
        self.footprint.bounds()
    }

    /// Highest point.
    pub fn top_z(&self) -> f64 {
        self.ground_z + self.height_m
    }

    /// The cabin's outline at its base and at the roof (the windscreens slope between them).
    pub fn cabin(&self) -> (Footprint, Footprint) {
        let f = &self.footprint;
        let base = Footprint { centre: f.centre - f.axis * 0.06 * f.half.x, axis: f.axis, half: DVec2::new(0.62, 0.92) * f.half };
        let roof = Footprint { centre: f.centre - f.axis * 0.1 * f.half.x, axis: f.axis, half: DVec2::new(0.38, 0.8) * f.half };
        (base, roof)
    }

    /// Appends the body (tagged `body`) and the cabin (sides and windscreens tagged `glass`, roof
    /// tagged `body`).
    pub fn append_mesh(&self, out: &mut MeshBuilder, body: u32, glass: u32) {
        let f = &self.footprint;
        let z_body = self.ground_z + self.body_m;
        walls(out, f.corners(), f.centre, self.base_z, z_body, true, body);
        deck(out, f.corners(), z_body, body);
        let (base, roof) = self.cabin();
        let z_roof = self.top_z();
        let (lo, hi) = (base.corners(), roof.corners());
        let inside = at(f.centre, 0.5 * (z_body + z_roof));
        for k in 0..4 {
            let l = (k + 1) % 4;
            out.quad([at(lo[k], z_body), at(lo[l], z_body), at(hi[l], z_roof), at(hi[k], z_roof)], inside, glass);
        }
        deck(out, hi, z_roof, body);
    }
}

/// Accumulates triangles with one tag per face, orienting each face away from a given interior point.
#[derive(Clone, Debug, Default)]
pub struct MeshBuilder {
    /// Vertex positions.
    pub vertices: Vec<DVec3>,
    /// Triangles.
    pub faces: Vec<[u32; 3]>,
    /// One tag per face.
    pub tags: Vec<u32>,
}

impl MeshBuilder {
    /// Adds a vertex and returns its index.
    pub fn push_vertex(&mut self, p: DVec3) -> u32 {
        self.vertices.push(p);
        self.vertices.len() as u32 - 1
    }

    /// Adds a face over existing vertices, flipped if needed so that its normal points away from
    /// `interior`; degenerate faces are dropped.
    pub fn face_oriented(&mut self, f: [u32; 3], interior: DVec3, tag: u32) {
        let [a, b, c] = f.map(|i| self.vertices[i as usize]);
        let n = (b - a).cross(c - a);
        if n.length_squared() < 1e-18 {
            return;
        }
        let outward = n.dot((a + b + c) / 3.0 - interior) >= 0.0;
        self.faces.push(if outward { f } else { [f[0], f[2], f[1]] });
        self.tags.push(tag);
    }

    /// Adds a triangle with its own three vertices.
    pub fn triangle(&mut self, p: [DVec3; 3], interior: DVec3, tag: u32) {
        let i = p.map(|q| self.push_vertex(q));
        self.face_oriented(i, interior, tag);
    }

    /// Adds a planar quad (corners in order around it) with its own four vertices, as two triangles.
    pub fn quad(&mut self, p: [DVec3; 4], interior: DVec3, tag: u32) {
        let i = p.map(|q| self.push_vertex(q));
        self.face_oriented([i[0], i[1], i[2]], interior, tag);
        self.face_oriented([i[0], i[2], i[3]], interior, tag);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn house(roof: RoofShape) -> Building {
        Building {
            parts: vec![Footprint { centre: DVec2::new(10.0, 5.0), axis: DVec2::new(0.6, 0.8), half: DVec2::new(6.0, 4.0) }],
            base_z: -1.0,
            eave_z: 6.0,
            roof,
            pitch: 0.5,
            parapet_m: 0.0,
            court_wing_m: None,
            roof_material: RoofMaterial::Tiles,
            roof_color: [0.3, 0.1, 0.05],
            wall_color: [0.5, 0.5, 0.5],
            storey_m: 3.0,
            seed: 1,
        }
    }

    /// A closed, outward-oriented surface encloses volume V = (1/6) sum (a x b) . c over its faces.
    fn volume(m: &MeshBuilder) -> f64 {
        m.faces.iter().map(|f| {
            let [a, b, c] = f.map(|i| m.vertices[i as usize]);
            a.cross(b).dot(c) / 6.0
        }).sum()
    }

    #[test]
    fn building_volumes_match_the_solids() {
        // Box 12 x 8 x 7. The floor is open, which the formula tolerates when the floor lies in z = 0
        // (its faces would contribute zero), so the base is put there.
        let mut flat = house(RoofShape::Flat);
        flat.base_z = 0.0;
        flat.eave_z = 7.0;
        let mut m = MeshBuilder::default();
        flat.append_mesh(&mut m, 0, 1);
        assert!((volume(&m) - 12.0 * 8.0 * 7.0).abs() < 1e-9, "{}", volume(&m));
        assert_eq!(m.faces.len(), 10);
        // Gabled: box plus a triangular prism of cross-section 0.5 * 8 * (4 * 0.5) and length 12.
        let mut g = flat.clone();
        g.roof = RoofShape::Gabled;
        let mut m = MeshBuilder::default();
        g.append_mesh(&mut m, 0, 1);
        assert!((volume(&m) - (672.0 + 0.5 * 8.0 * 2.0 * 12.0)).abs() < 1e-9, "{}", volume(&m));
        assert!((g.top_z() - 9.0).abs() < 1e-12);
        // Hipped (ridge 12 - 8 = 4 long): prism of length 4 plus a square pyramid 8 x 8 x 2.
        let mut h = flat.clone();
        h.roof = RoofShape::Hipped;
        let mut m = MeshBuilder::default();
        h.append_mesh(&mut m, 0, 1);
        let expect = 672.0 + 0.5 * 8.0 * 2.0 * 4.0 + 8.0 * 8.0 * 2.0 / 3.0;
        assert!((volume(&m) - expect).abs() < 1e-9, "{} vs {expect}", volume(&m));
    }

    #[test]
    fn parapets_courts_and_hipped_rings_match_the_solids() {
        // Flat roof at 7 m with a 1 m parapet 0.3 m wide: the 12 x 8 x 8 box less the recess over
        // the deck (11.4 x 7.4 x 1).
        let mut flat = house(RoofShape::Flat);
        (flat.base_z, flat.eave_z, flat.parapet_m) = (0.0, 7.0, 1.0);
        let mut m = MeshBuilder::default();
        flat.append_mesh(&mut m, 0, 1);
        assert!((volume(&m) - (768.0 - 11.4 * 7.4)).abs() < 1e-9, "{}", volume(&m));
        assert_eq!(flat.top_z(), 8.0);
        // The same with a court of 7 x 3 (wings 2.5 m deep): walls round both outlines, parapets on
        // both edges of the deck ring.
        let mut court = flat.clone();
        court.court_wing_m = Some(2.5);
        let mut m = MeshBuilder::default();
        court.append_mesh(&mut m, 0, 1);
        let recess = 11.4 * 7.4 - 7.6 * 3.6;
        assert!((volume(&m) - ((96.0 - 21.0) * 8.0 - recess)).abs() < 1e-9, "{}", volume(&m));
        // A hipped ring over the court: a mitred prism of triangular section (base 2.5, rise 0.625)
        // along the ridge outline (9.5 x 5.5), on the 7 m walls.
        let mut ring = court.clone();
        (ring.roof, ring.parapet_m) = (RoofShape::Hipped, 0.0);
        let mut m = MeshBuilder::default();
        ring.append_mesh(&mut m, 0, 1);
        let expect = 75.0 * 7.0 + 0.5 * 2.5 * 0.625 * 2.0 * (9.5 + 5.5);
        assert!((volume(&m) - expect).abs() < 1e-9, "{} vs {expect}", volume(&m));
        assert_eq!(ring.top_z(), 7.625);
        // Parapets are for flat roofs only; a court too deep for the part is ignored.
        let mut gabled = house(RoofShape::Gabled);
        gabled.parapet_m = 1.0;
        assert_eq!(gabled.parapet_height(), 0.0);
        gabled.court_wing_m = Some(3.5);
        assert_eq!(gabled.court_of(0), None);
    }

    #[test]
    fn car_volume_is_body_plus_cabin() {
        let car = Car {
            footprint: Footprint { centre: DVec2::new(1.0, 2.0), axis: DVec2::from_angle(0.4), half: DVec2::new(2.2, 0.9) },
            base_z: 0.0,
            ground_z: 0.0,
            body_m: 0.8,
            height_m: 1.45,
            color: [0.5; 3],
            seed: 3,
        };
        let mut m = MeshBuilder::default();
        car.append_mesh(&mut m, 0, 1);
        // The cabin is a prismatoid (V = h / 6 (A0 + A1 + 4 Am)) left open at its base, where the
        // volume formula counts z_body * A0 / 3 more.
        let (a0, a1, am) = (2.728 * 1.656, 1.672 * 1.44, 2.2 * 1.548);
        let cabin = 0.65 / 6.0 * (a0 + a1 + 4.0 * am);
        let expect = 4.4 * 1.8 * 0.8 + cabin + 0.8 * a0 / 3.0;
        assert!((volume(&m) - expect).abs() < 1e-9, "{} vs {expect}", volume(&m));
        assert_eq!(m.faces.len(), 10 + 10);
        assert!(m.vertices.iter().all(|v| car.bounds().contains(v.truncate()) && v.z <= car.top_z() + 1e-12));
    }

    #[test]
    fn tree_canopy_is_closed_and_outward() {
        let t = Tree {
            position: DVec2::new(3.0, 4.0),
            ground_z: 1.0,
            crown_z: 9.0,
            radius: 4.0,
            half_height: 3.0,
            lobes: vec![Lobe { offset: DVec3::new(2.5, 0.5, 1.0), scale: 0.6 }],
            color: [0.1, 0.2, 0.05],
            seed: 9,
        };
        let mut m = MeshBuilder::default();
        t.append_mesh(&mut m, 0, 1);
        let canopy = MeshBuilder {
            vertices: m.vertices.clone(),
            faces: m.faces.iter().zip(&m.tags).filter(|(_, t)| **t == 0).map(|(f, _)| *f).collect(),
            tags: vec![],
        };
        let v = volume(&canopy);
        // Between the volumes of the smallest and largest ellipsoids the noise allows (the lobe is a
        // second closed blob, 0.6 times the size).
        let nominal = 4.0 / 3.0 * std::f64::consts::PI * 16.0 * 3.0 * (1.0 + 0.6f64.powi(3));
        assert!(v > 0.2 * nominal && v < CANOPY_BULGE.powi(3) * nominal, "{v}");
        for p in &m.vertices {
            assert!(t.bounds().contains(p.truncate()) && p.z <= t.top_z() + 1e-9);
        }
    }

    #[test]
    fn footprint_overlap_is_separating_axis_exact() {
        let a = Footprint { centre: DVec2::ZERO, axis: DVec2::X, half: DVec2::new(2.0, 1.0) };
        let b = Footprint { centre: DVec2::new(3.5, 0.0), axis: DVec2::from_angle(0.3), half: DVec2::new(1.0, 1.0) };
        assert!(a.overlaps(&b, 0.5) == b.overlaps(&a, 0.5));
        let far = Footprint { centre: DVec2::new(6.0, 0.0), ..b };
        assert!(!a.overlaps(&far, 0.1));
        assert!(a.contains(DVec2::new(1.9, 0.9), 0.0) && !a.contains(DVec2::new(2.1, 0.0), 0.0));
    }
}
