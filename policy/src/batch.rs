//! What the learner trains on, without burn: a batch of transitions as host vectors.

/// A batch of transitions, as flat host vectors (row-major).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Batch {
    pub size: usize,
    pub lidar: Vec<f32>,
    pub target: Vec<f32>,
    pub mask: Vec<f32>,
    pub action: Vec<i64>,
    pub reward: Vec<f32>,
    /// 1 when the episode terminated at this transition (success, collision, stuck), else 0.
    pub terminated: Vec<f32>,
    pub next_lidar: Vec<f32>,
    pub next_target: Vec<f32>,
    pub next_mask: Vec<f32>,
}
