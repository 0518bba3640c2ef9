//! The promotion gate between a training run and the robots (docs/DISTRIBUTED.md,
//! "The promotion gate").
//!
//! The evaluator (`escape eval --follow ADDR --promote DIR`) scores each new weights
//! version on the gate set — the training families drawn from seeds of their own
//! ([`escape_sim::scenario::families::GATE_SALT`]), scenes no recipe was ever tuned on —
//! the way a robot gets it: sampled at `escape serve`'s temperature, on a base that holds
//! each command and ramps to it at its acceleration limits, with serve's hold latency. A
//! version is promoted when it is at least as good as the *reference* ([`decide`]); the
//! decision and its scores are appended to `DIR/promotions.jsonl` and a promoted
//! version's weights are kept as `DIR/v<VERSION>.weights`. `escape serve --promoted DIR`
//! serves the shipped checkpoint until the record names a promoted version, and only ever
//! loads a version the record promoted (`--pin VERSION` holds one).
//!
//! The reference starts as the shipped checkpoint's scores on the same episodes (the
//! `baseline` record) and is raised, metric by metric, by each promotion: a chain of
//! versions each within the margin of the last cannot drift below what was once served.
//!
//! Invariants: a weights file is complete on disk (written atomically, synced) before the
//! record that promotes it; the record is append-only, one JSON object per line, synced
//! per line, so what a reader sees is a prefix of what was decided (a line cut short by a
//! crash is ignored, and said); every record of a folder is scored on one set (its
//! fingerprint), so the comparisons are like for like.

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The gate's episodes: `per_group` per family of the scenes under `scenes`, sampled at
/// `temperature`, on `base` (`escape serve`'s defaults on a ramping base).
#[derive(Debug, Clone)]
pub struct Episodes {
    pub scenes: PathBuf,
    pub per_group: usize,
    pub temperature: f32,
    pub base: crate::run::Base,
}

/// The record's file name in a gate folder.
pub const RECORD: &str = "promotions.jsonl";

/// What the gate asks of a version.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rule {
    /// How far below the reference's success and SPL a version may score and still be
    /// promoted (0.02 = two points). Never negative.
    pub margin: f64,
    /// Fewest episodes a score may rest on.
    pub min_episodes: usize,
}

impl Default for Rule {
    fn default() -> Self {
        Self { margin: 0.02, min_episodes: 50 }
    }
}

impl Rule {
    pub fn validate(&self) -> Result<()> {
        if !(self.margin.is_finite() && (0.0..=0.5).contains(&self.margin)) {
            bail!("--gate-margin {}: must be within [0, 0.5]", self.margin);
        }
        if self.min_episodes == 0 {
            bail!("--gate-min-episodes must be at least 1");
        }
        Ok(())
    }
}

/// One version's figures on the gate set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Score {
    pub version: u64,
    /// Success over every episode.
    pub success: f64,
    /// SPL over the episodes with a reference path (None: none had one).
    pub spl: Option<f64>,
    /// Episodes that ended in a collision.
    pub collisions: usize,
    pub episodes: usize,
}

/// What the gate decided.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    Promote,
    /// Refused, and why (in words a log reader follows).
    Refuse(String),
}

/// The reference a candidate is held to: the best of the baseline and every promotion,
/// metric by metric (most success, most SPL, fewest collisions).
pub fn reference(records: &[Record]) -> Option<Score> {
    let mut best: Option<Score> = None;
    for r in records.iter().filter(|r| matches!(r.kind, Kind::Baseline | Kind::Promoted)) {
        let s = &r.score;
        best = Some(match best {
            None => s.clone(),
            Some(b) => Score {
                version: s.version,
                success: b.success.max(s.success),
                spl: match (b.spl, s.spl) {
                    (Some(a), Some(c)) => Some(a.max(c)),
                    (a, c) => a.or(c),
                },
                collisions: b.collisions.min(s.collisions),
                episodes: b.episodes,
            },
        });
    }
    best
}

