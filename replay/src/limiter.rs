//! Reverb's `SampleToInsertRatio` rate limiter. Counting each inserted transition as one
//! insert and each sampled transition as one sample (a batch of 256 is 256 samples), it
//! keeps `inserts x samples_per_insert - samples` inside `[min_diff, max_diff]`, where
//! `min_diff = samples_per_insert x min_size - error_buffer` and
//! `max_diff = samples_per_insert x min_size + error_buffer`: inserts wait when the
//! learner is behind, samples wait when the actors are. Sampling also waits until the
//! table holds `min_size` items. `samples_per_insert = 0` switches the ratio off (only the
//! min-size gate remains).
//!
//! As a queue ([`RateLimiter::queue`], Reverb's `Queue` limiter): inserts wait while
//! `max_size` items wait to be sampled, a sample of n waits until n items wait, and each
//! item is sampled once (the sample count is the key of the oldest item not yet sampled).

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimiter {
    pub samples_per_insert: f64,
    pub min_size: u64,
    pub error_buffer: f64,
    pub inserts: u64,
    pub samples: u64,
    /// A queue of at most this many waiting items (0: the ratio limiter above).
    pub queue: u64,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LimiterError {
    #[error("replay.min_size must be at least 1 and at most replay.capacity ({capacity}); got {min_size}")]
    MinSize { min_size: u64, capacity: u64 },
    #[error("replay.samples_per_insert must be a finite number >= 0; got {0}")]
    Ratio(f64),
    #[error(
        "replay.error_buffer {error_buffer} is too small for batches of {batch} at samples_per_insert \
         {spi}: inserts and samples could both wait for ever. The band (2 x error_buffer = {band}) must \
         hold a whole batch plus one insert's worth: error_buffer >= {need}"
    )]
    Deadlock { error_buffer: f64, batch: u64, spi: f64, band: f64, need: f64 },
    #[error(
        "replay.queue: a sample of {batch} (the learner's rollout rows) could never be served by a queue of \
         replay.capacity {capacity}; raise replay.capacity to at least {batch}"
    )]
    Queue { capacity: u64, batch: u64 },
}

impl RateLimiter {
    /// A limiter for sample requests of up to `batch` transitions, refused if it could
    /// deadlock (neither an insert nor a sample of `batch` allowed).
    /// The limiter of a `[replay]` section for sample requests of up to `batch` (the
    /// learner's batch): the one way the server, the config check and the in-process
    /// replay build it.
    pub fn of(config: &crate::ReplayConfig, batch: u64) -> Result<Self, LimiterError> {
        if config.queue {
            return Self::queue(config.capacity as u64, batch);
        }
        Self::new(
            config.samples_per_insert,
            config.min_size,
            config.error_buffer,
            config.capacity as u64,
            batch,
        )
    }

    pub fn new(
        samples_per_insert: f64,
        min_size: u64,
        error_buffer: f64,
        capacity: u64,
        batch: u64,
    ) -> Result<Self, LimiterError> {
        if min_size < 1 || min_size > capacity {
            return Err(LimiterError::MinSize { min_size, capacity });
        }
        if !(samples_per_insert.is_finite() && samples_per_insert >= 0.0) {
            return Err(LimiterError::Ratio(samples_per_insert));
        }
        let need = (batch as f64 + samples_per_insert) / 2.0;
        if samples_per_insert > 0.0 && (error_buffer.is_nan() || error_buffer < need) {
            return Err(LimiterError::Deadlock {
                error_buffer,
                batch,
                spi: samples_per_insert,
                band: 2.0 * error_buffer,
                need,
            });
        }
        Ok(Self { samples_per_insert, min_size, error_buffer, inserts: 0, samples: 0, queue: 0 })
    }

    /// A queue of at most `max_size` waiting items, for samples of up to `batch` (refused
    /// when a sample could never be served: a batch larger than the queue).
    pub fn queue(max_size: u64, batch: u64) -> Result<Self, LimiterError> {
        if max_size == 0 || batch > max_size {
            return Err(LimiterError::Queue { capacity: max_size, batch });
        }
        Ok(Self {
            samples_per_insert: 1.0,
            min_size: 1,
            error_buffer: 0.0,
            inserts: 0,
            samples: 0,
            queue: max_size,
        })
    }

