//! Tables I and II of the paper from episode results: Markdown for people, JSON for tools.

use crate::run::EpisodeResult;
use escape_sim::Outcome;
use escape_sim::scenario::Category;
use serde::{Deserialize, Serialize};

/// Success of one method in one category.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CategoryStats {
    pub category: String,
    pub episodes: usize,
    pub success: f64,
    /// SPL over the group's episodes with a reference path (None: none has one).
    #[serde(default)]
    pub spl: Option<f64>,
    /// The share of the group's driven distance driven in reverse (None: nothing moved).
    #[serde(default)]
    pub reverse: Option<f64>,
}

/// Everything the tables say about one method.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodReport {
    pub name: String,
    pub episodes: usize,
    pub per_category: Vec<CategoryStats>,
    /// Fraction of episodes in which the planner found a path (planners only).
    pub planning: Option<f64>,
    /// Fraction of planned episodes that then succeeded (planners only).
    pub control: Option<f64>,
    /// Fraction of all episodes that succeeded.
    pub total: f64,
    pub collision: f64,
    pub stuck: f64,
    pub timeout: f64,
    /// Fraction of episodes with no path (the robot never moved).
    pub no_path: f64,
    /// Mean steps and driven length of the successful episodes.
    pub mean_steps: Option<f64>,
    pub mean_path_length: Option<f64>,
    /// SPL (success weighted by path length) over the episodes with a reference path
    /// ([`crate::efficiency`]); None when no episode has one.
    #[serde(default)]
    pub spl: Option<f64>,
    /// Mean steps per step of the reference path at v_max, over the successes with one.
    #[serde(default)]
    pub time_ratio: Option<f64>,
    /// Episodes with no reference path (no collision-free path exists), left out of SPL.
    #[serde(default)]
    pub no_reference: usize,
    /// The share of the distance driven (every episode's) that was driven in reverse;
    /// None when nothing moved.
    #[serde(default)]
    pub reverse: Option<f64>,
}

/// Mean of the values `f` gives (None when it gives none).
fn mean_of<'a>(
    rs: impl Iterator<Item = &'a EpisodeResult>,
    f: impl Fn(&EpisodeResult) -> Option<f64>,
) -> Option<f64> {
    let (sum, n) = rs.filter_map(f).fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| sum / n as f64)
}

/// The share of the distance driven by `rs` that was driven in reverse.
pub fn reverse_share<'a>(rs: impl Iterator<Item = &'a EpisodeResult>) -> Option<f64> {
    let (back, all) =
        rs.fold((0.0f64, 0.0f64), |(b, a), r| (b + r.reverse_length as f64, a + r.path_length as f64));
    (all > 0.0).then(|| back / all)
}

/// Summarises one method's results.
pub fn summarize(name: &str, results: &[EpisodeResult]) -> MethodReport {
    let n = results.len().max(1) as f64;
    let frac = |f: &dyn Fn(&EpisodeResult) -> bool| results.iter().filter(|r| f(r)).count() as f64 / n;
    let per_category = group_order(std::iter::once(results.iter().map(|r| r.category.as_str())))
        .into_iter()
        .map(|g| {
            let rs: Vec<_> = results.iter().filter(|r| r.category == g).collect();
            CategoryStats {
                category: g,
                episodes: rs.len(),
                success: rs.iter().filter(|r| r.success()).count() as f64 / rs.len() as f64,
                spl: mean_of(rs.iter().copied(), EpisodeResult::spl),
                reverse: reverse_share(rs.iter().copied()),
            }
        })
        .collect();
    let planners = results.iter().any(|r| r.planned.is_some());
    let planned = results.iter().filter(|r| r.planned == Some(true)).count();
    let successes: Vec<_> = results.iter().filter(|r| r.success()).collect();
    let mean = |f: &dyn Fn(&EpisodeResult) -> f64| {
        (!successes.is_empty()).then(|| successes.iter().map(|r| f(r)).sum::<f64>() / successes.len() as f64)
    };
    MethodReport {
        name: name.into(),
        episodes: results.len(),
        per_category,
        planning: planners.then(|| planned as f64 / n),
        control: planners.then(|| if planned == 0 { 0.0 } else { successes.len() as f64 / planned as f64 }),
        total: successes.len() as f64 / n,
        collision: frac(&|r| r.outcome == Some(Outcome::Collision)),
        stuck: frac(&|r| r.outcome == Some(Outcome::Stuck)),
        timeout: frac(&|r| r.outcome == Some(Outcome::Timeout)),
        no_path: frac(&|r| r.outcome.is_none()),
        mean_steps: mean(&|r| r.steps as f64),
        mean_path_length: mean(&|r| r.path_length as f64),
        spl: mean_of(results.iter(), EpisodeResult::spl),
        time_ratio: mean_of(results.iter(), EpisodeResult::time_ratio),
        no_reference: results.iter().filter(|r| r.reference_length.is_none()).count(),
        reverse: reverse_share(results.iter()),
    }
}

