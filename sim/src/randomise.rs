//! Domain randomisation of the robot a training episode runs on (issue #42): each episode
//! draws its lidar model, its mount and its field of view from `[randomise]`, so that the
//! policy trained on them neither freezes under a real lidar's noise nor depends on a
//! lidar at the centre with a full turn of view. Evaluation and serving never randomise:
//! they run the one robot `[robot]` and `[lidar]` describe.
//!
//! A draw changes only what the lidar sees and how the mask reads it; the footprint, the
//! actions and the observation's shape stay those of the config, so one network acts on
//! every variant.

use crate::config::{ConfigError, LidarProfile, SimConfig};
use crate::episode::EnvSpec;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// `[randomise]`: what a training episode may draw besides `[lidar]` as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomiseConfig {
    /// Lidar profiles an episode draws from, uniformly ("ideal", "lds02", "hokuyo",
    /// "custom" for `[lidar]`'s own fields); empty: `[lidar]` only, nothing drawn.
    pub profiles: Vec<LidarProfile>,
    /// The mount's x and y are each drawn uniformly within ± this of `[lidar] mount`,
    /// metres, and kept only where the mount stays on the robot.
    pub mount_xy: f32,
    /// The mount's yaw is drawn within ± this of `[lidar] mount`'s, radians.
    pub mount_yaw: f32,
    /// Fields of view an episode draws from, degrees (empty: `[lidar] fov_deg`).
    pub fov_deg: Vec<f32>,
    /// The share of episodes on a base that ramps to each command at its acceleration
    /// limits and holds it for the interval, acting on the safe commands' mask as `escape
    /// serve` answers (the rest run on the simulator's masked base); 0 = none.
    pub accel: f64,
    /// Such a base's limits are `[robot] max_accel` / `max_decel` times a factor drawn
    /// uniformly from this range (the mask knows them, as a robot's config would).
    pub accel_scale: [f32; 2],
    /// Such a base's latency, seconds, drawn uniformly from this range.
    pub latency: [f32; 2],
}

impl Default for RandomiseConfig {
    fn default() -> Self {
        Self {
            profiles: Vec::new(),
            mount_xy: 0.0,
            mount_yaw: 0.0,
            fov_deg: Vec::new(),
            accel: 0.0,
            accel_scale: [1.0, 1.0],
            latency: [0.0, 0.0],
        }
    }
}

/// The base an episode drew: one that ramps at `limits` and switches commands `latency`
/// seconds into the interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DrawnBase {
    pub limits: crate::base::Limits,
    pub latency: f32,
}

/// What an episode runs on: the simulator and, for some episodes, a ramping base.
#[derive(Clone)]
pub struct Draw {
    pub spec: Arc<EnvSpec>,
    /// None: the simulator's masked base (each action for its safe fraction, at once).
    pub base: Option<DrawnBase>,
}

impl RandomiseConfig {
    /// Nothing to draw: every episode runs `[lidar]` as written.
    pub fn is_off(&self) -> bool {
        self.profiles.is_empty()
            && self.mount_xy == 0.0
            && self.mount_yaw == 0.0
            && self.fov_deg.is_empty()
            && self.accel == 0.0
    }

