//! Episode logs in MCAP, written with the Foxglove SDK so that Foxglove opens them natively:
//!
//! | topic | schema | what |
//! |---|---|---|
//! | `/scan` | `foxglove.LaserScan` | the lidar, frame `base_link`, beam 0 along x |
//! | `/tf` | `foxglove.FrameTransform` | `map` -> `base_link`, the robot's pose |
//! | `/scene` | `foxglove.SceneUpdate` | obstacles, target footprint, planned path (frame `map`) and the robot footprint (frame `base_link`, frame-locked) |
//! | `/reward` | JSON `escape.Reward` | `time`, `distance`, `iou`, `terminal`, `total` |
//! | `/action` | JSON `escape.Action` | `index`, `w`, `v` |
//! | `/mask` | JSON `escape.Mask` | `values` (42 fractions), `valid` |
//! | `/episode` | JSON `escape.Episode` | at each episode's end: index, scenario, category, outcome, steps, path length |
//!
//! Log time is simulated time: step k of an episode at k * dt; in a file with several
//! episodes, each starts 10 s after the previous one's end.

use crate::run::EpisodeTrace;
use escape_sim::scenario::Scenario;
use escape_sim::world::Obstacle;
use escape_sim::{ActionSet, Footprint, Pose, SimConfig};
use foxglove::messages::{
    Color, CubePrimitive, CylinderPrimitive, FrameTransform, LaserScan, LinePrimitive, Point3,
    Pose as FgPose, Quaternion, SceneEntity, SceneUpdate, Timestamp, Vector3,
};
use foxglove::{Context, PartialMetadata, Schema};
use std::path::Path;

/// Writing a log failed.
#[derive(Debug, thiserror::Error)]
#[error("MCAP log {path}: {problem}")]
pub struct LogError {
    pub path: String,
    pub problem: String,
}

fn quat(theta: f64) -> Quaternion {
    Quaternion { x: 0.0, y: 0.0, z: (0.5 * theta).sin(), w: (0.5 * theta).cos() }
}