/// The paper's Table II total success, where it reports the method.
pub fn paper_total(name: &str) -> Option<f64> {
    Some(match name {
        "ros-nav@0.18" => 0.003,
        "ros-nav@0.20" => 0.203,
        "ros-nav@0.23" => 0.483,
        "ros-nav@0.25" => 0.372,
        "rrt@0.18" => 0.236,
        "rrt@0.20" => 0.467,
        "rrt@0.23" => 0.464,
        "rrt@0.25" => 0.317,
        "sac" => 0.400,
        "ppo" => 0.292,
        "sac-am" => 0.469,
        "sac-hy" => 0.564,
        "ours" => 0.758,
        _ => return None,
    })
}

/// The groups named by `names` in report order: Table I's categories first, in the
/// paper's order, then the others (families, folders) in order of first appearance.
fn group_order<'a>(names: impl Iterator<Item = impl Iterator<Item = &'a str>>) -> Vec<String> {
    let mut seen: Vec<String> = Vec::new();
    for list in names {
        for n in list {
            if !seen.iter().any(|s| s == n) {
                seen.push(n.to_string());
            }
        }
    }
    let mut out: Vec<String> =
        Category::ALL.iter().map(|c| c.as_str().to_string()).filter(|c| seen.contains(c)).collect();
    out.extend(seen.into_iter().filter(|s| Category::ALL.iter().all(|c| c.as_str() != s)));
    out
}

/// Table I: success per category (rows) for every method (columns).
pub fn table_i(reports: &[MethodReport]) -> String {
    per_group_table(reports, &|x| Some(x.success), &|r| Some(r.total))
}

/// Table I's layout for SPL: SPL per category (rows) for every method (columns).
pub fn table_spl(reports: &[MethodReport]) -> String {
    per_group_table(reports, &|x| x.spl, &|r| r.spl)
}

/// The share of the driven distance driven in reverse, per group (rows) for every method.
pub fn table_reverse(reports: &[MethodReport]) -> String {
    per_group_table(reports, &|x| x.reverse, &|r| r.reverse)
}

/// A row per group, a column per method, `cell` of each group's stats and `total` of each
/// method in the last row ("–" where there is none).
fn per_group_table(
    reports: &[MethodReport],
    cell: &dyn Fn(&CategoryStats) -> Option<f64>,
    total: &dyn Fn(&MethodReport) -> Option<f64>,
) -> String {
    let fmt = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.3}"));
    let mut s = String::from("| category |");
    for r in reports {
        s += &format!(" {} |", r.name);
    }
    s += "\n|---|";
    s += &"---|".repeat(reports.len());
    s += "\n";
    let rows = group_order(reports.iter().map(|r| r.per_category.iter().map(|x| x.category.as_str())));
    for c in rows {
        let mut row = format!("| {c} |");
        let mut any = false;
        for r in reports {
            match r.per_category.iter().find(|x| x.category == c) {
                Some(x) => {
                    any = true;
                    row += &format!(" {} |", fmt(cell(x)));
                }
                None => row += " – |",
            }
        }
        if any {
            s += &row;
            s += "\n";
        }
    }
    let mut row = String::from("| **total** |");
    for r in reports {
        row += &format!(" **{}** |", fmt(total(r)));
    }
    s + &row + "\n"
}

/// Table II: planning, control and total success (and how the rest ended) per method.
pub fn table_ii(reports: &[MethodReport]) -> String {
    let opt = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.3}"));
    let mut s = String::from(
        "| method | planning | control | total | paper total | SPL | reverse | time ratio | collision | stuck | timeout | no path | mean steps | mean path (m) |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in reports {
        s += &format!(
            "| {} | {} | {} | {:.3} | {} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {} | {} |\n",
            r.name,
            opt(r.planning),
            opt(r.control),
            r.total,
            opt(paper_total(&r.name)),
            opt(r.spl),
            opt(r.reverse),
            r.time_ratio.map_or("–".into(), |v| format!("{v:.2}")),
            r.collision,
            r.stuck,
            r.timeout,
            r.no_path,
            r.mean_steps.map_or("–".into(), |v| format!("{v:.1}")),
            r.mean_path_length.map_or("–".into(), |v| format!("{v:.2}")),
        );
    }
    s
}

