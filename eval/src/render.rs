//! Pictures of scenarios (and, later, of trajectories over them) as PNG, drawn with
//! tiny-skia: obstacles black, the generator's walk as grey footprints, the start footprint
//! red and the target footprint blue, a 1 m grid, and an optional trajectory as footprints
//! graded from red to blue (as the paper's figures draw them).

use anyhow::{Context, Result};
use escape_sim::scenario::Scenario;
use escape_sim::world::Obstacle;
use escape_sim::{Footprint, Pose};
use glam::Vec2;
use std::path::Path;
use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Stroke, Transform};

/// Pixels per metre.
const SCALE: f32 = 100.0;

struct Canvas {
    pixmap: Pixmap,
    min: Vec2,
    height: f32,
}

impl Canvas {
    fn px(&self, p: Vec2) -> (f32, f32) {
        ((p.x - self.min.x) * SCALE, self.height - (p.y - self.min.y) * SCALE)
    }

    fn polygon(&mut self, pts: &[Vec2], fill: Option<Color>, stroke: Option<(Color, f32)>) {
        let mut pb = PathBuilder::new();
        for (i, p) in pts.iter().enumerate() {
            let (x, y) = self.px(*p);
            if i == 0 { pb.move_to(x, y) } else { pb.line_to(x, y) }
        }
        pb.close();
        let Some(path) = pb.finish() else { return };
        let mut paint = Paint { anti_alias: true, ..Paint::default() };
        if let Some(c) = fill {
            paint.set_color(c);
            self.pixmap.fill_path(&path, &paint, FillRule::Winding, Transform::identity(), None);
        }
        if let Some((c, w)) = stroke {
            paint.set_color(c);
            let stroke = Stroke { width: w, ..Stroke::default() };
            self.pixmap.stroke_path(&path, &paint, &stroke, Transform::identity(), None);
        }
    }

    fn disc(&mut self, c: Vec2, r: f32, color: Color) {
        let (x, y) = self.px(c);
        if let Some(path) = PathBuilder::from_circle(x, y, (r * SCALE).max(0.5)) {
            let mut paint = Paint { anti_alias: true, ..Paint::default() };
            paint.set_color(color);
            self.pixmap.fill_path(&path, &paint, FillRule::Winding, Transform::identity(), None);
        }
    }

    fn line(&mut self, a: Vec2, b: Vec2, color: Color, width: f32) {
        let mut pb = PathBuilder::new();
        let (x0, y0) = self.px(a);
        let (x1, y1) = self.px(b);
        pb.move_to(x0, y0);
        pb.line_to(x1, y1);
        if let Some(path) = pb.finish() {
            let mut paint = Paint { anti_alias: true, ..Paint::default() };
            paint.set_color(color);
            self.pixmap.stroke_path(
                &path,
                &paint,
                &Stroke { width, ..Stroke::default() },
                Transform::identity(),
                None,
            );
        }
    }
}

/// Draws `scenario` to a PNG at `out`.
pub fn render(scenario: &Scenario, footprint: &Footprint, out: &Path) -> Result<()> {
    render_episode(scenario, footprint, &[], None, out)
}

/// Draws `scenario` with an episode's `trajectory` (footprints from red to blue) and the
/// planned `path` (green), if any.
pub fn render_episode(
    scenario: &Scenario,
    footprint: &Footprint,
    trajectory: &[Pose],
    path: Option<&[Vec2]>,
    out: &Path,
) -> Result<()> {
    let min = Vec2::from(scenario.bounds.min);
    let max = Vec2::from(scenario.bounds.max);
    let size = (max - min) * SCALE;
    let (w, h) = (size.x.ceil().clamp(16.0, 4000.0) as u32, size.y.ceil().clamp(16.0, 4000.0) as u32);
    let mut pixmap = Pixmap::new(w, h).context("allocating the picture")?;
    pixmap.fill(Color::WHITE);
    let mut c = Canvas { pixmap, min, height: h as f32 };

    // 1 m grid.
    let grid = Color::from_rgba8(225, 225, 225, 255);
    let mut x = min.x.ceil();
    while x <= max.x {
        c.line(Vec2::new(x, min.y), Vec2::new(x, max.y), grid, 1.0);
        x += 1.0;
    }
    let mut y = min.y.ceil();
    while y <= max.y {
        c.line(Vec2::new(min.x, y), Vec2::new(max.x, y), grid, 1.0);
        y += 1.0;
    }

    // The generator's walk, faint.
    let walk_color = Color::from_rgba8(150, 150, 150, 70);
    let mut prev = scenario.start.position();
    for p in scenario.walk_poses() {
        c.polygon(&footprint.corners(&p), None, Some((walk_color, 1.0)));
        c.line(prev, p.position(), Color::from_rgba8(120, 120, 120, 160), 1.5);
        prev = p.position();
    }

    for o in &scenario.obstacles {
        match o {
            Obstacle::Disc { center, radius } => c.disc(Vec2::from(*center), *radius, Color::BLACK),
            _ => {
                if let Some(outline) = o.outline() {
                    c.polygon(&outline, Some(Color::from_rgba8(30, 30, 30, 255)), None);
                }
            }
        }
    }

    // The classifier's narrowest opening, as an orange ring.
    if let (Some(p), Some(w)) = (scenario.measures.exit_at, scenario.measures.exit_width) {
        let (x, y) = c.px(Vec2::from(p));
        if let Some(path) = PathBuilder::from_circle(x, y, 0.5 * w * SCALE) {
            let mut paint = Paint { anti_alias: true, ..Paint::default() };
            paint.set_color(Color::from_rgba8(255, 140, 0, 220));
            c.pixmap.stroke_path(
                &path,
                &paint,
                &Stroke { width: 2.0, ..Stroke::default() },
                Transform::identity(),
                None,
            );
        }
    }

    if let Some(path) = path {
        for w in path.windows(2) {
            c.line(w[0], w[1], Color::from_rgba8(30, 170, 60, 230), 2.0);
        }
    }

    // Trajectory, red to blue.
    let n = trajectory.len().max(2) as f32 - 1.0;
    for (i, p) in trajectory.iter().enumerate() {
        let t = i as f32 / n;
        let color = Color::from_rgba8((220.0 * (1.0 - t)) as u8, 40, (220.0 * t) as u8, 200);
        c.polygon(&footprint.corners(p), None, Some((color, 1.5)));
    }

    let front = footprint.ray_far_exit(&Pose::default(), Vec2::X).unwrap_or(footprint.inscribed_radius());
    let heading = |c: &mut Canvas, p: &Pose, color: Color| {
        let tip = p.transform_point(Vec2::new(front, 0.0));
        c.line(p.position(), tip, color, 2.0);
    };
    let red = Color::from_rgba8(220, 30, 30, 255);
    let blue = Color::from_rgba8(30, 60, 220, 255);
    c.polygon(
        &footprint.corners(&scenario.target),
        Some(Color::from_rgba8(30, 60, 220, 50)),
        Some((blue, 2.5)),
    );
    heading(&mut c, &scenario.target, blue);
    c.polygon(
        &footprint.corners(&scenario.start),
        Some(Color::from_rgba8(220, 30, 30, 50)),
        Some((red, 2.5)),
    );
    heading(&mut c, &scenario.start, red);

    let png = c.pixmap.encode_png().with_context(|| format!("encoding {}", out.display()))?;
    escape_sim::files::write_atomic(out, &png).with_context(|| format!("writing {}", out.display()))
}