fn fg_pose(x: f64, y: f64, theta: f64) -> FgPose {
    FgPose { position: Some(Vector3 { x, y, z: 0.0 }), orientation: Some(quat(theta)) }
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Option<Color> {
    Some(Color { r, g, b, a })
}

fn stamp(nanos: u64) -> Timestamp {
    Timestamp::new((nanos / 1_000_000_000) as u32, (nanos % 1_000_000_000) as u32)
}

fn json_schema(name: &str, properties: &str) -> Schema {
    let text = format!(r#"{{"title":"{name}","type":"object","properties":{{{properties}}}}}"#);
    Schema::new(name, "jsonschema", text.into_bytes())
}

/// The footprint at `pose` as Foxglove draws it: a rectangle as a cube, a circle as a
/// cylinder, a polygon as a line loop (all posed at `pose`, so a reader takes it from the
/// primitive).
fn footprint_entity(
    f: &Footprint,
    id: &str,
    frame: &str,
    pose: FgPose,
    c: Option<Color>,
    t: Timestamp,
) -> SceneEntity {
    let mut e = SceneEntity {
        timestamp: Some(t),
        frame_id: frame.into(),
        id: id.into(),
        frame_locked: frame == "base_link",
        ..Default::default()
    };
    match f.shape() {
        escape_sim::robot::FootprintShape::Rectangle { half_extents: h } => e.cubes.push(CubePrimitive {
            pose: Some(pose),
            size: Some(Vector3 { x: 2.0 * h.x as f64, y: 2.0 * h.y as f64, z: 0.1 }),
            color: c,
        }),
        escape_sim::robot::FootprintShape::Circle { radius } => e.cylinders.push(CylinderPrimitive {
            pose: Some(pose),
            size: Some(Vector3 { x: 2.0 * *radius as f64, y: 2.0 * *radius as f64, z: 0.1 }),
            bottom_scale: 1.0,
            top_scale: 1.0,
            color: c,
        }),
        escape_sim::robot::FootprintShape::Polygon { points } => e.lines.push(LinePrimitive {
            r#type: 1, // line loop
            pose: Some(pose),
            thickness: 0.02,
            scale_invariant: false,
            points: points.iter().map(|p| Point3 { x: p.x as f64, y: p.y as f64, z: 0.05 }).collect(),
            color: c,
            colors: vec![],
            indices: vec![],
        }),
    }
    e
}

/// The static part of the scene: obstacles, the target and the planned path.
fn scene(
    scenario: &Scenario,
    target: &Pose,
    path: Option<&[glam::Vec2]>,
    f: &Footprint,
    t: Timestamp,
) -> SceneUpdate {
    let mut cubes = Vec::new();
    let mut cylinders = Vec::new();
    let mut lines = Vec::new();
    let dark = color(0.15, 0.15, 0.15, 1.0);
    for o in &scenario.obstacles {
        match o {
            Obstacle::Box { center, half_extents, angle } => cubes.push(CubePrimitive {
                pose: Some(fg_pose(center[0] as f64, center[1] as f64, *angle as f64)),
                size: Some(Vector3 {
                    x: 2.0 * half_extents[0] as f64,
                    y: 2.0 * half_extents[1] as f64,
                    z: 0.3,
                }),
                color: dark,
            }),
            Obstacle::Disc { center, radius } => cylinders.push(CylinderPrimitive {
                pose: Some(fg_pose(center[0] as f64, center[1] as f64, 0.0)),
                size: Some(Vector3 { x: 2.0 * *radius as f64, y: 2.0 * *radius as f64, z: 0.3 }),
                bottom_scale: 1.0,
                top_scale: 1.0,
                color: dark,
            }),
            Obstacle::Polygon { .. } => {
                let pts = o.outline().unwrap_or_default();
                lines.push(LinePrimitive {
                    r#type: 1, // line loop
                    pose: Some(fg_pose(0.0, 0.0, 0.0)),
                    thickness: 0.02,
                    scale_invariant: false,
                    points: pts.iter().map(|p| Point3 { x: p.x as f64, y: p.y as f64, z: 0.0 }).collect(),
                    color: dark,
                    colors: vec![],
                    indices: vec![],
                })
            }
        }
    }
    let mut entities = vec![
        SceneEntity {
            timestamp: Some(t),
            frame_id: "map".into(),
            id: "obstacles".into(),
            cubes,
            cylinders,
            lines,
            ..Default::default()
        },
        footprint_entity(
            f,
            "target",
            "map",
            fg_pose(target.x as f64, target.y as f64, target.theta as f64),
            color(0.1, 0.3, 0.9, 0.5),
            t,
        ),
        footprint_entity(f, "robot", "base_link", fg_pose(0.0, 0.0, 0.0), color(0.9, 0.2, 0.1, 0.6), t),
    ];
    if let Some(path) = path {
        entities.push(SceneEntity {
            timestamp: Some(t),
            frame_id: "map".into(),
            id: "planned_path".into(),
            lines: vec![LinePrimitive {
                r#type: 0, // line strip
                pose: Some(fg_pose(0.0, 0.0, 0.0)),
                thickness: 0.02,
                scale_invariant: false,
                points: path.iter().map(|p| Point3 { x: p.x as f64, y: p.y as f64, z: 0.02 }).collect(),
                color: color(0.1, 0.7, 0.2, 1.0),
                colors: vec![],
                indices: vec![],
            }],
            ..Default::default()
        });
    }
    SceneUpdate { deletions: vec![], entities }
}

/// Writes `traces` (episodes of scenarios in `test`, run under `config`: it gives dt, the
/// actions and the lidar geometry) to one MCAP file at `path`.
pub fn write_episodes(
    path: &Path,
    test: &[Scenario],
    traces: &[EpisodeTrace],
    footprint: &Footprint,
    config: &SimConfig,
) -> Result<(), LogError> {
    let err = |problem: String| LogError { path: path.display().to_string(), problem };
    // Written beside `path` and renamed over it once closed and fsynced (as every file of
    // the project, `escape_sim::files`): a reader never opens half an episode log.
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.tmp{}", std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    let ctx = Context::new();
    let writer = ctx.mcap_writer().create_new_buffered_file(&tmp).map_err(|e| err(e.to_string()))?;
    let scan_ch = ctx.channel_builder("/scan").build::<LaserScan>();
    let tf_ch = ctx.channel_builder("/tf").build::<FrameTransform>();
    let scene_ch = ctx.channel_builder("/scene").build::<SceneUpdate>();
    let raw = |topic: &str, schema: Schema| {
        ctx.channel_builder(topic)
            .message_encoding("json")
            .schema(schema)
            .build_raw()
            .map_err(|e| err(e.to_string()))
    };
    let reward_ch = raw(
        "/reward",
        json_schema(
            "escape.Reward",
            r#""time":{"type":"number"},"distance":{"type":"number"},"iou":{"type":"number"},"terminal":{"type":"number"},"total":{"type":"number"}"#,
        ),
    )?;
    let action_ch = raw(
        "/action",
        json_schema(
            "escape.Action",
            r#""index":{"type":"integer"},"w":{"type":"number"},"v":{"type":"number"}"#,
        ),
    )?;
    let mask_ch = raw(
        "/mask",
        json_schema(
            "escape.Mask",
            r#""values":{"type":"array","items":{"type":"number"}},"valid":{"type":"integer"}"#,
        ),
    )?;
    let episode_ch = raw(
        "/episode",
        json_schema(
            "escape.Episode",
            r#""episode":{"type":"integer"},"scenario":{"type":"string"},"category":{"type":"string"},"outcome":{"type":"string"},"steps":{"type":"integer"},"path_length":{"type":"number"}"#,
        ),
    )?;

    let actions = ActionSet::new(&config.robot, &config.actions);
    let dt_ns = (config.actions.dt as f64 * 1e9) as u64;
    let n = config.lidar.beams.max(1) as f64;
    let end_angle = std::f64::consts::TAU * (n - 1.0) / n;
    let mut base: u64 = 0;
    for tr in traces {
        let scenario =
            test.get(tr.result.scenario).ok_or_else(|| err(format!("no scenario {}", tr.result.scenario)))?;
        let log = |k: u64| PartialMetadata { log_time: Some(base + k * dt_ns) };
        let t0 = stamp(base);
        scene_ch.log_with_time(&scene(scenario, &tr.target, tr.planned_path.as_deref(), footprint, t0), base);
        let emit = |k: u64, pose: &Pose, ranges: &[f32], mask: &[f32]| {
            let t = base + k * dt_ns;
            tf_ch.log_with_time(
                &FrameTransform {
                    timestamp: Some(stamp(t)),
                    parent_frame_id: "map".into(),
                    child_frame_id: "base_link".into(),
                    translation: Some(Vector3 { x: pose.x as f64, y: pose.y as f64, z: 0.0 }),
                    rotation: Some(quat(pose.theta as f64)),
                },
                t,
            );
            scan_ch.log_with_time(
                &LaserScan {
                    timestamp: Some(stamp(t)),
                    frame_id: "base_link".into(),
                    pose: Some(fg_pose(0.0, 0.0, 0.0)),
                    start_angle: 0.0,
                    end_angle,
                    ranges: ranges.iter().map(|&r| r as f64).collect(),
                    intensities: vec![],
                },
                t,
            );
            let valid = mask.iter().filter(|&&m| m > 0.0).count();
            let m = serde_json::json!({ "values": mask, "valid": valid });
            mask_ch.log_with_meta(m.to_string().as_bytes(), log(k));
        };
        emit(0, &tr.start, &tr.ranges0, &tr.mask0);
        for (i, s) in tr.steps.iter().enumerate() {
            let k = i as u64 + 1;
            let a = actions.get(s.action).unwrap_or(escape_sim::Action { w: 0.0, v: 0.0 });
            let act = serde_json::json!({ "index": s.action, "w": a.w, "v": a.v });
            action_ch.log_with_meta(act.to_string().as_bytes(), log(k));
            let r = &s.reward;
            let rew = serde_json::json!({ "time": r.time, "distance": r.distance, "iou": r.iou, "terminal": r.terminal, "total": r.total() });
            reward_ch.log_with_meta(rew.to_string().as_bytes(), log(k));
            emit(k, &s.pose, &s.ranges, &s.mask);
        }
        let steps = tr.steps.len() as u64;
        let ep = serde_json::json!({
            "episode": tr.result.episode,
            "scenario": tr.scenario_name,
            "category": tr.result.category,
            "outcome": tr.result.outcome.map_or("no_path", |o| o.as_str()),
            "steps": tr.result.steps,
            "path_length": tr.result.path_length,
        });
        episode_ch.log_with_meta(ep.to_string().as_bytes(), log(steps));
        base += (steps + 20) * dt_ns;
    }
    writer.close().map_err(|e| err(e.to_string()))?;
    let finish = || -> std::io::Result<()> {
        std::fs::File::open(&tmp)?.sync_all()?;
        std::fs::rename(&tmp, path)
    };
    finish().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        err(e.to_string())
    })
}

