//! The transition schema's quantisation, both ways: the simulator's observations into the
//! wire and table form (lidar as u16 fractions of range_max, the mask as bytes, fraction x
//! [`MASK_SCALE`]), and sampled columns back into the learner's [`Batch`].

use crate::table::TARGET_LEN;
use escape_policy::Batch;
use escape_proto::v1;
use escape_sim::Observation;

/// A mask byte is the fraction of the interval x this (so 250 = the whole interval).
pub const MASK_SCALE: f32 = 250.0;

pub fn q16(x: f32) -> u16 {
    (x.clamp(0.0, 1.0) * 65535.0).round() as u16
}
pub fn q8(x: f32) -> u8 {
    (x.clamp(0.0, 1.0) * MASK_SCALE).round() as u8
}

/// An observation in wire form.
pub fn observation(o: &Observation) -> v1::Observation {
    let mut lidar = Vec::with_capacity(o.lidar.len() * 2);
    for &x in &o.lidar {
        lidar.extend_from_slice(&q16(x).to_le_bytes());
    }
    v1::Observation {
        lidar_q16: lidar.into(),
        target: o.target.to_vec(),
        mask_q8: o.mask.iter().map(|&m| q8(m)).collect::<Vec<u8>>().into(),
    }
}

fn lidar_f32(bytes: &[u8], out: &mut Vec<f32>) {
    out.extend(bytes.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]]) as f32 / 65535.0));
}

/// Why a sampled batch was not decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SampleError {
    /// The replay holds transitions of another sensor or action table: nothing it sends
    /// can be learned from.
    #[error(
        "the replay holds {beams} beams and {actions} actions, this learner's config has {want_beams} and {want_actions}"
    )]
    Shape { beams: u32, actions: u32, want_beams: usize, want_actions: usize },
    /// One answer is malformed (a field of the wrong length for its size).
    #[error("sample batch field {field} has {got} values, a batch of {size} wants {want}")]
    Length { field: &'static str, got: usize, want: usize, size: u32 },
}

/// A sampled batch as the learner's host vectors; checks the shape against `beams` and
/// `actions` (a replay configured for another sensor is refused, not misread) and every
/// field's length against the batch's size.
pub fn batch(b: &v1::SampleBatch, beams: usize, actions: usize) -> Result<Batch, SampleError> {
    let n = b.size as usize;
    if b.beams as usize != beams || b.actions as usize != actions {
        return Err(SampleError::Shape {
            beams: b.beams,
            actions: b.actions,
            want_beams: beams,
            want_actions: actions,
        });
    }
    let lens = [
        ("lidar_q16", b.lidar_q16.len(), n * beams * 2),
        ("next_lidar_q16", b.next_lidar_q16.len(), n * beams * 2),
        ("target", b.target.len(), n * TARGET_LEN),
        ("next_target", b.next_target.len(), n * TARGET_LEN),
        ("mask_q8", b.mask_q8.len(), n * actions),
        ("next_mask_q8", b.next_mask_q8.len(), n * actions),
        ("action", b.action.len(), n),
        ("reward", b.reward.len(), n),
        ("terminated", b.terminated.len(), n),
    ];
    for (field, got, want) in lens {
        if got != want {
            return Err(SampleError::Length { field, got, want, size: b.size });
        }
    }
    Ok(decode(Parts {
        size: n,
        lidar_q16: &b.lidar_q16,
        next_lidar_q16: &b.next_lidar_q16,
        target: &b.target,
        next_target: &b.next_target,
        mask_q8: &b.mask_q8,
        next_mask_q8: &b.next_mask_q8,
        action: &b.action,
        reward: &b.reward,
        terminated: &b.terminated,
    }))
}

/// A batch sampled from a table in this process.
pub fn columns(c: &crate::table::Columns) -> Batch {
    decode(Parts {
        size: c.size,
        lidar_q16: &c.lidar_q16,
        next_lidar_q16: &c.next_lidar_q16,
        target: &c.target,
        next_target: &c.next_target,
        mask_q8: &c.mask_q8,
        next_mask_q8: &c.next_mask_q8,
        action: &c.action,
        reward: &c.reward,
        terminated: &c.terminated,
    })
}

/// A batch's columns in their stored form.
struct Parts<'a> {
    size: usize,
    lidar_q16: &'a [u8],
    next_lidar_q16: &'a [u8],
    target: &'a [f32],
    next_target: &'a [f32],
    mask_q8: &'a [u8],
    next_mask_q8: &'a [u8],
    action: &'a [u8],
    reward: &'a [f32],
    terminated: &'a [u8],
}

fn decode(p: Parts<'_>) -> Batch {
    let mut out = Batch { size: p.size, ..Batch::default() };
    out.lidar.reserve(p.lidar_q16.len() / 2);
    out.next_lidar.reserve(p.next_lidar_q16.len() / 2);
    lidar_f32(p.lidar_q16, &mut out.lidar);
    lidar_f32(p.next_lidar_q16, &mut out.next_lidar);
    out.target = p.target.to_vec();
    out.next_target = p.next_target.to_vec();
    out.mask = p.mask_q8.iter().map(|&m| m as f32 / MASK_SCALE).collect();
    out.next_mask = p.next_mask_q8.iter().map(|&m| m as f32 / MASK_SCALE).collect();
    out.action = p.action.iter().map(|&a| a as i64).collect();
    out.reward = p.reward.to_vec();
    out.terminated = p.terminated.iter().map(|&t| t as f32).collect();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantisation_round_trips_within_its_step() {
        let o = Observation {
            lidar: vec![0.0, 0.25, 1.0, 0.123456],
            target: [0.5, 1.0, 0.0, -1.0, 0.0],
            mask: vec![0.0, 0.5, 1.0],
        };
        let w = observation(&o);
        assert_eq!(w.lidar_q16.len(), 8);
        let mut l = Vec::new();
        lidar_f32(&w.lidar_q16, &mut l);
        for (a, b) in l.iter().zip(&o.lidar) {
            assert!((a - b).abs() <= 0.5 / 65535.0 + 1e-7, "{a} {b}");
        }
        assert_eq!(&w.mask_q8[..], &[0, 125, 250]);
    }
}
