//! What the evaluator runs: a [`Method`] chooses one action index per step. Map-based
//! baselines plan once per episode from the map ([`Method::begin`]) and then follow; a
//! learned policy (issue #7) ignores the map and acts on the observation alone. Both run
//! in the same simulator under the same success rules.

use escape_sim::grid::ClearanceGrid;
use escape_sim::planning::controller::{Tracker, TrackerConfig};
use escape_sim::planning::guide::{Guide, GuideConfig};
use escape_sim::planning::rrt::{RrtConfig, plan_rrt};
use escape_sim::planning::{Path, plan_astar};
use escape_sim::{Env, Observation, Pose, World};
use glam::Vec2;
use std::sync::Arc;

/// What a method knows at the start of an episode. The learned policy must use none of it.
pub struct EpisodeContext<'a> {
    pub world: &'a Arc<World>,
    pub bounds: (Vec2, Vec2),
    pub start: Pose,
    pub target: Pose,
    pub seed: u64,
}

/// A way of choosing actions, evaluated episode by episode.
pub trait Method: Send {
    /// Its column name in the tables.
    fn name(&self) -> String;
    /// Called before the first step. Planners plan and return Some(whether a path was
    /// found); methods without a planning stage return None.
    fn begin(&mut self, ctx: &EpisodeContext<'_>) -> Option<bool>;
    /// The action index for this step.
    fn act(&mut self, env: &Env, observation: &Observation) -> usize;
    /// Whether the simulator stops each action at its last safe sub-step (the masked
    /// methods) or runs it for the whole interval (the map-based baselines, which do not
    /// see the lidar mask and answer for their own collisions).
    fn enforce_mask(&self) -> bool;
    /// The velocity command a real base gets for `action` (`--base hold` / `accel`), given
    /// the safe commands of the robot's state ([`escape_sim::SafeCommands`], what `escape
    /// serve` answers from): for the masked methods the action's safe command; the others
    /// are never given one and drive the action itself.
    fn command(&mut self, _env: &Env, action: usize, safe: &escape_sim::SafeCommands) -> escape_sim::Action {
        safe.command(action).0
    }
    /// The planned path, for logs and pictures.
    fn planned_path(&self) -> Option<&Path> {
        None
    }
}

/// Which planner a baseline uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Planner {
    /// "ROS Navigation"-style: A* on the inflated grid.
    Astar,
    /// "FastBKRRT"-style: bidirectional RRT with path shortening.
    Rrt,
}

/// A rule-based baseline: a planner on the inflated map plus the DWA-style tracker.
pub struct Baseline {
    pub planner: Planner,
    /// Inflation radius, metres.
    pub inflation: f32,
    /// Grid cell, metres.
    pub cell: f32,
    pub tracker_config: TrackerConfig,
    pub rrt_config: RrtConfig,
    tracker: Option<Tracker>,
    grid: Option<ClearanceGrid<Arc<World>>>,
}

impl Baseline {
    pub fn new(planner: Planner, inflation: f32) -> Self {
        Self {
            planner,
            inflation,
            cell: 0.02,
            tracker_config: TrackerConfig::default(),
            rrt_config: RrtConfig::default(),
            tracker: None,
            grid: None,
        }
    }

    /// Parses `ros-nav@0.20` or `rrt@0.23` (radius in metres).
    pub fn parse(s: &str) -> Option<Self> {
        let (kind, radius) = s.split_once('@')?;
        let r: f32 = radius.parse().ok().filter(|r: &f32| r.is_finite() && *r > 0.0 && *r < 2.0)?;
        match kind {
            "ros-nav" => Some(Self::new(Planner::Astar, r)),
            "rrt" => Some(Self::new(Planner::Rrt, r)),
            _ => None,
        }
    }

    /// The paper's eight baselines: both planners at 0.18, 0.20, 0.23 and 0.25 m.
    pub fn paper_set() -> Vec<String> {
        let mut v = Vec::new();
        for kind in ["ros-nav", "rrt"] {
            for r in ["0.18", "0.20", "0.23", "0.25"] {
                v.push(format!("{kind}@{r}"));
            }
        }
        v
    }
}

