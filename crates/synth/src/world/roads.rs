//! Roads and paths: polylines with a width, and a grid index for nearest-road queries.

use std::collections::HashMap;

use terramesh_mesh::glam::DVec2;

/// What a road is paved with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum RoadSurface {
    /// Asphalt with painted markings, worn and patched.
    Asphalt,
    /// Newly laid asphalt: dark and almost uniform, with crisp markings.
    NewAsphalt,
    /// Unpaved track (soil and gravel with wheel ruts).
    Dirt,
}

/// A road: a polyline of centre points with a half-width, plus an optional pavement strip each side.
#[derive(Clone, Debug, PartialEq)]
pub struct Road {
    /// Centre-line points (world x, y).
    pub points: Vec<DVec2>,
    /// Half the carriageway width, metres.
    pub half_width: f64,
    /// Width of the pavement strip beyond each edge, metres (0 = none).
    pub sidewalk: f64,
    /// Surface material.
    pub surface: RoadSurface,
    /// Cumulative length at each point.
    cumulative: Vec<f64>,
}

impl Road {
    /// A road along `points` (at least two).
    pub fn new(points: Vec<DVec2>, half_width: f64, sidewalk: f64, surface: RoadSurface) -> Self {
        let mut cumulative = Vec::with_capacity(points.len());
        let mut acc = 0.0;
        for (k, p) in points.iter().enumerate() {
            if k > 0 {
                acc += p.distance(points[k - 1]);
            }
            cumulative.push(acc);
        }
        Self { points, half_width, sidewalk, surface, cumulative }
    }

    /// Total half-width including the pavement.
    pub fn reach(&self) -> f64 {
        self.half_width + self.sidewalk
    }

    /// Length of the centre line, metres.
    pub fn length(&self) -> f64 {
        self.cumulative.last().copied().unwrap_or(0.0)
    }

    /// The centre-line point at arc length `s` (clamped to the road) and the unit direction of travel
    /// there.
    pub fn point_at(&self, s: f64) -> (DVec2, DVec2) {
        let k = self.cumulative.partition_point(|&c| c <= s).clamp(1, self.points.len().max(2) - 1);
        let (a, b) = (self.points[k - 1], self.points[k]);
        let len = self.cumulative[k] - self.cumulative[k - 1];
        let t = if len > 0.0 { ((s - self.cumulative[k - 1]) / len).clamp(0.0, 1.0) } else { 0.0 };
        (a.lerp(b, t), (b - a).normalize_or_zero())
    }
}

/// The nearest road to a point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RoadHit {
    /// Index of the road.
    pub road: usize,
    /// Distance to the centre line, metres.
    pub distance: f64,
    /// Signed distance (positive on the left of the direction of travel).
    pub signed: f64,
    /// Arc length along the road of the closest centre-line point.
    pub along: f64,
}

/// Roads with a uniform-grid index of their segments.
#[derive(Clone, Debug, Default)]
pub struct RoadNetwork {
    /// The roads.
    pub roads: Vec<Road>,
    cell: f64,
    grid: HashMap<(i64, i64), Vec<(u32, u32)>>,
}

impl RoadNetwork {
    /// Indexes `roads` in square cells of `cell` metres.
    pub fn new(roads: Vec<Road>, cell: f64) -> Self {
        let mut grid: HashMap<(i64, i64), Vec<(u32, u32)>> = HashMap::new();
        for (ri, road) in roads.iter().enumerate() {
            let pad = road.reach() + 1.0;
            for s in 0..road.points.len().saturating_sub(1) {
                let (a, b) = (road.points[s], road.points[s + 1]);
                let lo = (a.min(b) - pad) / cell;
                let hi = (a.max(b) + pad) / cell;
                for cy in lo.y.floor() as i64..=hi.y.floor() as i64 {
                    for cx in lo.x.floor() as i64..=hi.x.floor() as i64 {
                        // Only cells the padded segment actually reaches.
                        let centre = (DVec2::new(cx as f64, cy as f64) + 0.5) * cell;
                        if segment_distance(centre, a, b).0 <= pad + cell * std::f64::consts::FRAC_1_SQRT_2 {
                            grid.entry((cx, cy)).or_default().push((ri as u32, s as u32));
                        }
                    }
                }
            }
        }
        Self { roads, cell, grid }
    }

