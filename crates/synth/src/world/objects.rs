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
}

/// A building: one or more rectangular parts sharing base, eave height and roof.
#[derive(Clone, Debug, PartialEq)]
pub struct Building {
    /// Plan rectangles (an L-shaped building has two).
    pub parts: Vec<Footprint>,
    /// Bottom of the walls (below the lowest terrain point under the footprint).
    pub base_z: f64,
    /// Top of the walls.
    pub eave_z: f64,
    /// Roof shape.
    pub roof: RoofShape,
    /// Roof rise per metre of horizontal run (tan of the pitch) for pitched roofs.
    pub pitch: f64,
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

impl Building {
    /// Highest point of the building.
    pub fn top_z(&self) -> f64 {
        let rise = match self.roof {
            RoofShape::Flat => 0.0,
            _ => self.parts.iter().map(|p| p.half.x.min(p.half.y)).fold(0.0, f64::max) * self.pitch,
        };
        self.eave_z + rise
    }

    /// Plan bounds.
    pub fn bounds(&self) -> Rect {
        self.parts.iter().map(Footprint::bounds).reduce(Rect::union).unwrap_or(Rect::EMPTY)
    }

    /// Appends the building's triangles: walls tagged `wall`, roof faces tagged `roof`. Every planar
    /// polygon gets its own vertices, so smoothed vertex normals equal the face normals (sharp edges).
    pub fn append_mesh(&self, out: &mut MeshBuilder, wall: u32, roof: u32) {
        for part in &self.parts {
            let f = part.long_axis_first();
            let [c0, c1, c2, c3] = f.corners();
            let at = |p: DVec2, z: f64| DVec3::new(p.x, p.y, z);
            let interior = at(f.centre, 0.5 * (self.base_z + self.eave_z));
            let (b, e) = (self.base_z, self.eave_z);
            for (p, q) in [(c0, c1), (c1, c2), (c2, c3), (c3, c0)] {
                out.quad([at(p, b), at(q, b), at(q, e), at(p, e)], interior, wall);
            }
            let (u, half) = (f.axis, f.half);
            match self.roof {
                RoofShape::Flat => out.quad([at(c0, e), at(c1, e), at(c2, e), at(c3, e)], interior, roof),
                RoofShape::Gabled | RoofShape::Hipped => {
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

/// A tree: an irregular ellipsoidal canopy on a trunk.
#[derive(Clone, Debug, PartialEq)]
pub struct Tree {
    /// Trunk position (world x, y).
    pub position: DVec2,
    /// Terrain height at the trunk.
    pub ground_z: f64,
    /// Height of the canopy centre.
    pub crown_z: f64,
    /// Horizontal canopy radius, metres.
    pub radius: f64,
    /// Vertical canopy half-height, metres.
    pub half_height: f64,
    /// Canopy base colour (linear RGB).
    pub color: [f64; 3],
    /// Seed of its shape and leaf texture.
    pub seed: u64,
}

/// Radial irregularity of a canopy: the largest factor [`Tree::append_mesh`] can scale a radius by.
pub const CANOPY_BULGE: f64 = 1.35;

impl Tree {
    /// Plan bounds of the canopy.
    pub fn bounds(&self) -> Rect {
        let r = self.radius * CANOPY_BULGE;
        Rect { min: self.position - r, max: self.position + r }
    }

    /// Highest point of the canopy.
    pub fn top_z(&self) -> f64 {
        self.crown_z + self.half_height * CANOPY_BULGE
    }

    /// Appends the canopy (a noise-displaced sphere with shared vertices, so it shades smoothly) tagged
    /// `canopy` and a five-sided trunk tagged `trunk`.
    pub fn append_mesh(&self, out: &mut MeshBuilder, canopy: u32, trunk: u32) {
        const RINGS: usize = 6;
        const SEGMENTS: usize = 11;
        let centre = DVec3::new(self.position.x, self.position.y, self.crown_z);
        let shape = |dir: DVec3| {
            let n = 0.22 * noise::value3(self.seed, dir * 1.6 + 3.0) + 0.1 * noise::value3(self.seed ^ 1, dir * 3.7);
            let r = (1.0 + n).clamp(0.6, CANOPY_BULGE);
            // The underside is flatter than the top.
            let zs = if dir.z < 0.0 { 0.75 } else { 1.0 };
            centre + DVec3::new(dir.x * self.radius, dir.y * self.radius, dir.z * self.half_height * zs) * r
        };
        let base = out.vertices.len() as u32;
        out.push_vertex(shape(DVec3::Z));
        for ring in 1..=RINGS {
            let theta = std::f64::consts::PI * ring as f64 / (RINGS + 1) as f64;
            let phase = noise::unit(noise::hash3(self.seed, ring as i64, 0, 7)) * 0.5;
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
    fn tree_canopy_is_closed_and_outward() {
        let t = Tree {
            position: DVec2::new(3.0, 4.0),
            ground_z: 1.0,
            crown_z: 9.0,
            radius: 4.0,
            half_height: 3.0,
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
        // Between the volumes of the smallest and largest ellipsoids the noise allows.
        let nominal = 4.0 / 3.0 * std::f64::consts::PI * 16.0 * 3.0;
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