/// One episode read back from a log: the robot's poses (from `/tf`) and the target (from the
/// `/scene` target entity).
#[derive(Debug, Clone, PartialEq)]
pub struct LoggedEpisode {
    pub poses: Vec<Pose>,
    pub target: Option<Pose>,
}

fn yaw(q: &Quaternion) -> f32 {
    (2.0 * (q.w * q.z + q.x * q.y)).atan2(1.0 - 2.0 * (q.y * q.y + q.z * q.z)) as f32
}

/// Reads the episodes of a log written by [`write_episodes`], in order.
pub fn read_episodes(path: &Path) -> Result<Vec<LoggedEpisode>, LogError> {
    use foxglove::Decode;
    let err = |problem: String| LogError { path: path.display().to_string(), problem };
    let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
    let mut episodes = Vec::new();
    let mut current = LoggedEpisode { poses: Vec::new(), target: None };
    for message in mcap::MessageStream::new(&bytes).map_err(|e| err(e.to_string()))? {
        let message = message.map_err(|e| err(e.to_string()))?;
        match message.channel.topic.as_str() {
            "/tf" => {
                let tf = FrameTransform::decode(&message.data[..]).map_err(|e| err(format!("/tf: {e}")))?;
                let (t, r) = (tf.translation.unwrap_or_default(), tf.rotation.unwrap_or_default());
                current.poses.push(Pose::new(t.x as f32, t.y as f32, yaw(&r)));
            }
            "/scene" => {
                let scene =
                    SceneUpdate::decode(&message.data[..]).map_err(|e| err(format!("/scene: {e}")))?;
                for e in scene.entities.iter().filter(|e| e.id == "target") {
                    let pose = e
                        .cubes
                        .first()
                        .and_then(|c| c.pose)
                        .or_else(|| e.cylinders.first().and_then(|c| c.pose))
                        .or_else(|| e.lines.first().and_then(|l| l.pose));
                    if let Some(p) = pose {
                        let (t, r) = (p.position.unwrap_or_default(), p.orientation.unwrap_or_default());
                        current.target = Some(Pose::new(t.x as f32, t.y as f32, yaw(&r)));
                    }
                }
            }
            "/episode" => episodes
                .push(std::mem::replace(&mut current, LoggedEpisode { poses: Vec::new(), target: None })),
            _ => {}
        }
    }
    if !current.poses.is_empty() {
        episodes.push(current);
    }
    Ok(episodes)
}