    /// Items inserted and not yet sampled (a queue's length).
    pub fn waiting(&self) -> u64 {
        self.inserts.saturating_sub(self.samples)
    }

    fn diff(&self, inserts: u64, samples: u64) -> f64 {
        inserts as f64 * self.samples_per_insert - samples as f64
    }

    /// May one more transition be inserted?
    pub fn can_insert(&self) -> bool {
        if self.queue > 0 {
            return self.waiting() < self.queue;
        }
        if self.samples_per_insert == 0.0 || self.inserts < self.min_size {
            return true;
        }
        self.diff(self.inserts + 1, self.samples)
            <= self.samples_per_insert * self.min_size as f64 + self.error_buffer
    }

    /// May `n` transitions be sampled from a table of `size` items?
    pub fn can_sample(&self, n: u64, size: u64) -> bool {
        if self.queue > 0 {
            return n > 0 && self.waiting() >= n;
        }
        if size < self.min_size || size == 0 {
            return false;
        }
        if self.samples_per_insert == 0.0 {
            return true;
        }
        self.diff(self.inserts, self.samples + n)
            >= self.samples_per_insert * self.min_size as f64 - self.error_buffer
    }

    /// Brings a restored state back into the band the limiter never leaves while it runs
    /// (samples made after the last record of them are lost in a crash, which leaves the
    /// balance looking as if the learner were behind): the sample count is raised, or
    /// lowered, to the nearest state inside it.
    pub fn settle(&mut self) {
        if self.queue > 0 {
            // A sample count from after the last insert the log kept: nothing is owed. One
            // from before the crash's last second (the count is written every second): at
            // most `queue` items ever wait, so every older one had been served.
            self.samples = self.samples.min(self.inserts).max(self.inserts.saturating_sub(self.queue));
            return;
        }
        if self.samples_per_insert == 0.0 || self.inserts < self.min_size {
            return;
        }
        let centre = self.samples_per_insert * self.min_size as f64;
        let (lo, hi) = (centre - self.error_buffer, centre + self.error_buffer);
        let diff = self.diff(self.inserts, self.samples);
        let owed = self.inserts as f64 * self.samples_per_insert;
        if diff > hi {
            self.samples = (owed - hi).ceil().max(0.0) as u64;
        } else if diff < lo {
            self.samples = (owed - lo).floor().max(0.0) as u64;
        }
    }

