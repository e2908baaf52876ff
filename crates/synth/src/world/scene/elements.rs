//! Scene elements shared by the layouts (lawns with footpaths, car parks, plazas, courtyard
//! buildings, cars, street trees) and the campus layout.

use rand::Rng;
use terramesh_mesh::glam::DVec2;

use super::{Axes, Gen, Grid, Placer, grid_lines, split_lots, srgb};
use crate::world::cover::{Area, BAY_DEPTH_M, BAY_ROW_PERIOD_M, BAY_WIDTH_M, Cover};
use crate::world::objects::{Car, Footprint, RoofShape};
use crate::world::roads::{Road, RoadSurface, segment_distance};

/// Paint colours of cars (sRGB) and how common each is, in parts per hundred.
const CAR_PAINT: [((u8, u8, u8), u32); 10] = [
    ((236, 236, 232), 22),
    ((24, 24, 26), 18),
    ((98, 100, 104), 16),
    ((176, 179, 183), 14),
    ((32, 46, 86), 10),
    ((152, 26, 26), 8),
    ((52, 92, 162), 4),
    ((32, 62, 42), 3),
    ((192, 172, 132), 3),
    ((212, 152, 32), 2),
];

/// The rectangle of the lot (s0, s1, t0, t1) of a grid shrunk by `inset`, if anything is left.
pub(super) fn lot_footprint(axes: Axes, (a0, a1, b0, b1): (f64, f64, f64, f64), inset: f64) -> Option<Footprint> {
    let half = DVec2::new((a1 - a0) / 2.0 - inset, (b1 - b0) / 2.0 - inset);
    (half.x > 1.0 && half.y > 1.0).then(|| Footprint { centre: axes.point((a0 + a1) / 2.0, (b0 + b1) / 2.0), axis: axes.u, half })
}

/// A broadleaf crown radius for a tree of `height` metres (older, taller trees spread wider).
fn crown_for(rng: &mut impl Rng, height: f64) -> f64 {
    (0.22 * height + rng.random_range(-0.8..1.2)).clamp(2.0, 7.5)
}

impl Gen<'_, '_> {
    /// Whether `f` comes within 2 m of a pond.
    pub(super) fn over_pond(&self, f: &Footprint) -> bool {
        self.ponds.iter().any(|p| p.overlaps(f, 2.0))
    }

    /// A lawn over `f` with one to three footpaths (diagonals, midlines or a chord between opposite
    /// sides; none that would cross a pond) and trees of `heights` metres, about one per
    /// `m2_per_tree`, a share of them in groups whose crowns merge.
    pub(super) fn lawn(&mut self, placer: &mut Placer<'_>, f: Footprint, m2_per_tree: f64, heights: (f64, f64)) {
        let c = f.corners();
        let (u, v) = (f.axis * f.half.x, f.axis.perp() * f.half.y);
        let mut candidates = vec![[c[0], c[2]], [c[1], c[3]], [f.centre - u, f.centre + u], [f.centre - v, f.centre + v]];
        let (x0, x1) = (self.rng.random_range(-0.8..0.8), self.rng.random_range(-0.8..0.8));
        candidates.push([f.centre - v + u * x0, f.centre + v + u * x1]);
        let half_width = self.rng.random_range(0.9..1.5);
        let wanted = self.rng.random_range(1..=3);
        let mut paths = Vec::new();
        for _ in 0..wanted {
            let k = self.rng.random_range(0..candidates.len());
            let [a, b] = candidates.swap_remove(k);
            let dry = self.ponds.iter().all(|p| segment_distance(p.centre, a, b).0 > p.half.max_element() + 2.0);
            if dry {
                paths.push([a, b]);
                placer.paths.push(([a, b], half_width));
            }
        }
        self.areas.push(Area { shape: f, cover: Cover::Lawn { paths, path_half_width_m: half_width }, seed: self.rng.random() });
        let n = (4.0 * f.half.x * f.half.y / m2_per_tree).round() as usize;
        let mut last: Option<DVec2> = None;
        for _ in 0..n {
            let p = match last {
                Some(q) if self.rng.random_bool(0.4) => {
                    q + DVec2::from_angle(self.rng.random_range(0.0..std::f64::consts::TAU)) * self.rng.random_range(3.0..7.0)
                }
                _ => f.centre + u * self.rng.random_range(-0.9..0.9) + v * self.rng.random_range(-0.9..0.9),
            };
            let h = self.rng.random_range(heights.0..heights.1);
            let r = crown_for(self.rng, h);
            if f.contains(p, -1.0) && placer.tree_fits(p, 0.5 * r) {
                self.tree(placer, p, r, h);
                last = Some(p);
            }
        }
    }

