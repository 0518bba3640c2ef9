//! Random cluttered rooms for tests and benchmarks. This is not the scenario generator
//! (which builds dead zones with a guaranteed escape, `escape scenarios`): it only scatters
//! obstacles in a walled room so that the simulator can be exercised and timed.

use crate::geometry::Pose;
use crate::robot::Footprint;
use crate::world::{Obstacle, World};
use glam::Vec2;
use rand::Rng;

/// How to scatter the clutter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clutter {
    /// Half the room's inner size, metres.
    pub half_size: Vec2,
    pub boxes: usize,
    pub discs: usize,
    /// Box half extents are drawn from this range, metres.
    pub box_half: (f32, f32),
    /// Disc radii are drawn from this range, metres.
    pub disc_radius: (f32, f32),
}

impl Default for Clutter {
    /// A 6 m x 6 m room with 40 boxes and 10 chair-leg discs: the benchmark world.
    fn default() -> Self {
        Self {
            half_size: Vec2::splat(3.0),
            boxes: 40,
            discs: 10,
            box_half: (0.05, 0.3),
            disc_radius: (0.015, 0.04),
        }
    }
}

/// The four walls (0.1 m thick) around the room `[-h.x, h.x] x [-h.y, h.y]`.
pub fn walls(h: Vec2) -> Vec<Obstacle> {
    let t = 0.05;
    vec![
        Obstacle::rect(Vec2::new(h.x + t, 0.0), Vec2::new(t, h.y + 2.0 * t), 0.0),
        Obstacle::rect(Vec2::new(-h.x - t, 0.0), Vec2::new(t, h.y + 2.0 * t), 0.0),
        Obstacle::rect(Vec2::new(0.0, h.y + t), Vec2::new(h.x + 2.0 * t, t), 0.0),
        Obstacle::rect(Vec2::new(0.0, -h.y - t), Vec2::new(h.x + 2.0 * t, t), 0.0),
    ]
}

/// The four walls (0.1 m thick) around the box `[lo, hi]`.
pub fn walls_around(lo: Vec2, hi: Vec2) -> Vec<Obstacle> {
    let centre = 0.5 * (lo + hi);
    walls(0.5 * (hi - lo))
        .into_iter()
        .map(|w| match w {
            Obstacle::Box { center, half_extents, angle } => {
                Obstacle::Box { center: (Vec2::from(center) + centre).into(), half_extents, angle }
            }
            other => other,
        })
        .collect()
}

/// `(lo, hi)` grown to take in every obstacle of `world` (discs by their radius, the
/// others by their outline).
pub fn grow_to_obstacles(world: &World, mut lo: Vec2, mut hi: Vec2) -> (Vec2, Vec2) {
    for o in world.obstacles() {
        match o {
            Obstacle::Disc { center, radius } => {
                lo = lo.min(Vec2::from(*center) - Vec2::splat(*radius));
                hi = hi.max(Vec2::from(*center) + Vec2::splat(*radius));
            }
            _ => {
                for v in o.outline().unwrap_or_default() {
                    lo = lo.min(v);
                    hi = hi.max(v);
                }
            }
        }
    }
    (lo, hi)
}

impl Clutter {
    /// A walled room with the clutter scattered uniformly (obstacles may overlap).
    #[expect(clippy::expect_used, reason = "the generator builds valid obstacles only")]
    pub fn world<R: Rng + ?Sized>(&self, rng: &mut R) -> World {
        let h = self.half_size;
        let mut obstacles = walls(h);
        let at = |rng: &mut R| Vec2::new(rng.random_range(-h.x..h.x), rng.random_range(-h.y..h.y));
        for _ in 0..self.boxes {
            let c = at(rng);
            let he = Vec2::new(
                rng.random_range(self.box_half.0..=self.box_half.1),
                rng.random_range(self.box_half.0..=self.box_half.1),
            );
            obstacles.push(Obstacle::rect(
                c,
                he,
                rng.random_range(-std::f32::consts::PI..std::f32::consts::PI),
            ));
        }
        for _ in 0..self.discs {
            let c = at(rng);
            obstacles.push(Obstacle::disc(c, rng.random_range(self.disc_radius.0..=self.disc_radius.1)));
        }
        World::new(obstacles).expect("generated obstacles are valid")
    }

    /// A random collision-free pose in the room, or None after `tries` failed draws.
    pub fn free_pose<R: Rng + ?Sized>(
        &self,
        world: &World,
        footprint: &Footprint,
        rng: &mut R,
        tries: usize,
    ) -> Option<Pose> {
        let h = self.half_size - Vec2::splat(footprint.inscribed_radius());
        (0..tries).find_map(|_| {
            let p = Pose::new(
                rng.random_range(-h.x..h.x),
                rng.random_range(-h.y..h.y),
                rng.random_range(-std::f32::consts::PI..std::f32::consts::PI),
            );
            (!world.collides(footprint, &p)).then_some(p)
        })
    }
}