/// `escape eval --json`: the tables' reports and every episode's result (`results`: method
/// name -> its results), with the seeds and sizes that make them repeatable.
pub fn to_json(
    reports: &[MethodReport],
    results: serde_json::Map<String, serde_json::Value>,
    eval_seed: u64,
    scenario_seed: u64,
    (per_category, episodes): (usize, usize),
) -> serde_json::Value {
    serde_json::json!({
        "format": "escape-eval",
        "version": 1,
        "eval_seed": eval_seed,
        "scenario_seed": scenario_seed,
        "per_category": per_category,
        "episodes": episodes,
        "methods": reports,
        "results": results,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn r(category: Category, outcome: Option<Outcome>, planned: Option<bool>) -> EpisodeResult {
        EpisodeResult {
            episode: 0,
            scenario: 0,
            category: category.as_str().into(),
            outcome,
            planned,
            steps: 10,
            path_length: 1.0,
            reverse_length: 0.25,
            total_reward: 0.0,
            reference_length: Some(0.5),
            reference_steps: Some(4),
        }
    }

    #[test]
    fn rates_by_hand() {
        let results = vec![
            r(Category::Simple, Some(Outcome::Success), Some(true)),
            r(Category::Simple, Some(Outcome::Collision), Some(true)),
            r(Category::N, None, Some(false)),
            r(Category::N, Some(Outcome::Success), Some(true)),
        ];
        let m = summarize("ros-nav@0.20", &results);
        assert_eq!(m.planning, Some(0.75));
        assert!((m.control.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(m.total, 0.5);
        assert_eq!(m.collision, 0.25);
        assert_eq!(m.no_path, 0.25);
        assert_eq!(m.per_category[0].success, 0.5);
        assert_eq!(m.per_category[1].success, 0.5);
        let t = table_i(std::slice::from_ref(&m));
        assert!(t.contains("| simple | 0.500 |") && t.contains("**0.500**"), "{t}");
        // Two successes of path 1.0 m against a 0.5 m reference: SPL (0.5 + 0 + 0 + 0.5) / 4;
        // 10 steps each against 4: time ratio 2.5.
        assert_eq!(m.spl, Some(0.25));
        assert_eq!(m.time_ratio, Some(2.5));
        assert_eq!(m.per_category[0].spl, Some(0.25));
        assert_eq!(m.no_reference, 0);
        let t2 = table_ii(std::slice::from_ref(&m));
        assert!(
            t2.contains("| ros-nav@0.20 | 0.750 | 0.667 | 0.500 | 0.203 | 0.250 | 0.250 | 2.50 |"),
            "{t2}"
        );
        let t3 = table_spl(std::slice::from_ref(&m));
        assert!(t3.contains("| simple | 0.250 |") && t3.contains("**0.250**"), "{t3}");
        // A quarter of each path driven in reverse: the share of the distance, per group too.
        assert_eq!(m.reverse, Some(0.25));
        assert_eq!(m.per_category[1].reverse, Some(0.25));
        let t4 = table_reverse(&[m]);
        assert!(t4.contains("| simple | 0.250 |") && t4.contains("**0.250**"), "{t4}");
    }

    #[test]
    fn the_reverse_share_weighs_by_distance() {
        // 2 m forwards in one episode, 1 m all in reverse in another: a third of the way.
        let mut a = r(Category::Simple, Some(Outcome::Success), None);
        (a.path_length, a.reverse_length) = (2.0, 0.0);
        let mut b = r(Category::N, Some(Outcome::Timeout), None);
        (b.path_length, b.reverse_length) = (1.0, 1.0);
        let mut still = r(Category::N, Some(Outcome::Stuck), None);
        (still.path_length, still.reverse_length) = (0.0, 0.0);
        let m = summarize("policy", &[a, b, still.clone()]);
        assert!((m.reverse.unwrap() - 1.0 / 3.0).abs() < 1e-9);
        assert_eq!(m.per_category[0].reverse, Some(0.0));
        assert_eq!(m.per_category[1].reverse, Some(1.0));
        // Nothing driven: no share, not a division by zero.
        assert_eq!(summarize("policy", &[still]).reverse, None);
    }
}