/// Whether `candidate` may replace what robots get, held to `reference` by `rule`.
pub fn decide(rule: &Rule, reference: &Score, candidate: &Score) -> Verdict {
    let refuse = |why: String| Verdict::Refuse(why);
    if candidate.episodes < rule.min_episodes {
        return refuse(format!(
            "scored on {} episodes, the gate wants at least {}",
            candidate.episodes, rule.min_episodes
        ));
    }
    if candidate.episodes != reference.episodes {
        return refuse(format!(
            "scored on {} episodes, the reference on {}: not the same set",
            candidate.episodes, reference.episodes
        ));
    }
    if candidate.collisions > reference.collisions {
        return refuse(format!(
            "{} collision(s) in {} episodes, the reference {}",
            candidate.collisions, candidate.episodes, reference.collisions
        ));
    }
    if !candidate.success.is_finite() || candidate.success < reference.success - rule.margin {
        return refuse(format!(
            "success {:.3} is below the reference's {:.3} less the margin {}",
            candidate.success, reference.success, rule.margin
        ));
    }
    match (candidate.spl, reference.spl) {
        (Some(c), Some(r)) if !(c.is_finite() && c >= r - rule.margin) => {
            refuse(format!("SPL {c:.3} is below the reference's {r:.3} less the margin {}", rule.margin))
        }
        (None, Some(r)) => refuse(format!("no SPL (no episode with a reference path), the reference {r:.3}")),
        _ => Verdict::Promote,
    }
}

/// What a record line says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// The shipped checkpoint's scores: the first reference.
    Baseline,
    Promoted,
    Refused,
}

/// One line of `promotions.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    pub kind: Kind,
    #[serde(flatten)]
    pub score: Score,
    pub unix_seconds: u64,
    /// The set every record of the folder was scored on ([`fingerprint`]).
    pub set: String,
    /// Why a version was refused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

/// A gate folder: the record and the promoted versions' weights.
#[derive(Debug, Clone)]
pub struct Gate {
    dir: PathBuf,
}

/// Seconds since the Unix epoch (0 before it).
pub fn now() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs())
}

impl Gate {
    /// The gate folder `dir` (made when missing).
    pub fn create(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        Ok(Self { dir: dir.to_path_buf() })
    }

    /// The gate folder `dir`, read only (`escape serve --promoted`): it may not exist yet.
    pub fn open(dir: &Path) -> Self {
        Self { dir: dir.to_path_buf() }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Where a promoted version's weights are kept.
    pub fn weights(&self, version: u64) -> PathBuf {
        self.dir.join(format!("v{version}.weights"))
    }

    /// Every record line that reads, in order (none when the file does not exist yet),
    /// and how many did not (a line cut short by a crash, then ended by the next append):
    /// a decision lost that way is never acted on, and the readers say so.
    pub fn read(&self) -> Result<(Vec<Record>, usize)> {
        let path = self.dir.join(RECORD);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok((Vec::new(), 0)),
            Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
        };
        // A last line without its newline is still being written (or was cut short).
        let complete = text.rfind('\n').map_or("", |i| &text[..i]);
        let (mut records, mut unreadable) = (Vec::new(), 0);
        for l in complete.lines().filter(|l| !l.trim().is_empty()) {
            match serde_json::from_str(l) {
                Ok(r) => records.push(r),
                Err(_) => unreadable += 1,
            }
        }
        Ok((records, unreadable))
    }

    /// [`Gate::read`]'s records.
    pub fn records(&self) -> Result<Vec<Record>> {
        Ok(self.read()?.0)
    }

    /// The last promoted version's record: what robots get (None: the shipped checkpoint).
    pub fn current(&self) -> Result<Option<Record>> {
        Ok(self.records()?.into_iter().rev().find(|r| r.kind == Kind::Promoted))
    }