impl Method for Baseline {
    fn name(&self) -> String {
        let kind = match self.planner {
            Planner::Astar => "ros-nav",
            Planner::Rrt => "rrt",
        };
        format!("{kind}@{:.2}", self.inflation)
    }

    fn begin(&mut self, ctx: &EpisodeContext<'_>) -> Option<bool> {
        let (s, g) = (ctx.start.position(), ctx.target.position());
        let path = match self.planner {
            Planner::Astar => plan_astar(ctx.world, ctx.bounds, s, g, self.inflation, self.cell),
            Planner::Rrt => {
                let mut grid = ClearanceGrid::new(
                    &**ctx.world,
                    ctx.bounds.0,
                    ctx.bounds.1,
                    self.cell,
                    self.inflation + 0.05,
                );
                plan_rrt(&mut grid, ctx.bounds, s, g, self.inflation, &self.rrt_config, ctx.seed)
            }
        };
        self.grid = Some(ClearanceGrid::new(
            Arc::clone(ctx.world),
            ctx.bounds.0,
            ctx.bounds.1,
            self.cell,
            self.inflation + 0.05,
        ));
        let found = path.is_some();
        self.tracker = path.map(|p| Tracker::new(p, ctx.target, self.inflation, self.tracker_config));
        Some(found)
    }

    fn act(&mut self, env: &Env, _observation: &Observation) -> usize {
        match (&mut self.tracker, &mut self.grid) {
            (Some(t), Some(g)) => t.act(&env.pose(), &env.spec().actions, g),
            _ => 0,
        }
    }

    fn enforce_mask(&self) -> bool {
        false
    }

    fn planned_path(&self) -> Option<&Path> {
        self.tracker.as_ref().map(|t| t.path())
    }
}

/// The hybrid training guide run alone ([`escape_sim::planning::guide::Guide`]): the
/// teacher the policy learns beside, here measured like a baseline. It knows the map; where
/// it has no path the episode is a planning failure, and where it declines a step (the mask
/// would cut its action short) it takes the first action the mask lets run in full. It runs
/// under the mask, as in "Ours" training: an action stops at its last safe sub-step, and a
/// robot no action can move is stuck.
pub struct GuideMethod {
    pub config: GuideConfig,
    guide: Option<Guide>,
}

impl GuideMethod {
    pub fn new(config: GuideConfig) -> Self {
        Self { config, guide: None }
    }
}

impl Method for GuideMethod {
    fn name(&self) -> String {
        "guide".into()
    }

    fn begin(&mut self, ctx: &EpisodeContext<'_>) -> Option<bool> {
        let g = Guide::plan(ctx.world, ctx.bounds, &ctx.start, &ctx.target, &self.config);
        let found = g.has_path();
        self.guide = Some(g);
        Some(found)
    }

    fn act(&mut self, env: &Env, observation: &Observation) -> usize {
        let mask = &observation.mask;
        self.guide
            .as_mut()
            .and_then(|g| g.act(&env.pose(), &env.spec().actions, mask))
            .or_else(|| mask.iter().position(|&m| m >= 1.0))
            .unwrap_or(0)
    }

    fn enforce_mask(&self) -> bool {
        true
    }

    fn planned_path(&self) -> Option<&Path> {
        self.guide.as_ref().and_then(|g| g.path())
    }
}

/// Expands `escape eval --methods` names: `baselines` is the paper's eight, `guide` and
/// every `ros-nav@R` / `rrt@R` stand for themselves; anything else is refused by name.
pub fn expand_names(names: &[String]) -> Result<Vec<String>, String> {
    let mut out = Vec::new();
    for m in names {
        let m = m.trim();
        if m == "baselines" {
            out.extend(Baseline::paper_set());
        } else if m == "guide" || Baseline::parse(m).is_some() {
            out.push(m.to_string());
        } else {
            return Err(format!(
                "unknown method {m:?}: use ros-nav@R, rrt@R (R in metres, e.g. ros-nav@0.20), baselines or guide"
            ));
        }
    }
    Ok(out)
}
