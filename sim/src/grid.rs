//! A clearance grid over a world: for each cell centre, the exact distance to the nearest
//! obstacle (capped), computed lazily, and the searches built on it — A* (8-connected,
//! octile heuristic) through the cells whose clearance is at least an inflation radius,
//! and the widest path (the route whose narrowest point is widest).
//!
//! An occupancy grid "inflated by r" is exactly the set of cells with clearance < r, so the
//! one grid serves the classifier (route length, exit width), the A* guidance and the
//! rule-based baselines.

use crate::world::World;
use glam::Vec2;
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::ops::Deref;

/// Lazily computed clearances over a rectangle of a world. `W` is whatever holds the world:
/// `&World` for a one-off query, `Arc<World>` for a grid that lives through an episode.
pub struct ClearanceGrid<W: Deref<Target = World>> {
    world: W,
    origin: Vec2,
    cell: f32,
    nx: usize,
    ny: usize,
    cap: f32,
    /// Clearance per cell; NaN until computed.
    cache: Vec<f32>,
    /// Obstacles (body indices) near each bucket of `BUCKET` cells.
    buckets: Vec<Vec<u32>>,
    bx: usize,
}

const BUCKET: usize = 16;

/// A path through cell centres, with its length.
#[derive(Debug, Clone, PartialEq)]
pub struct GridPath {
    pub points: Vec<Vec2>,
    pub length: f32,
}

impl<W: Deref<Target = World>> ClearanceGrid<W> {
    /// A grid of square cells of side `cell` covering `[min, max]`; clearances are capped at
    /// `cap` (anything farther reads `cap`).
    pub fn new(world: W, min: Vec2, max: Vec2, cell: f32, cap: f32) -> Self {
        let size = (max - min).max(Vec2::splat(cell));
        let nx = (size.x / cell).ceil() as usize;
        let ny = (size.y / cell).ceil() as usize;
        let bx = nx.div_ceil(BUCKET);
        let by = ny.div_ceil(BUCKET);
        let bucket_side = BUCKET as f32 * cell;
        let mut buckets = vec![Vec::new(); bx * by];
        for (i, b) in world.bodies.iter().enumerate() {
            // Every bucket within cap (plus the bucket's half diagonal) of the bounding circle.
            let reach = b.radius + cap;
            let lo = ((b.centre - Vec2::splat(reach) - min) / bucket_side).floor();
            let hi = ((b.centre + Vec2::splat(reach) - min) / bucket_side).floor();
            let (x0, x1) = (lo.x.max(0.0) as usize, (hi.x.max(-1.0) as isize).min(bx as isize - 1));
            let (y0, y1) = (lo.y.max(0.0) as usize, (hi.y.max(-1.0) as isize).min(by as isize - 1));
            for y in y0 as isize..=y1 {
                for x in x0 as isize..=x1 {
                    buckets[y as usize * bx + x as usize].push(i as u32);
                }
            }
        }
        Self { world, origin: min, cell, nx, ny, cap, cache: vec![f32::NAN; nx * ny], buckets, bx }
    }

    pub fn size(&self) -> (usize, usize) {
        (self.nx, self.ny)
    }

    pub fn cell_size(&self) -> f32 {
        self.cell
    }

    /// The cell containing `p`, if inside the grid.
    pub fn cell_of(&self, p: Vec2) -> Option<(usize, usize)> {
        let q = (p - self.origin) / self.cell;
        (q.x >= 0.0 && q.y >= 0.0 && (q.x as usize) < self.nx && (q.y as usize) < self.ny)
            .then_some((q.x as usize, q.y as usize))
    }

    pub fn centre(&self, ix: usize, iy: usize) -> Vec2 {
        self.origin + Vec2::new((ix as f32 + 0.5) * self.cell, (iy as f32 + 0.5) * self.cell)
    }