    fn append(&self, record: &Record) -> Result<()> {
        let path = self.dir.join(RECORD);
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        // A line cut short by a crash before this one is ended first, so that it stays one
        // unreadable line (counted by `read`) and this one reads.
        let mut line = String::new();
        if !ends_with_newline(&path) {
            line.push('\n');
        }
        line.push_str(&serde_json::to_string(record)?);
        line.push('\n');
        f.write_all(line.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
        f.sync_data().with_context(|| format!("syncing {}", path.display()))?;
        Ok(())
    }

    /// Records the shipped checkpoint's scores on `set` as the first reference.
    pub fn baseline(&self, score: Score, set: &str) -> Result<Record> {
        let r = Record { kind: Kind::Baseline, score, unix_seconds: now(), set: set.into(), reason: None };
        self.append(&r)?;
        Ok(r)
    }

    /// Judges `score` of the weights `bytes` against the record by `rule`: a promoted
    /// version's weights are written (atomically, synced) before the record line that
    /// promotes them. Errors when the folder has no baseline or was scored on another set.
    pub fn judge(&self, rule: &Rule, bytes: &[u8], score: Score, set: &str) -> Result<Judged> {
        let mut records = self.records()?;
        let Some(first) = records.iter().find(|r| r.kind == Kind::Baseline) else {
            bail!("{}: no baseline record (the shipped checkpoint's scores) to judge by", self.dir.display());
        };
        if first.set != set {
            bail!(
                "{}: its records were scored on {}, this version on {set}: use a gate folder of its own per set",
                self.dir.display(),
                first.set
            );
        }
        let reference = reference(&records).unwrap_or_else(|| first.score.clone());
        let verdict = decide(rule, &reference, &score);
        let (kind, reason) = match verdict {
            Verdict::Promote => {
                let path = self.weights(score.version);
                escape_sim::files::write_atomic(&path, bytes)
                    .with_context(|| format!("writing {}", path.display()))?;
                (Kind::Promoted, None)
            }
            Verdict::Refuse(why) => (Kind::Refused, Some(why)),
        };
        let record = Record { kind, score, unix_seconds: now(), set: set.into(), reason };
        self.append(&record)?;
        records.push(record.clone());
        let reference = self::reference(&records).unwrap_or(reference);
        Ok(Judged { record, reference })
    }
}

/// What [`Gate::judge`] decided: the record's new line, and the reference it sets for the
/// next version (the running best, this version included when it was promoted).
#[derive(Clone, Debug, PartialEq)]
pub struct Judged {
    pub record: Record,
    pub reference: Score,
}

/// Names a gate set by what decides its figures: the scenes (names, in order), the
/// episodes per group and the evaluation seed.
pub fn fingerprint(scenes: &[escape_sim::scenario::Scenario], per_group: usize, seed: u64) -> String {
    // FNV-1a: stable across builds and platforms (std's hasher is not).
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for s in scenes {
        for b in s.name.bytes().chain([0u8]) {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    format!("{} scenes, {per_group} episodes per group, eval seed {seed}, #{h:016x}", scenes.len())
}

/// Whether the file at `path` is empty, missing or ends with a line break: its last byte
/// only, read with a seek (the record grows by a line per version judged).
fn ends_with_newline(path: &Path) -> bool {
    use std::io::{Read, Seek, SeekFrom};
    let Ok(mut f) = std::fs::File::open(path) else { return true };
    if f.seek(SeekFrom::End(-1)).is_err() {
        return true;
    }
    let mut last = [0u8; 1];
    f.read_exact(&mut last).map(|_| last[0] == b'\n').unwrap_or(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn score(version: u64, success: f64, spl: f64, collisions: usize) -> Score {
        Score { version, success, spl: Some(spl), collisions, episodes: 60 }
    }

    #[test]
    fn decide_holds_a_version_to_the_reference_within_the_margin() {
        let rule = Rule { margin: 0.02, min_episodes: 50 };
        let r = score(1, 0.90, 0.80, 0);
        assert_eq!(decide(&rule, &r, &score(2, 0.90, 0.80, 0)), Verdict::Promote);
        assert_eq!(decide(&rule, &r, &score(2, 0.885, 0.785, 0)), Verdict::Promote, "within the margin");
        for (c, what) in [
            (score(2, 0.87, 0.80, 0), "success"),
            (score(2, 0.95, 0.77, 0), "SPL"),
            (score(2, 0.99, 0.90, 1), "collision"),
            (Score { episodes: 40, ..score(2, 1.0, 1.0, 0) }, "at least 50"),
            (Score { episodes: 70, ..score(2, 1.0, 1.0, 0) }, "not the same set"),
            (Score { spl: None, ..score(2, 1.0, 1.0, 0) }, "no SPL"),
            (score(2, f64::NAN, 0.9, 0), "success"),
        ] {
            match decide(&rule, &r, &c) {
                Verdict::Refuse(why) => assert!(why.contains(what), "{what}: {why}"),
                v => panic!("{c:?} was {v:?}"),
            }
        }
        // No margin: anything below is refused.
        let strict = Rule { margin: 0.0, ..rule };
        assert!(matches!(decide(&strict, &r, &score(2, 0.899, 0.80, 0)), Verdict::Refuse(_)));
    }

    #[test]
    fn the_reference_is_the_best_ever_served_so_a_chain_cannot_drift() {
        let rec = |kind, s: Score| Record { kind, score: s, unix_seconds: 0, set: "s".into(), reason: None };
        let records = vec![
            rec(Kind::Baseline, score(100, 0.90, 0.70, 1)),
            rec(Kind::Promoted, score(3, 0.89, 0.75, 0)),
            rec(Kind::Refused, score(4, 1.0, 1.0, 0)),
        ];
        let r = reference(&records).unwrap();
        assert_eq!(
            (r.success, r.spl, r.collisions),
            (0.90, Some(0.75), 0),
            "best of each, refusals left out"
        );
        let rule = Rule::default();
        // 0.88 is within the margin of version 3 (0.89) but not of the best served (0.90).
        assert!(matches!(decide(&rule, &r, &score(5, 0.875, 0.80, 0)), Verdict::Refuse(_)));
    }

    #[test]
    fn judge_writes_weights_before_the_record_and_reads_back_a_torn_line() {
        let dir = tempfile::tempdir().unwrap();
        let gate = Gate::create(dir.path()).unwrap();
        let rule = Rule { margin: 0.02, min_episodes: 10 };
        assert!(gate.judge(&rule, b"w", score(2, 1.0, 1.0, 0), "s").is_err(), "no baseline yet");
        gate.baseline(score(100, 0.90, 0.80, 0), "s").unwrap();
        assert!(gate.judge(&rule, b"w", score(2, 1.0, 1.0, 0), "other").is_err(), "another set");
        let r = gate.judge(&rule, b"worse", score(2, 0.5, 0.5, 0), "s").unwrap().record;
        assert_eq!(r.kind, Kind::Refused);
        assert!(!gate.weights(2).exists(), "a refused version's weights are not kept");
        assert_eq!(gate.current().unwrap(), None);
        let j = gate.judge(&rule, b"better", score(3, 0.95, 0.85, 0), "s").unwrap();
        assert_eq!(
            (j.reference.version, j.reference.success),
            (3, 0.95),
            "the promoted version is the reference"
        );
        let r = j.record;
        assert_eq!(r.kind, Kind::Promoted);
        assert_eq!(std::fs::read(gate.weights(3)).unwrap(), b"better");
        assert_eq!(gate.current().unwrap().map(|r| r.score.version), Some(3));
        // A crash mid-line: the torn line is left out, the next record still reads.
        let path = dir.path().join(RECORD);
        let mut f = std::fs::OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(b"{\"kind\":\"promo").unwrap();
        drop(f);
        assert_eq!(gate.records().unwrap().len(), 3);
        gate.judge(&rule, b"w4", score(4, 0.95, 0.85, 0), "s").unwrap();
        assert_eq!(gate.current().unwrap().map(|r| r.score.version), Some(4));
        // ...and the torn line, ended by that append, is counted as unreadable.
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.lines().nth(3).is_some_and(|l| l.starts_with("{\"kind\":\"promo") && !l.contains('}')));
        let (records, unreadable) = gate.read().unwrap();
        assert_eq!((records.len(), unreadable), (4, 1));
    }
}