    /// A car park over `f` (rows along its longer side), a share `fresh` of them new asphalt, with
    /// cars in 40-90 % of the bays.
    pub(super) fn car_park(&mut self, placer: &mut Placer<'_>, f: Footprint, fresh: f64) {
        let f = f.long_axis_first();
        if f.half.y * 2.0 < 2.0 * BAY_DEPTH_M || f.half.x * 2.0 < 4.0 * BAY_WIDTH_M || !placer.fits(&f, 0.3, 0.5) {
            return;
        }
        placer.add(f);
        let fresh = self.rng.random_bool(fresh);
        let area = Area { shape: f, cover: Cover::CarPark { fresh }, seed: self.rng.random() };
        let occupancy = self.rng.random_range(0.4..0.9);
        let (bays, rows) = ((2.0 * f.half.x / BAY_WIDTH_M) as usize, (2.0 * f.half.y / BAY_ROW_PERIOD_M).ceil() as usize);
        for row in 0..rows {
            for (depth, nose) in [(0.5, 1.0), (1.5, -1.0)] {
                let b = row as f64 * BAY_ROW_PERIOD_M + depth * BAY_DEPTH_M;
                if b + 0.5 * BAY_DEPTH_M > 2.0 * f.half.y {
                    continue;
                }
                for j in 0..bays {
                    if !self.rng.random_bool(occupancy) {
                        continue;
                    }
                    let a = (j as f64 + 0.5) * BAY_WIDTH_M + self.rng.random_range(-0.15..0.15);
                    let centre = f.centre + f.axis * (a - f.half.x) + f.axis.perp() * (b - f.half.y + self.rng.random_range(-0.3..0.3));
                    let heading = DVec2::from_angle((f.axis.perp() * nose).to_angle() + self.rng.random_range(-0.04..0.04));
                    if placer.extent.contains(centre) {
                        self.car(placer, centre, heading);
                    }
                }
            }
        }
        self.areas.push(area);
    }

    /// A paved plaza over `f` with a few trees in planters.
    pub(super) fn plaza(&mut self, placer: &mut Placer<'_>, f: Footprint) {
        self.areas.push(Area { shape: f, cover: Cover::Plaza, seed: self.rng.random() });
        for _ in 0..self.rng.random_range(2..=7) {
            let p = f.centre + f.axis * f.half.x * self.rng.random_range(-0.8..0.8) + f.axis.perp() * f.half.y * self.rng.random_range(-0.8..0.8);
            let h = self.rng.random_range(6.0..12.0);
            let r = crown_for(self.rng, h).min(4.0);
            if placer.tree_fits(p, 0.5 * r) {
                self.tree(placer, p, r, h);
            }
        }
    }

    /// A courtyard building over `f` (wings `wing` metres deep, flat with a parapet or hipped all
    /// round) with a lawn or paved court and a few trees in it. Returns whether it was built.
    pub(super) fn courtyard_building(&mut self, placer: &mut Placer<'_>, f: Footprint, wing: f64, height: f64, roof: RoofShape) -> bool {
        let court = Footprint { half: f.half - wing, ..f };
        if court.half.min_element() < 4.0 || !placer.fits(&f, 0.5, 0.5) {
            return false;
        }
        placer.add(f);
        let b = self.building_with(placer, vec![f], height, roof, Some(wing));
        self.buildings.push(b);
        if self.rng.random_bool(0.6) {
            let hw = self.rng.random_range(0.7..1.1);
            let (u, v) = (court.axis * court.half.x, court.axis.perp() * court.half.y);
            let paths: Vec<[DVec2; 2]> = if self.rng.random_bool(0.5) {
                vec![[court.centre - u, court.centre + u], [court.centre - v, court.centre + v]]
            } else {
                let c = court.corners();
                vec![[c[0], c[2]], [c[1], c[3]]]
            };
            self.areas.push(Area { shape: court, cover: Cover::Lawn { paths: paths.clone(), path_half_width_m: hw }, seed: self.rng.random() });
            for _ in 0..self.rng.random_range(0..=3) {
                let h = self.rng.random_range(6.0..14.0);
                let r = crown_for(self.rng, h).min(0.45 * court.half.min_element());
                let p = court.centre
                    + court.axis * (court.half.x - r) * self.rng.random_range(-0.9..0.9)
                    + court.axis.perp() * (court.half.y - r) * self.rng.random_range(-0.9..0.9);
                if paths.iter().all(|[a, b]| segment_distance(p, *a, *b).0 > hw + 0.8) {
                    self.tree(placer, p, r, h);
                }
            }
        } else {
            self.areas.push(Area { shape: court, cover: Cover::Plaza, seed: self.rng.random() });
        }
        true
    }