    /// The nearest road whose reach (carriageway + pavement) contains `p`, if any.
    pub fn nearest(&self, p: DVec2) -> Option<RoadHit> {
        let key = ((p.x / self.cell).floor() as i64, (p.y / self.cell).floor() as i64);
        let mut best: Option<RoadHit> = None;
        for &(ri, s) in self.grid.get(&key)? {
            let road = &self.roads[ri as usize];
            let (a, b) = (road.points[s as usize], road.points[s as usize + 1]);
            let (d, t) = segment_distance(p, a, b);
            if d > road.reach() {
                continue;
            }
            let score = d - road.reach();
            if best.is_none_or(|h| score < h.distance - self.roads[h.road].reach()) {
                let dir = b - a;
                let side = dir.perp_dot(p - a).signum();
                let along = road.cumulative[s as usize] + t * dir.length();
                best = Some(RoadHit { road: ri as usize, distance: d, signed: side * d, along });
            }
        }
        best
    }

    /// How many different roads have `p` within their reach (carriageway + pavement) grown by
    /// `margin` (at most 1 m, the padding of the index).
    pub fn roads_reaching(&self, p: DVec2, margin: f64) -> usize {
        let key = ((p.x / self.cell).floor() as i64, (p.y / self.cell).floor() as i64);
        let mut seen: Vec<u32> = Vec::new();
        for &(ri, s) in self.grid.get(&key).map(Vec::as_slice).unwrap_or(&[]) {
            let road = &self.roads[ri as usize];
            let (d, _) = segment_distance(p, road.points[s as usize], road.points[s as usize + 1]);
            if d <= road.reach() + margin.min(1.0) && !seen.contains(&ri) {
                seen.push(ri);
            }
        }
        seen.len()
    }

    /// Distance from `p` to the nearest road edge including its pavement (negative inside), or `None`
    /// when no road is within `radius` of it.
    pub fn clearance(&self, p: DVec2, radius: f64) -> Option<f64> {
        let mut best: Option<f64> = None;
        let r = (radius / self.cell).ceil() as i64;
        let (kx, ky) = ((p.x / self.cell).floor() as i64, (p.y / self.cell).floor() as i64);
        for cy in ky - r..=ky + r {
            for cx in kx - r..=kx + r {
                for &(ri, s) in self.grid.get(&(cx, cy)).map(Vec::as_slice).unwrap_or(&[]) {
                    let road = &self.roads[ri as usize];
                    let (d, _) = segment_distance(p, road.points[s as usize], road.points[s as usize + 1]);
                    let c = d - road.reach();
                    if c <= radius && best.is_none_or(|b| c < b) {
                        best = Some(c);
                    }
                }
            }
        }
        best
    }
}

/// Distance from `p` to segment a-b and the segment parameter t in [0, 1] of the closest point.
pub fn segment_distance(p: DVec2, a: DVec2, b: DVec2) -> (f64, f64) {
    let ab = b - a;
    let len2 = ab.length_squared();
    let t = if len2 > 0.0 { ((p - a).dot(ab) / len2).clamp(0.0, 1.0) } else { 0.0 };
    ((a + ab * t).distance(p), t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_road_matches_brute_force() {
        let roads = vec![
            Road::new(vec![DVec2::new(-50.0, 0.0), DVec2::new(50.0, 3.0)], 4.0, 2.0, RoadSurface::Asphalt),
            Road::new(
                vec![DVec2::new(0.0, -40.0), DVec2::new(5.0, 0.0), DVec2::new(-3.0, 40.0)],
                3.0,
                0.0,
                RoadSurface::Dirt,
            ),
        ];
        let net = RoadNetwork::new(roads.clone(), 7.0);
        for i in 0..4000 {
            let p = DVec2::new((i % 80) as f64 * 1.1 - 44.0, (i / 80) as f64 * 1.3 - 33.0);
            let brute = roads
                .iter()
                .enumerate()
                .flat_map(|(ri, r)| {
                    r.points.windows(2).map(move |w| (ri, segment_distance(p, w[0], w[1]).0, r.reach()))
                })
                .filter(|&(_, d, reach)| d <= reach)
                .min_by(|a, b| (a.1 - a.2).total_cmp(&(b.1 - b.2)));
            let hit = net.nearest(p);
            assert_eq!(hit.map(|h| h.road), brute.map(|b| b.0), "at {p}");
            if let (Some(h), Some(b)) = (hit, brute) {
                assert!((h.distance - b.1).abs() < 1e-12);
            }
        }
    }
}