    pub fn validate(&self, base: &SimConfig) -> Result<(), ConfigError> {
        let bad = |field: &str, problem: String| ConfigError { field: field.into(), problem };
        for (name, v, max) in
            [("randomise.mount_xy", self.mount_xy, 0.5), ("randomise.mount_yaw", self.mount_yaw, 3.2)]
        {
            if !(v.is_finite() && (0.0..=max).contains(&v)) {
                return Err(bad(name, format!("must be in [0, {max}] (got {v})")));
            }
        }
        if !(self.accel.is_finite() && (0.0..=1.0).contains(&self.accel)) {
            return Err(bad("randomise.accel", format!("must be a share in [0, 1] (got {})", self.accel)));
        }
        let [lo, hi] = self.accel_scale;
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi && hi <= 10.0) {
            return Err(bad(
                "randomise.accel_scale",
                format!("must be [low, high] with 0 < low <= high <= 10 (got [{lo}, {hi}])"),
            ));
        }
        let [lo, hi] = self.latency;
        if !(lo.is_finite() && hi.is_finite() && lo >= 0.0 && lo <= hi && hi <= 0.5) {
            return Err(bad(
                "randomise.latency",
                format!("must be [low, high] seconds with 0 <= low <= high <= 0.5 (got [{lo}, {hi}])"),
            ));
        }
        for f in &self.fov_deg {
            if !(f.is_finite() && *f > 0.0 && *f <= 360.0) {
                return Err(bad("randomise.fov_deg", format!("each must be in (0, 360] degrees (got {f})")));
            }
        }
        // Every named variant must be a valid config on its own.
        for p in self.profiles_or_base(base) {
            for fov in self.fovs_or_base(base) {
                let c = self.variant(base, p, fov, [0.0; 3]);
                c.validate()
                    .map_err(|e| bad("randomise", format!("profile {} at {fov} degrees: {e}", p.as_str())))?;
            }
        }
        Ok(())
    }

    fn profiles_or_base(&self, base: &SimConfig) -> Vec<LidarProfile> {
        if self.profiles.is_empty() { vec![base.lidar.profile] } else { self.profiles.clone() }
    }

    fn fovs_or_base(&self, base: &SimConfig) -> Vec<f32> {
        if self.fov_deg.is_empty() { vec![base.lidar.fov_deg] } else { self.fov_deg.clone() }
    }

    /// `base` with the lidar of `profile`, `fov` and the mount moved by `offset`. A named
    /// profile sets the noise fields itself; `custom` keeps `[lidar]`'s.
    fn variant(&self, base: &SimConfig, profile: LidarProfile, fov: f32, offset: [f32; 3]) -> SimConfig {
        let mut c = base.clone();
        if profile != base.lidar.profile {
            c.lidar = c.lidar.with_profile(profile);
        }
        c.lidar.fov_deg = fov;
        for (m, o) in c.lidar.mount.iter_mut().zip(offset) {
            *m += o;
        }
        c
    }
}

/// The simulators an episode draws from: the fixed variants (profile × field of view)
/// built once; a mount drawn per episode builds its own (about a millisecond).
pub struct Variants {
    config: RandomiseConfig,
    base: SimConfig,
    fixed: Vec<(LidarProfile, f32, Arc<EnvSpec>)>,
}

impl Variants {
    pub fn new(base: &SimConfig, config: &RandomiseConfig) -> Result<Self, ConfigError> {
        config.validate(base)?;
        let mut fixed = Vec::new();
        for p in config.profiles_or_base(base) {
            for fov in config.fovs_or_base(base) {
                fixed.push((p, fov, EnvSpec::new(config.variant(base, p, fov, [0.0; 3]))?));
            }
        }
        Ok(Self { config: config.clone(), base: base.clone(), fixed })
    }

    /// Nothing is drawn: every episode runs the config's own simulator.
    pub fn is_off(&self) -> bool {
        self.config.is_off()
    }

    /// How many fixed variants there are (1 when nothing is drawn).
    pub fn len(&self) -> usize {
        self.fixed.len()
    }

    pub fn is_empty(&self) -> bool {
        self.fixed.is_empty()
    }