    /// Distance from the centre of cell (ix, iy) to the nearest obstacle, capped.
    pub fn clearance(&mut self, ix: usize, iy: usize) -> f32 {
        let i = iy * self.nx + ix;
        let c = self.cache[i];
        if !c.is_nan() {
            return c;
        }
        let p = self.centre(ix, iy);
        let bucket = &self.buckets[(iy / BUCKET) * self.bx + ix / BUCKET];
        let mut best = self.cap;
        for &b in bucket {
            let body = &self.world.bodies[b as usize];
            if p.distance(body.centre) - body.radius >= best {
                continue;
            }
            best = best.min(body.point_distance(p));
        }
        self.cache[i] = best;
        best
    }

    fn neighbours(&self, ix: usize, iy: usize) -> impl Iterator<Item = (usize, usize, f32)> + use<W> {
        const D: f32 = std::f32::consts::SQRT_2;
        let (nx, ny) = (self.nx as isize, self.ny as isize);
        let (x, y) = (ix as isize, iy as isize);
        [(1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0), (1, 1, D), (1, -1, D), (-1, 1, D), (-1, -1, D)]
            .into_iter()
            .filter_map(move |(dx, dy, w)| {
                let (a, b) = (x + dx, y + dy);
                (a >= 0 && b >= 0 && a < nx && b < ny).then_some((a as usize, b as usize, w))
            })
    }

    /// Shortest 8-connected path between the cells of `start` and `goal` through cells whose
    /// clearance is at least `inflation` (the occupancy grid inflated by that radius), by A*
    /// with the octile heuristic. None when either end is outside the grid or blocked, or
    /// no path exists.
    pub fn astar(&mut self, start: Vec2, goal: Vec2, inflation: f32) -> Option<GridPath> {
        let s = self.cell_of(start)?;
        let g = self.cell_of(goal)?;
        if self.clearance(s.0, s.1) < inflation || self.clearance(g.0, g.1) < inflation {
            return None;
        }
        let n = self.nx * self.ny;
        let idx = |c: (usize, usize)| c.1 * self.nx + c.0;
        let mut cost = vec![f32::INFINITY; n];
        let mut parent = vec![u32::MAX; n];
        let mut closed = vec![false; n];
        let octile = |a: (usize, usize)| {
            let dx = (a.0 as f32 - g.0 as f32).abs();
            let dy = (a.1 as f32 - g.1 as f32).abs();
            dx.max(dy) + (std::f32::consts::SQRT_2 - 1.0) * dx.min(dy)
        };
        let mut open = BinaryHeap::new();
        cost[idx(s)] = 0.0;
        open.push(Reverse((octile(s).to_bits(), idx(s) as u32)));
        while let Some(Reverse((_, i))) = open.pop() {
            let i = i as usize;
            if closed[i] {
                continue;
            }
            closed[i] = true;
            let c = (i % self.nx, i / self.nx);
            if c == g {
                let mut cells = vec![c];
                let mut j = i;
                while parent[j] != u32::MAX {
                    j = parent[j] as usize;
                    cells.push((j % self.nx, j / self.nx));
                }
                cells.reverse();
                let points: Vec<Vec2> = cells.iter().map(|&(x, y)| self.centre(x, y)).collect();
                return Some(GridPath { points, length: cost[i] * self.cell });
            }
            for (x, y, w) in self.neighbours(c.0, c.1) {
                let j = y * self.nx + x;
                if closed[j] {
                    continue;
                }
                let nc = cost[i] + w;
                if nc < cost[j] && self.clearance(x, y) >= inflation {
                    cost[j] = nc;
                    parent[j] = i as u32;
                    open.push(Reverse(((nc + octile((x, y))).to_bits(), j as u32)));
                }
            }
        }
        None
    }

