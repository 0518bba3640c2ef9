//! What `escape eval` writes of each traced episode: a PNG of its trajectory
//! (`--render`), an MCAP log per episode or one per method (`--mcap`, `--mcap-single`).
//! A file that cannot be written does not stop the evaluation: it is collected and
//! reported when the method is done.

use crate::run::{EpisodeResult, EpisodeTrace};
use escape_sim::scenario::Scenario;
use escape_sim::{Footprint, SimConfig};
use std::path::Path;
use std::sync::Mutex;

/// The episode files of one method's run.
pub struct EpisodeFiles<'a> {
    /// The method's name, as it starts each file name (`@` written `-`).
    stem: String,
    pub mcap: Option<&'a Path>,
    pub render: Option<&'a Path>,
    /// One MCAP file for the whole run instead of one per episode.
    pub single: bool,
    pub test: &'a [Scenario],
    pub footprint: &'a Footprint,
    pub sim: &'a SimConfig,
    kept: Mutex<Vec<EpisodeTrace>>,
    errors: Mutex<Vec<String>>,
}

impl<'a> EpisodeFiles<'a> {
    pub fn new(
        method: &str,
        (mcap, render, single): (Option<&'a Path>, Option<&'a Path>, bool),
        test: &'a [Scenario],
        footprint: &'a Footprint,
        sim: &'a SimConfig,
    ) -> Self {
        Self {
            stem: method.replace('@', "-"),
            mcap,
            render,
            single,
            test,
            footprint,
            sim,
            kept: Mutex::new(Vec::new()),
            errors: Mutex::new(Vec::new()),
        }
    }

    /// Whether any episode needs its trace.
    pub fn wanted(&self) -> bool {
        self.mcap.is_some() || self.render.is_some()
    }

    fn failed(&self, e: String) {
        self.errors.lock().unwrap_or_else(|p| p.into_inner()).push(e);
    }

    /// Writes (or keeps, for the single file) what is asked of one finished episode.
    pub fn episode(&self, r: &EpisodeResult, trace: EpisodeTrace) {
        if let Some(dir) = self.render {
            let path = dir.join(format!("{}-episode-{:04}.png", self.stem, r.episode));
            let mut s = self.test[r.scenario].clone();
            s.start = trace.start;
            s.target = trace.target;
            let poses: Vec<_> =
                std::iter::once(trace.start).chain(trace.steps.iter().map(|st| st.pose)).collect();
            if let Err(e) = crate::render::render_episode(
                &s,
                self.footprint,
                &poses,
                trace.planned_path.as_deref(),
                &path,
            ) {
                self.failed(format!("{}: {e:#}", path.display()));
            }
        }
        if let Some(dir) = self.mcap {
            if self.single {
                self.kept.lock().unwrap_or_else(|p| p.into_inner()).push(trace);
            } else {
                let path = dir.join(format!("{}-episode-{:04}.mcap", self.stem, r.episode));
                if let Err(e) =
                    crate::mcap_log::write_episodes(&path, self.test, &[trace], self.footprint, self.sim)
                {
                    self.failed(format!("{}: {e}", path.display()));
                }
            }
        }
    }

    /// Writes the single MCAP file (episodes in order), if asked; returns the files that
    /// could not be written, with why.
    pub fn finish(self) -> Result<Vec<String>, crate::mcap_log::LogError> {
        if let (Some(dir), true) = (self.mcap, self.single) {
            let mut traces = self.kept.into_inner().unwrap_or_else(|p| p.into_inner());
            traces.sort_by_key(|t| t.result.episode);
            let path = dir.join(format!("{}.mcap", self.stem));
            crate::mcap_log::write_episodes(&path, self.test, &traces, self.footprint, self.sim)?;
        }
        Ok(self.errors.into_inner().unwrap_or_else(|p| p.into_inner()))
    }
}