    /// The largest sample the band allows at all.
    pub fn max_batch(&self) -> u64 {
        if self.queue > 0 {
            self.queue
        } else if self.samples_per_insert == 0.0 {
            u64::MAX
        } else {
            (2.0 * self.error_buffer - self.samples_per_insert).max(0.0) as u64
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_ratio_within_the_band() {
        let mut l = RateLimiter::new(4.0, 10, 40.0, 1000, 32).unwrap();
        // Before min_size: inserts are free, samples wait.
        for _ in 0..10 {
            assert!(l.can_insert());
            assert!(!l.can_sample(1, l.inserts));
            l.inserts += 1;
        }
        // At min_size: 40 + 40 samples allowed; inserts allowed until diff > 80.
        while l.can_insert() {
            l.inserts += 1;
        }
        assert_eq!(l.inserts, 20, "inserts x 4 - 0 <= 40 + 40");
        let mut sampled = 0;
        while l.can_sample(8, 20) {
            l.samples += 8;
            sampled += 8;
        }
        assert_eq!(sampled, 80, "down to diff = 40 - 40 = 0");
        assert!(l.can_insert(), "after the samples, inserts may go on");
    }

    #[test]
    fn configurations_that_could_deadlock_are_refused() {
        let e = RateLimiter::new(16.0, 5000, 100.0, 200_000, 256).unwrap_err();
        assert!(e.to_string().contains("error_buffer >= 136"), "{e}");
        assert!(RateLimiter::new(16.0, 5000, 136.0, 200_000, 256).is_ok());
        let e = RateLimiter::new(16.0, 300_000, 1e5, 200_000, 256).unwrap_err();
        assert!(e.to_string().contains("replay.min_size"), "{e}");
        assert!(RateLimiter::new(f64::NAN, 10, 1e5, 200, 256).is_err());
        // The ratio off: only the min-size gate.
        let l = RateLimiter::new(0.0, 10, 0.0, 200, 256).unwrap();
        assert!(l.can_insert() && !l.can_sample(256, 9) && l.can_sample(256, 10));
    }

    #[test]
    fn a_restored_state_is_settled_into_the_band() {
        let mut l = RateLimiter::new(16.0, 100, 4096.0, 10_000, 256).unwrap();
        // 5,000 inserts restored, samples known only up to an old checkpoint.
        l.inserts = 5000;
        l.samples = 1000;
        assert!(!l.can_insert(), "as restored, the learner looks 78,000 samples behind");
        l.settle();
        let d = l.inserts as f64 * 16.0 - l.samples as f64;
        assert!((d - (1600.0 + 4096.0)).abs() <= 1.0, "at the band's top: {d}");
        assert!(l.can_sample(256, 5000));
        // Too many samples (a count from after the checkpoint that the log lost inserts of).
        l.samples = 90_000;
        l.settle();
        assert!(l.can_insert() && l.samples <= 80_000 - 1600 + 4096);
        // Before min_size, or with the ratio off, nothing changes.
        let mut m = RateLimiter::new(16.0, 100, 4096.0, 10_000, 256).unwrap();
        m.inserts = 50;
        m.settle();
        assert_eq!(m.samples, 0);
    }

    /// A queue: bounded, each item sampled once, in order; a batch larger than it refused.
    #[test]
    fn a_queue_holds_inserts_back_and_samples_each_item_once() {
        let mut q = RateLimiter::queue(10, 4).unwrap();
        assert!(!q.can_sample(1, 0), "nothing waits");
        while q.can_insert() {
            q.inserts += 1;
        }
        assert_eq!(q.inserts, 10, "at most capacity waiting");
        assert!(q.can_sample(4, 10) && !q.can_sample(11, 10));
        q.samples += 4;
        assert_eq!(q.waiting(), 6);
        assert!(q.can_insert());
        // A restored sample count ahead of the log's inserts: settled to the inserts.
        q.samples = 30;
        q.settle();
        assert_eq!((q.samples, q.waiting()), (10, 0));
        assert!(q.can_insert() && !q.can_sample(1, 10));
        // One from long before: the items older than the queue's bound had all been served.
        (q.inserts, q.samples) = (100, 20);
        q.settle();
        assert_eq!((q.samples, q.waiting()), (90, 10));
        let e = RateLimiter::queue(100, 256).unwrap_err().to_string();
        assert!(e.contains("replay.capacity") && e.contains("256"), "{e}");
        let config = crate::ReplayConfig { queue: true, capacity: 2048, ..Default::default() };
        assert_eq!(RateLimiter::of(&config, 1024).unwrap().max_batch(), 2048);
    }

    /// Alternating inserts and samples of a whole batch under the smallest allowed band
    /// always makes progress.
    #[test]
    fn the_smallest_allowed_band_never_deadlocks() {
        for (spi, batch) in [(16.0, 256u64), (1.0, 7), (0.5, 64), (300.0, 256)] {
            let eb = (batch as f64 + spi) / 2.0;
            let mut l = RateLimiter::new(spi, 50, eb, 10_000, batch).unwrap();
            for _ in 0..10_000 {
                let size = l.inserts.min(10_000);
                if l.can_sample(batch, size) {
                    l.samples += batch;
                } else if l.can_insert() {
                    l.inserts += 1;
                } else {
                    panic!("deadlock at spi {spi} batch {batch}: {l:?}");
                }
            }
            assert!(l.samples > 0);
        }
    }
}
