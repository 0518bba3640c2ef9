//! The fixed scenario sets: train (1,800) and test (360), each split evenly over the five
//! categories, generated deterministically from one seed. Scenario `i` of a set is drawn
//! from a seed mixed from (set seed, set name, i, attempt); attempts go on until the
//! classifier's labels are exactly the category's, so a set never holds a mislabelled
//! scenario, and the first-attempt agreement rate says how well the generator's knobs hit
//! their features.

use super::{Category, Scenario, ScenarioError};
use crate::config::{ActionsConfig, RobotConfig, ScenarioConfig};
use crate::files::write_atomic;
use crate::robot::Footprint;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

/// The two fixed sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SetName {
    Train,
    Test,
}

impl SetName {
    pub fn as_str(self) -> &'static str {
        match self {
            SetName::Train => "train",
            SetName::Test => "test",
        }
    }

    fn salt(self) -> u64 {
        match self {
            SetName::Train => 0x7472_6169_6e00_0000,
            SetName::Test => 0x7465_7374_0000_0000,
        }
    }

    pub fn count(self, cfg: &ScenarioConfig) -> usize {
        match self {
            SetName::Train => cfg.train,
            SetName::Test => cfg.test,
        }
    }
}

/// SplitMix64: a well-mixed 64-bit value from any input.
pub fn mix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

/// The seed of attempt `attempt` at scenario `index` of `set`.
pub fn scenario_seed(set_seed: u64, set: SetName, index: usize, attempt: u32) -> u64 {
    mix(mix(mix(set_seed ^ set.salt()) ^ index as u64) ^ attempt as u64)
}

/// Scenario `index` of a set of `count` belongs to this category: the set is five equal
/// blocks, in the order of Table I.
pub fn category_of(index: usize, count: usize) -> Category {
    let share = (count / 5).max(1);
    Category::ALL[(index / share).min(4)]
}

/// Short file-name form of a category.
pub fn slug(c: Category) -> &'static str {
    match c {
        Category::Simple => "simple",
        Category::N => "n",
        Category::NC => "nc",
        Category::NCS => "ncs",
        Category::NCSL => "ncsl",
    }
}

/// A generated member of a set, with how many attempts it took.
#[derive(Debug, Clone)]
pub struct Generated {
    pub scenario: Scenario,
    pub attempts: u32,
}

/// Scenario `index` of `set`: the first attempt whose labels match its category (or the
/// last attempt, marked by `attempts == max_attempts` and labels that differ).
pub fn generate_member(
    set: SetName,
    index: usize,
    robot: &RobotConfig,
    actions: &ActionsConfig,
    cfg: &ScenarioConfig,
) -> Generated {
    let category = category_of(index, set.count(cfg));
    // The first attempt with the category's labels, else the last (at least one attempt,
    // whatever the config says).
    let attempts = cfg.max_attempts.max(1);
    let mut attempt = 0;
    loop {
        let seed = scenario_seed(cfg.seed, set, index, attempt);
        let mut scenario = super::generate::generate(category, seed, robot, actions, cfg);
        scenario.name = format!("{}-{index:04}-{}", set.as_str(), slug(category));
        attempt += 1;
        if Category::from_labels(&scenario.labels) == Some(category) || attempt >= attempts {
            return Generated { scenario, attempts: attempt };
        }
    }
}

/// Generates a whole set on `threads` threads; `progress` is called with the number done.
/// The result is in index order and does not depend on the thread count.
pub fn generate_set(
    set: SetName,
    robot: &RobotConfig,
    actions: &ActionsConfig,
    cfg: &ScenarioConfig,
    threads: usize,
    progress: &(dyn Fn(usize) + Sync),
) -> Vec<Generated> {
    let count = set.count(cfg);
    let done = AtomicUsize::new(0);
    crate::parallel::ordered_map(
        count,
        threads,
        || (),
        |_, i| {
            let g = generate_member(set, i, robot, actions, cfg);
            progress(done.fetch_add(1, Ordering::Relaxed) + 1);
            g
        },
    )
}

/// Where scenario `s` of `set` goes under `dir`.
pub fn member_path(dir: &Path, set: SetName, s: &Scenario) -> PathBuf {
    dir.join(set.as_str()).join(format!("{}.json", s.name))
}

/// How a generated set went, per category (in `Category::ALL` order).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SetStats {
    /// Category -> (scenarios labelled as asked on the first attempt, scenarios, attempts).
    pub per: Vec<(Category, usize, usize, u64)>,
    /// Scenarios whose labels still differ from their category: (name, labels, attempts).
    pub mismatched: Vec<(String, String, u32)>,
}

