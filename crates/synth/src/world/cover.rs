//! Land-cover areas laid over the ground: ponds, lawns with footpaths, car parks and paved plazas.
//! They change the ground's material only, except ponds, whose water surface is level (the terrain is
//! flattened under them, see [`Pond`]).

use std::collections::HashMap;

use terramesh_mesh::glam::DVec2;

use super::Rect;
use super::objects::Footprint;
use crate::noise;

/// What an area is covered with.
#[derive(Clone, Debug, PartialEq)]
pub enum Cover {
    /// Still water: nearly uniform and without texture, so feature matching finds almost nothing.
    Water {
        /// Height of the water surface, metres.
        level_m: f64,
    },
    /// Mown lawn (with mowing stripes along the area's axis) crossed by footpaths.
    Lawn {
        /// Centre lines of the footpaths.
        paths: Vec<[DVec2; 2]>,
        /// Half-width of every footpath, metres.
        path_half_width_m: f64,
    },
    /// Car park: bays 2.5 m wide and 5 m deep in back-to-back rows across the area's axis, with
    /// 6 m aisles between them.
    CarPark {
        /// Newly laid asphalt: dark, almost uniform (little for feature matching), crisp white lines.
        fresh: bool,
    },
    /// Paved plaza or courtyard.
    Plaza,
}

/// Bay width of a car park, metres.
pub const BAY_WIDTH_M: f64 = 2.5;
/// Bay depth of a car park, metres.
pub const BAY_DEPTH_M: f64 = 5.0;
/// Period of the car-park rows across the bays: two bays back to back and an aisle, metres.
pub const BAY_ROW_PERIOD_M: f64 = 2.0 * BAY_DEPTH_M + 6.0;

/// A piece of land cover.
#[derive(Clone, Debug, PartialEq)]
pub struct Area {
    /// Its rectangle (a pond's shore lies inside it, see [`Pond`]).
    pub shape: Footprint,
    /// What covers it.
    pub cover: Cover,
    /// Seed of its texture and (for a pond) of its shore.
    pub seed: u64,
}

impl Area {
    /// Whether ground point `q` is covered by this area.
    pub fn contains(&self, q: DVec2) -> bool {
        match self.cover {
            Cover::Water { .. } => Pond::of(self).shore_distance(q) < 0.0,
            _ => self.shape.contains(q, 0.0),
        }
    }

    /// `q` in the area's frame: metres along its axis and across it, from its smallest corner.
    pub fn local(&self, q: DVec2) -> DVec2 {
        let f = &self.shape;
        let d = q - f.centre;
        DVec2::new(d.dot(f.axis) + f.half.x, d.dot(f.axis.perp()) + f.half.y)
    }
}

/// Largest factor by which a pond's shore departs from its ellipse.
pub const SHORE_BULGE: f64 = 1.28;

/// A pond: an ellipse (the area's half-extents divided by [`SHORE_BULGE`]) with a wavy shore.
#[derive(Clone, Copy, Debug)]
pub struct Pond {
    /// Centre and axes.
    pub shape: Footprint,
    /// Shore seed.
    pub seed: u64,
}

impl Pond {
    /// The pond of a water area.
    pub fn of(area: &Area) -> Pond {
        Pond { shape: area.shape, seed: area.seed }
    }

    /// Signed distance-like measure to the shore (negative in the water), in units of the pond's
    /// nominal radius: 0 on the shore, -1 at the centre.
    pub fn shore_distance(&self, q: DVec2) -> f64 {
        let f = &self.shape;
        let d = q - f.centre;
        let e = DVec2::new(d.dot(f.axis) / f.half.x, d.dot(f.axis.perp()) / f.half.y) * SHORE_BULGE;
        let r = e.length();
        if r < 1e-12 {
            return -1.0;
        }
        r / self.wave(e / r) - 1.0
    }

    /// The shore's radius in direction `dir` (a unit vector in the ellipse's frame) relative to the
    /// ellipse: periodic in the angle, as noise sampled on a circle.
    fn wave(&self, dir: DVec2) -> f64 {
        let w = 1.0 + 0.17 * noise::value2(self.seed, dir * 1.7 + 5.0) + 0.07 * noise::value2(self.seed ^ 1, dir * 4.3 - 2.0);
        w.clamp(0.6, SHORE_BULGE)
    }

    /// Half-extents of the water along the pond's axes (its shore sampled every 1.4 degrees).
    pub fn water_half(&self) -> DVec2 {
        let reach = (0..256)
            .map(|k| {
                let dir = DVec2::from_angle(std::f64::consts::TAU * k as f64 / 256.0);
                (dir * self.wave(dir)).abs()
            })
            .fold(DVec2::ZERO, DVec2::max);
        reach * self.shape.half / SHORE_BULGE
    }
}

/// The land-cover areas with a uniform-grid index; where areas overlap, the first one wins.
#[derive(Clone, Debug, Default)]
pub struct LandCover {
    /// The areas, in priority order.
    pub areas: Vec<Area>,
    cells: HashMap<(i64, i64), Vec<u32>>,
}

const CELL: f64 = 24.0;

impl LandCover {
    /// Indexes `areas`.
    pub fn new(areas: Vec<Area>) -> Self {
        let mut cells: HashMap<(i64, i64), Vec<u32>> = HashMap::new();
        for (i, a) in areas.iter().enumerate() {
            let b: Rect = a.shape.bounds();
            let (lo, hi) = ((b.min / CELL).floor(), (b.max / CELL).floor());
            for y in lo.y as i64..=hi.y as i64 {
                for x in lo.x as i64..=hi.x as i64 {
                    cells.entry((x, y)).or_default().push(i as u32);
                }
            }
        }
        Self { areas, cells }
    }

    /// The area covering `q`, if any.
    pub fn at(&self, q: DVec2) -> Option<&Area> {
        let key = ((q.x / CELL).floor() as i64, (q.y / CELL).floor() as i64);
        self.cells.get(&key)?.iter().map(|&i| &self.areas[i as usize]).find(|a| a.contains(q))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_index_finds_what_a_scan_finds() {
        let pond = Area {
            shape: Footprint { centre: DVec2::new(10.0, 0.0), axis: DVec2::from_angle(0.5), half: DVec2::new(20.0, 12.0) },
            cover: Cover::Water { level_m: 0.0 },
            seed: 4,
        };
        let lawn = Area {
            shape: Footprint { centre: DVec2::new(0.0, 5.0), axis: DVec2::X, half: DVec2::new(30.0, 15.0) },
            cover: Cover::Lawn { paths: vec![], path_half_width_m: 1.0 },
            seed: 5,
        };
        let cover = LandCover::new(vec![pond.clone(), lawn.clone()]);
        let (mut water, mut grass) = (0, 0);
        for i in 0..6400 {
            let q = DVec2::new((i % 80) as f64 - 40.0, (i / 80) as f64 - 40.0);
            let scan = cover.areas.iter().find(|a| a.contains(q));
            assert_eq!(cover.at(q), scan, "at {q}");
            match scan.map(|a| &a.cover) {
                Some(Cover::Water { .. }) => water += 1,
                Some(Cover::Lawn { .. }) => grass += 1,
                _ => {}
            }
        }
        // The pond is an ellipse of half-axes 20 / 1.28 and 12 / 1.28 (area 460 m²) with a wavy
        // shore; the lawn is what is left of its 60 x 30 m rectangle.
        assert_eq!((water, grass), (447, 1444));
        assert!(pond.contains(DVec2::new(10.0, 0.0)) && !pond.contains(DVec2::new(10.0, 12.0)));
    }
}