    /// The widest path between `start` and `goal`: the largest clearance `c` such that some
    /// 8-connected path of cells with clearance >= c joins them (its narrowest opening is
    /// about `2 c` wide). Cells within `ignore` of either end count as wide open, so that
    /// the tightness of the start itself is not taken for the exit. Cells below `floor` are
    /// never entered. None when no path with clearance >= floor exists.
    pub fn widest_path(&mut self, start: Vec2, goal: Vec2, ignore: f32, floor: f32) -> Option<(f32, Vec2)> {
        let s = self.cell_of(start)?;
        let g = self.cell_of(goal)?;
        let n = self.nx * self.ny;
        let mut best = vec![0u32; n]; // f32 bits; all values are >= 0
        // The cell that set each cell's bottleneck, to point at the narrowest opening.
        let mut pinch = vec![u32::MAX; n];
        let mut done = vec![false; n];
        let cap = self.cap;
        let value = |grid: &mut Self, x: usize, y: usize| {
            let p = grid.centre(x, y);
            if p.distance(start) <= ignore || p.distance(goal) <= ignore { cap } else { grid.clearance(x, y) }
        };
        let mut heap = BinaryHeap::new();
        let v0 = value(self, s.0, s.1);
        if v0 < floor {
            return None;
        }
        let si = s.1 * self.nx + s.0;
        best[si] = v0.to_bits();
        pinch[si] = si as u32;
        heap.push((v0.to_bits(), si as u32));
        while let Some((bits, i)) = heap.pop() {
            let i = i as usize;
            if done[i] {
                continue;
            }
            done[i] = true;
            let c = (i % self.nx, i / self.nx);
            if c == g {
                let p = pinch[i] as usize;
                return Some((f32::from_bits(bits), self.centre(p % self.nx, p / self.nx)));
            }
            for (x, y, _) in self.neighbours(c.0, c.1) {
                let j = y * self.nx + x;
                if done[j] {
                    continue;
                }
                let v = value(self, x, y);
                if v < floor {
                    continue;
                }
                let here = f32::from_bits(bits);
                let b = here.min(v).to_bits();
                if b > best[j] {
                    best[j] = b;
                    pinch[j] = if v < here { j as u32 } else { pinch[i] };
                    heap.push((b, j as u32));
                }
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::Obstacle;

    #[test]
    fn clearance_astar_and_widest_path_in_a_slot() {
        // Two walls with a 0.4 m gap at x = 0 between y = -0.2 and y = 0.2; a wall across
        // at y = 0 from x = -2 to x = -0.3 and from x = 0.3 to x = 2 (the gap is 0.6 m there).
        let world = World::new(vec![
            Obstacle::rect(Vec2::new(-1.15, 0.0), Vec2::new(0.85, 0.05), 0.0),
            Obstacle::rect(Vec2::new(1.15, 0.0), Vec2::new(0.85, 0.05), 0.0),
        ])
        .unwrap();
        let mut grid = ClearanceGrid::new(&world, Vec2::new(-2.0, -2.0), Vec2::new(2.0, 2.0), 0.02, 1.0);
        let (ix, iy) = grid.cell_of(Vec2::new(0.01, 0.01)).unwrap();
        assert!((grid.clearance(ix, iy) - 0.29).abs() < 1e-4, "{}", grid.clearance(ix, iy));
        // Through the 0.6 m gap: the widest path's bottleneck is ~0.3 (half the gap).
        let (w, at) = grid.widest_path(Vec2::new(0.0, -1.0), Vec2::new(0.0, 1.0), 0.1, 0.0).unwrap();
        assert!((w - 0.3).abs() < 0.015, "{w}");
        assert!(at.x.abs() < 0.03 && at.y.abs() < 0.07, "the pinch is in the gap: {at:?}");
        // A* with inflation 0.25 goes straight through; with 0.35 there is a way round the
        // walls' ends (x = +-2 is the grid edge, walls end at 2.0): none.
        let p = grid.astar(Vec2::new(0.0, -1.0), Vec2::new(0.0, 1.0), 0.25).unwrap();
        assert!((p.length - 2.0).abs() < 0.05, "{}", p.length);
        assert!(grid.astar(Vec2::new(0.0, -1.0), Vec2::new(0.0, 1.0), 0.35).is_none());
        // Every cell of the path keeps the inflation radius.
        for q in &p.points {
            let (x, y) = grid.cell_of(*q).unwrap();
            assert!(grid.clearance(x, y) >= 0.25);
        }
    }
}
