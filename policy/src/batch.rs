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

/// Why a batch cannot be learned from: checked where it is consumed, before any of it
/// reaches burn or the fused passes (a batch of size 0 crashed the flex backend; an action
/// index past the table panicked inside burn's gather).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BatchError {
    #[error("the batch is empty (size 0)")]
    Empty,
    #[error("batch field {field} has {got} values, a batch of {size} wants {want}")]
    Length { field: &'static str, got: usize, want: usize, size: usize },
    #[error("batch action[{row}] is {action}, outside the {actions} actions")]
    Action { row: usize, action: i64, actions: usize },
    #[error("batch {field}[{index}] is {value}")]
    NotFinite { field: &'static str, index: usize, value: f32 },
    #[error("batch {field}[{index}] is {value}, outside {range}")]
    OutOfRange { field: &'static str, index: usize, value: f32, range: &'static str },
}

impl Batch {
    /// Checks that this batch is one networks of `shape` can learn from: a size above 0,
    /// every field of the length the size gives, every action in `0..shape.actions`, every
    /// number finite, the masks and `terminated` in [0, 1].
    pub fn check(&self, shape: &crate::config::ObservationShape) -> Result<(), BatchError> {
        let b = self.size;
        if b == 0 {
            return Err(BatchError::Empty);
        }
        let floats: [(&'static str, &[f32], usize); 8] = [
            ("lidar", &self.lidar, shape.beams),
            ("next_lidar", &self.next_lidar, shape.beams),
            ("target", &self.target, shape.target),
            ("next_target", &self.next_target, shape.target),
            ("mask", &self.mask, shape.actions),
            ("next_mask", &self.next_mask, shape.actions),
            ("reward", &self.reward, 1),
            ("terminated", &self.terminated, 1),
        ];
        let length = |field, got: usize, per: usize| match b.checked_mul(per) {
            Some(want) if want == got => Ok(()),
            want => Err(BatchError::Length { field, got, want: want.unwrap_or(usize::MAX), size: b }),
        };
        length("action", self.action.len(), 1)?;
        for (field, v, per) in floats {
            length(field, v.len(), per)?;
        }
        if let Some((row, &action)) =
            self.action.iter().enumerate().find(|(_, a)| !(0..shape.actions as i64).contains(a))
        {
            return Err(BatchError::Action { row, action, actions: shape.actions });
        }
        for (field, v, _) in floats {
            if let Some(index) = v.iter().position(|x| !x.is_finite()) {
                return Err(BatchError::NotFinite { field, index, value: v[index] });
            }
        }
        for (field, v) in
            [("mask", &self.mask), ("next_mask", &self.next_mask), ("terminated", &self.terminated)]
        {
            if let Some(index) = v.iter().position(|x| !(0.0..=1.0).contains(x)) {
                return Err(BatchError::OutOfRange { field, index, value: v[index], range: "[0, 1]" });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ObservationShape;

    const SHAPE: ObservationShape = ObservationShape { beams: 3, target: 2, actions: 4 };

    fn good(b: usize) -> Batch {
        Batch {
            size: b,
            lidar: vec![0.5; b * 3],
            next_lidar: vec![0.5; b * 3],
            target: vec![0.1; b * 2],
            next_target: vec![0.1; b * 2],
            mask: vec![1.0; b * 4],
            next_mask: vec![0.0; b * 4],
            action: vec![3; b],
            reward: vec![-0.1; b],
            terminated: vec![0.0; b],
        }
    }

    #[test]
    fn every_malformed_batch_is_named() {
        assert_eq!(good(2).check(&SHAPE), Ok(()));
        assert_eq!(Batch::default().check(&SHAPE), Err(BatchError::Empty));
        let mut b = good(2);
        b.action[1] = 4;
        assert_eq!(b.check(&SHAPE), Err(BatchError::Action { row: 1, action: 4, actions: 4 }));
        b.action[1] = -1;
        assert!(matches!(b.check(&SHAPE), Err(BatchError::Action { action: -1, .. })));
        let mut b = good(2);
        b.next_lidar.pop();
        assert_eq!(
            b.check(&SHAPE),
            Err(BatchError::Length { field: "next_lidar", got: 5, want: 6, size: 2 })
        );
        let mut b = good(2);
        b.size = usize::MAX;
        assert!(matches!(b.check(&SHAPE), Err(BatchError::Length { field: "action", .. })));
        let mut b = good(2);
        b.reward[1] = f32::NAN;
        assert!(matches!(b.check(&SHAPE), Err(BatchError::NotFinite { field: "reward", index: 1, .. })));
        let mut b = good(2);
        b.mask[5] = 2.0;
        assert!(matches!(b.check(&SHAPE), Err(BatchError::OutOfRange { field: "mask", index: 5, .. })));
        assert!(BatchError::Empty.to_string().contains("size 0"));
    }
}