    /// What the next episode runs on; with nothing to draw, always the same simulator on
    /// the masked base, and `rng` untouched (a run without `[randomise]` draws what it
    /// drew before).
    pub fn draw(&self, rng: &mut ChaCha8Rng) -> Draw {
        if self.config.is_off() {
            return Draw { spec: Arc::clone(&self.fixed[0].2), base: None };
        }
        let c = &self.config;
        let (p, fov, fixed) = &self.fixed[rng.random_range(0..self.fixed.len())];
        let ramping = c.accel > 0.0 && rng.random::<f64>() < c.accel;
        let uniform =
            |rng: &mut ChaCha8Rng, [lo, hi]: [f32; 2]| if hi > lo { rng.random_range(lo..=hi) } else { lo };
        let (scale, latency) =
            if ramping { (uniform(rng, c.accel_scale), uniform(rng, c.latency)) } else { (1.0, 0.0) };
        let (xy, yaw) = (c.mount_xy, c.mount_yaw);
        let mut spec = None;
        if xy != 0.0 || yaw != 0.0 || scale != 1.0 {
            // A few tries at a mount on the robot; the written mount after them.
            for attempt in 0..8 {
                let offset = if (xy != 0.0 || yaw != 0.0) && attempt < 7 {
                    [rng.random_range(-xy..=xy), rng.random_range(-xy..=xy), rng.random_range(-yaw..=yaw)]
                } else {
                    [0.0; 3]
                };
                let mut v = c.variant(&self.base, *p, *fov, offset);
                for a in v.robot.max_accel.iter_mut().chain(v.robot.max_decel.iter_mut()) {
                    *a *= scale;
                }
                if let Ok(s) = EnvSpec::new(v) {
                    spec = Some(s);
                    break;
                }
            }
        }
        let spec = spec.unwrap_or_else(|| Arc::clone(fixed));
        let base = ramping
            .then(|| DrawnBase { limits: crate::base::Limits::from_config(&spec.config.robot), latency });
        Draw { spec, base }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn off_draws_nothing_and_keeps_the_config() {
        let base = SimConfig::default();
        let v = Variants::new(&base, &RandomiseConfig::default()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let before = rng.clone();
        let d = v.draw(&mut rng);
        assert_eq!(d.spec.config, base);
        assert!(d.base.is_none());
        assert_eq!(rng, before, "no draw when nothing is randomised");
    }

    #[test]
    fn draws_every_profile_and_mounts_on_the_robot() {
        let base = SimConfig::default();
        let cfg = RandomiseConfig {
            profiles: vec![LidarProfile::Ideal, LidarProfile::Lds02, LidarProfile::Hokuyo],
            mount_xy: 0.08,
            mount_yaw: 0.3,
            fov_deg: vec![360.0, 240.0],
            ..Default::default()
        };
        let v = Variants::new(&base, &cfg).unwrap();
        assert_eq!(v.len(), 6);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut seen = std::collections::HashSet::new();
        for _ in 0..200 {
            let s = v.draw(&mut rng).spec;
            let l = &s.config.lidar;
            seen.insert((l.profile.as_str(), l.fov_deg as u32));
            assert!(l.mount[0].abs() <= 0.08 && l.mount[1].abs() <= 0.08 && l.mount[2].abs() <= 0.3);
            // The observation's shape is the config's whatever is drawn.
            assert_eq!(s.lidar.beams(), base.lidar.beams);
            assert_eq!(s.actions.len(), EnvSpec::new(base.clone()).unwrap().actions.len());
        }
        assert_eq!(seen.len(), 6, "{seen:?}");
        // The same seed draws the same variants.
        let (mut a, mut b) = (ChaCha8Rng::seed_from_u64(9), ChaCha8Rng::seed_from_u64(9));
        for _ in 0..20 {
            assert_eq!(v.draw(&mut a).spec.config, v.draw(&mut b).spec.config);
        }
    }

    #[test]
    fn some_episodes_ramp_and_the_mask_knows_their_limits() {
        let base = SimConfig::default();
        let cfg = RandomiseConfig {
            accel: 0.5,
            accel_scale: [0.5, 1.5],
            latency: [0.0, 0.15],
            ..Default::default()
        };
        let v = Variants::new(&base, &cfg).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let (mut ramping, n) = (0, 400);
        for _ in 0..n {
            let d = v.draw(&mut rng);
            if let Some(b) = d.base {
                ramping += 1;
                assert!((0.0..=0.15).contains(&b.latency));
                // The base ramps at the limits its simulator's mask sweeps with.
                assert_eq!(b.limits, crate::base::Limits::from_config(&d.spec.config.robot));
                let f = d.spec.config.robot.max_accel[0] / base.robot.max_accel[0];
                assert!((0.5..=1.5).contains(&f), "{f}");
            } else {
                assert_eq!(d.spec.config, base);
            }
        }
        assert!((150..=250).contains(&ramping), "{ramping} of {n} ramping");
    }

    #[test]
    fn refuses_what_no_robot_has() {
        let base = SimConfig::default();
        for (cfg, field) in [
            (RandomiseConfig { mount_xy: -0.1, ..Default::default() }, "randomise.mount_xy"),
            (RandomiseConfig { mount_yaw: f32::NAN, ..Default::default() }, "randomise.mount_yaw"),
            (RandomiseConfig { fov_deg: vec![0.0], ..Default::default() }, "randomise.fov_deg"),
            (RandomiseConfig { accel: 1.5, ..Default::default() }, "randomise.accel"),
            (RandomiseConfig { accel_scale: [2.0, 1.0], ..Default::default() }, "randomise.accel_scale"),
            (RandomiseConfig { latency: [0.0, 2.0], ..Default::default() }, "randomise.latency"),
        ] {
            let e = Variants::new(&base, &cfg).err().expect("refused").to_string();
            assert!(e.contains(field), "{e}");
        }
    }
}