impl SetStats {
    pub fn of(members: &[Generated]) -> Self {
        let mut st = SetStats::default();
        for c in Category::ALL {
            let of: Vec<_> = members.iter().filter(|g| g.scenario.category == Some(c)).collect();
            if !of.is_empty() {
                let first = of.iter().filter(|g| g.attempts == 1).count();
                st.per.push((c, first, of.len(), of.iter().map(|g| g.attempts as u64).sum()));
            }
        }
        for g in members {
            if g.scenario.category.is_some()
                && Category::from_labels(&g.scenario.labels) != g.scenario.category
            {
                let labels = crate::scenario::labels_string(&g.scenario.labels);
                st.mismatched.push((g.scenario.name.clone(), labels, g.attempts));
            }
        }
        st
    }
    /// Scenarios labelled as asked on the first attempt, and attempts in all.
    pub fn totals(&self) -> (usize, u64) {
        (self.per.iter().map(|p| p.1).sum(), self.per.iter().map(|p| p.3).sum())
    }
    /// The set's entry in `manifest.json`.
    pub fn manifest(&self, count: usize) -> serde_json::Value {
        let cats: serde_json::Map<String, serde_json::Value> = self
            .per
            .iter()
            .map(|(c, ok, n, a)| {
                (c.as_str().to_string(), serde_json::json!({ "count": n, "first_try": ok, "attempts": a }))
            })
            .collect();
        let first = self.totals().0 as f64 / count.max(1) as f64;
        serde_json::json!({ "count": count, "first_try_agreement": first, "categories": cats })
    }
}

/// Writes a set under `dir/<set>/`, one file per scenario.
pub fn write_set(dir: &Path, set: SetName, members: &[Generated]) -> Result<(), ScenarioError> {
    let sub = dir.join(set.as_str());
    std::fs::create_dir_all(&sub)
        .map_err(|source| ScenarioError::Io { path: sub.display().to_string(), source })?;
    for g in members {
        let path = member_path(dir, set, &g.scenario);
        write_atomic(&path, g.scenario.to_json().as_bytes())
            .map_err(|source| ScenarioError::Io { path: path.display().to_string(), source })?;
    }
    Ok(())
}

/// Reads every scenario of `dir/<set>/`, sorted by file name.
pub fn load_set(dir: &Path, set: SetName, footprint: &Footprint) -> Result<Vec<Scenario>, ScenarioError> {
    let sub = dir.join(set.as_str());
    let entries = std::fs::read_dir(&sub)
        .map_err(|source| ScenarioError::Io { path: sub.display().to_string(), source })?;
    let mut paths: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    paths.sort();
    paths.iter().map(|p| Scenario::load(p, footprint)).collect()
}

/// Reads every scenario file (`*.json`) under `dir`, in sub-folders too, sorted by path.
/// A scenario with neither a family nor a category (hand-made, imported) gets the name of
/// its sub-folder as its family, so that a folder of folders evaluates as one row each.
/// A folder laid out as `escape scenarios generate` writes it (`dir/test/`) reads as the
/// test set.
pub fn load_dir(dir: &Path, footprint: &Footprint) -> Result<Vec<Scenario>, ScenarioError> {
    if dir.join(SetName::Test.as_str()).is_dir() && dir.join("manifest.json").is_file() {
        return load_set(dir, SetName::Test, footprint);
    }
    let mut paths = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    // Each folder is read once, by its canonical path: a symbolic link back up the tree (a
    // loop) is not followed again, so the walk ends.
    let mut seen = std::collections::HashSet::new();
    while let Some(d) = stack.pop() {
        let real = std::fs::canonicalize(&d)
            .map_err(|source| ScenarioError::Io { path: d.display().to_string(), source })?;
        if !seen.insert(real) {
            tracing::warn!("{}: a link to a folder already read (a loop); not followed", d.display());
            continue;
        }
        let entries = std::fs::read_dir(&d)
            .map_err(|source| ScenarioError::Io { path: d.display().to_string(), source })?;
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "json")
                && p.file_name().is_some_and(|n| n != "manifest.json")
            {
                paths.push(p);
            }
        }
    }
    paths.sort();
    paths
        .iter()
        .map(|p| {
            let mut s = Scenario::load(p, footprint)?;
            if s.family.is_none() && s.category.is_none() {
                s.family = p
                    .parent()
                    .filter(|parent| *parent != dir)
                    .and_then(|parent| parent.strip_prefix(dir).ok())
                    .map(|rel| rel.display().to_string());
            }
            Ok(s)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_and_categories() {
        assert_ne!(scenario_seed(1, SetName::Train, 0, 0), scenario_seed(1, SetName::Test, 0, 0));
        assert_ne!(scenario_seed(1, SetName::Test, 0, 0), scenario_seed(1, SetName::Test, 1, 0));
        assert_ne!(scenario_seed(1, SetName::Test, 0, 0), scenario_seed(1, SetName::Test, 0, 1));
        assert_eq!(scenario_seed(7, SetName::Test, 3, 2), scenario_seed(7, SetName::Test, 3, 2));
        assert_eq!(category_of(0, 360), Category::Simple);
        assert_eq!(category_of(71, 360), Category::Simple);
        assert_eq!(category_of(72, 360), Category::N);
        assert_eq!(category_of(359, 360), Category::NCSL);
    }
}