    /// A car (or, one in eight, a van) centred at `centre` facing `heading`, of random size and
    /// paint, sitting on the terrain.
    pub(super) fn car(&mut self, placer: &Placer<'_>, centre: DVec2, heading: DVec2) {
        let van = self.rng.random_bool(0.12);
        let (length, width, body_m, height_m) = if van {
            (self.rng.random_range(4.8..5.6), self.rng.random_range(1.9..2.05), self.rng.random_range(0.95..1.1), self.rng.random_range(1.9..2.3))
        } else {
            (self.rng.random_range(3.9..4.9), self.rng.random_range(1.7..1.88), self.rng.random_range(0.72..0.88), self.rng.random_range(1.38..1.6))
        };
        let footprint = Footprint { centre, axis: heading.normalize_or(DVec2::X), half: DVec2::new(length, width) / 2.0 };
        let (lo, hi) = footprint
            .corners()
            .iter()
            .chain(std::iter::once(&centre))
            .map(|&p| placer.terrain.height_at(p))
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), z| (lo.min(z), hi.max(z)));
        let mut draw = self.rng.random_range(0..100);
        let paint = CAR_PAINT
            .iter()
            .find(|(_, w)| {
                let hit = draw < *w;
                draw = draw.saturating_sub(*w);
                hit
            })
            .map_or(CAR_PAINT[0].0, |(c, _)| *c);
        self.cars.push(Car {
            footprint,
            base_z: lo - 0.15,
            ground_z: hi,
            body_m,
            height_m,
            color: super::jitter(self.rng, srgb(paint.0, paint.1, paint.2), 0.06),
            seed: self.rng.random(),
        });
    }

    /// Cars parked at the kerb (`parked` per 6 m of kerb) and, more rarely, driving in the lanes of
    /// every paved road; none near a junction.
    pub(super) fn kerb_cars(&mut self, placer: &Placer<'_>, roads: &[Road], parked: f64) {
        for road in roads.iter().filter(|r| r.surface != RoadSurface::Dirt && r.half_width >= 2.8) {
            let mut s = self.rng.random_range(0.0..6.0);
            while s < road.length() {
                let (p, dir) = road.point_at(s);
                for side in [-1.0, 1.0] {
                    let draw = self.rng.random_range(0.0..1.0);
                    let offset = if draw < parked {
                        road.half_width - 1.15
                    } else if draw < parked + 0.03 {
                        0.45 * road.half_width
                    } else {
                        continue;
                    };
                    let centre = p + dir.perp() * side * offset;
                    if placer.extent.contains(centre) && placer.roads.roads_reaching(centre, 1.0) == 1 {
                        self.car(placer, centre, dir * -side);
                    }
                }
                s += self.rng.random_range(5.6..7.2);
            }
        }
    }

    /// Trees along the pavements of every road with one, each side with probability `chance` every
    /// 9-15 m.
    pub(super) fn street_trees(&mut self, placer: &Placer<'_>, roads: &[Road], chance: f64, radius: (f64, f64), height: (f64, f64)) {
        for road in roads.iter().filter(|r| r.sidewalk > 0.0) {
            let (a, b) = (road.points[0], road.points[road.points.len() - 1]);
            let dir = (b - a).normalize_or_zero();
            let len = a.distance(b);
            let mut s = self.rng.random_range(0.0..12.0);
            while s < len {
                for side in [-1.0, 1.0] {
                    if self.rng.random_bool(chance) {
                        let p = a + dir * s + dir.perp() * side * (road.half_width + 0.6 * road.sidewalk + 0.9);
                        let r = self.rng.random_range(radius.0..radius.1);
                        if placer.tree_fits(p, 0.5 * r) {
                            let h = self.rng.random_range(height.0..height.1);
                            self.tree(placer, p, r, h);
                        }
                    }
                }
                s += self.rng.random_range(9.0..15.0);
            }
        }
    }

    /// A university campus: blocks between sparse roads split into large lots, each a building
    /// (often round a courtyard; flat with a parapet or pitched), a lawn with footpaths and mature
    /// trees, a car park or a plaza (buildings and car parks keep off ponds, footpaths go round them,
    /// a plaza can run down to the water).
    pub(super) fn campus(&mut self, placer: &mut Placer<'_>, roads: &[Road], grid: Grid) {
        let Grid { axes, pu, pv, ou, ov, reach } = grid;
        let (su, sv) = (Axes::span(placer.extent, axes.u), Axes::span(placer.extent, axes.v));
        let setback = reach + 3.0;
        for s0 in grid_lines(su.0, su.1, pu, ou) {
            for t0 in grid_lines(sv.0, sv.1, pv, ov) {
                let block = (s0 + setback, s0 + pu - setback, t0 + setback, t0 + pv - setback);
                let mut lots = Vec::new();
                split_lots(self.rng, block, (30.0, 62.0), &mut lots);
                for lot in lots {
                    let Some(f) = lot_footprint(axes, lot, 1.0) else { continue };
                    if !f.bounds().intersects(&placer.extent) {
                        continue;
                    }
                    match self.rng.random_range(0..100) {
                        0..=61 => self.campus_building(placer, axes, lot),
                        62..=79 => self.lawn(placer, f, 160.0, (8.0, 25.0)),
                        80..=90 => self.car_park(placer, Footprint { half: f.half - 0.5, ..f }, 0.5),
                        _ => self.plaza(placer, f),
                    }
                }
            }
        }
        self.street_trees(placer, roads, 0.55, (3.0, 5.0), (8.0, 18.0));
        let n = (placer.extent.area() / 900.0) as usize;
        for _ in 0..n {
            let e = placer.extent;
            let p = DVec2::new(self.rng.random_range(e.min.x..e.max.x), self.rng.random_range(e.min.y..e.max.y));
            let h = self.rng.random_range(8.0..24.0);
            let r = crown_for(self.rng, h);
            if placer.tree_fits(p, 0.6 * r) {
                self.tree(placer, p, r, h);
            }
        }
    }

    /// A campus building on `lot`: round a courtyard when the lot is large enough (two in five),
    /// else a long range, sometimes with a wing; flat with a parapet or pitched.
    fn campus_building(&mut self, placer: &mut Placer<'_>, axes: Axes, lot: (f64, f64, f64, f64)) {
        let inset = self.rng.random_range(2.0..5.0);
        let Some(f) = lot_footprint(axes, lot, inset) else { return };
        if f.half.min_element() < 6.0 {
            return;
        }
        if f.half.min_element() >= 16.0 && self.rng.random_bool(0.4) {
            let wing = self.rng.random_range(8.0..12.0f64).min(f.half.min_element() - 6.0);
            let height = self.rng.random_range(10.0..18.0);
            let roof = if self.rng.random_bool(0.5) { RoofShape::Flat } else { RoofShape::Hipped };
            if self.courtyard_building(placer, f, wing, height, roof) {
                return;
            }
        }
        // A range along the lot's long side, 15-22 m deep, set somewhere across the lot.
        let f = f.long_axis_first();
        let depth = self.rng.random_range(7.5..11.0f64).min(f.half.y);
        let shift = (f.half.y - depth) * self.rng.random_range(-1.0..1.0);
        let main = Footprint { centre: f.centre + f.axis.perp() * shift, axis: f.axis, half: DVec2::new(f.half.x * self.rng.random_range(0.85..1.0), depth) };
        if !placer.fits(&main, 1.0, 1.0) {
            return;
        }
        let mut parts = vec![main];
        if self.rng.random_bool(0.35) {
            // A wing off one end, toward the open side of the lot.
            let toward = if shift > 0.0 { -1.0 } else { 1.0 };
            let wing_half = DVec2::new(self.rng.random_range(5.0..8.0), self.rng.random_range(6.0..12.0f64).min(f.half.y));
            let end = if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let centre = main.centre + main.axis * end * (main.half.x - wing_half.x) + main.axis.perp() * toward * (main.half.y + wing_half.y - 0.5);
            let wing = Footprint { centre, axis: main.axis, half: wing_half };
            if f.contains(centre, 0.0) && placer.fits(&wing, 1.0, 1.0) {
                parts.push(wing);
            }
        }
        for p in &parts {
            placer.add(*p);
        }
        let roof = match self.rng.random_range(0..20) {
            0..=8 => RoofShape::Flat,
            9..=14 => RoofShape::Gabled,
            _ => RoofShape::Hipped,
        };
        let height = if roof == RoofShape::Flat { self.rng.random_range(8.0..22.0) } else { self.rng.random_range(9.0..15.0) };
        let b = self.building(placer, parts, height, roof);
        let (host, roof_z, flat) = (b.parts[0], b.eave_z, b.roof == RoofShape::Flat);
        self.buildings.push(b);
        if flat && self.rng.random_bool(0.75) {
            self.rooftop_boxes(&host, roof_z);
        }
    }
}
