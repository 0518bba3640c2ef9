//! The losses of discrete SAC, each equation of [`crate::sac`]'s list written twice, side by
//! side: on burn tensors (the autodiff path differentiates these) and on host rows with its
//! gradient written out (the fused path, [`crate::sac::fused`], steps with those). A change
//! to one is a change to its neighbour; `policy/tests/fused.rs` holds the two to the same
//! numbers, gradient by gradient.

use super::INVALID_LOGIT;
use burn::tensor::activation::{log_softmax, softmax};
use burn::tensor::{Bool, Device, Int, Tensor};

// ---------------------------------------------------------------------------------------
// pi(.|s) = softmax over the valid actions.

/// (pi, log pi) of `logits`, invalid actions (where `valid` is false) at probability 0.
pub fn masked_policy(logits: Tensor<2>, valid: Option<Tensor<2, Bool>>) -> (Tensor<2>, Tensor<2>) {
    let l = match valid {
        Some(v) => logits.mask_fill(v.bool_not(), INVALID_LOGIT),
        None => logits,
    };
    (softmax(l.clone(), 1), log_softmax(l, 1))
}

/// [`masked_policy`] on rows of `a` logits: `(pi, log pi)`, invalid actions (`mask <= 0`,
/// with `masking`) at probability 0.
pub fn masked_policy_rows(logits: &[f32], mask: &[f32], a: usize, masking: bool) -> (Vec<f32>, Vec<f32>) {
    let mut p = vec![0.0; logits.len()];
    let mut lp = vec![0.0; logits.len()];
    for ((l, m), (pr, lpr)) in logits
        .chunks_exact(a)
        .zip(mask.chunks_exact(a))
        .zip(p.chunks_exact_mut(a).zip(lp.chunks_exact_mut(a)))
    {
        for j in 0..a {
            lpr[j] = if masking && m[j] <= 0.0 { INVALID_LOGIT } else { l[j] };
        }
        let max = lpr.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut z = 0.0;
        for j in 0..a {
            pr[j] = (lpr[j] - max).exp();
            z += pr[j];
        }
        let lz = z.ln();
        for j in 0..a {
            pr[j] /= z;
            lpr[j] = lpr[j] - max - lz;
        }
    }
    (p, lp)
}

// ---------------------------------------------------------------------------------------
// y = r + gamma (1 - terminated) V(s'), V(s') = sum_a pi (min(Q1', Q2') - alpha log pi).

/// V(s) = sum_a pi (q - alpha log pi), per row: [B].
pub fn soft_value(probs: Tensor<2>, log_probs: Tensor<2>, q: Tensor<2>, alpha: f32) -> Tensor<1> {
    let b = probs.dims()[0];
    (probs * (q - log_probs.mul_scalar(alpha))).sum_dim(1).reshape([b])
}

/// y = r + gamma (1 - terminated) V(s').
pub fn td_target(reward: Tensor<1>, terminated: Tensor<1>, next_value: Tensor<1>, gamma: f32) -> Tensor<1> {
    reward + terminated.neg().add_scalar(1.0).mul(next_value).mul_scalar(gamma)
}

/// [`td_target`] of [`soft_value`] on rows: `pi`, `log pi` of the next states, the target
/// critics' values `tq1`, `tq2` there, all [B, A].
#[allow(clippy::too_many_arguments)]
pub fn td_target_rows(
    pi: &[f32],
    log_pi: &[f32],
    tq1: &[f32],
    tq2: &[f32],
    reward: &[f32],
    terminated: &[f32],
    alpha: f32,
    gamma: f32,
) -> Vec<f32> {
    let a = pi.len() / reward.len().max(1);
    (0..reward.len())
        .map(|r| {
            let v: f32 = (r * a..(r + 1) * a).map(|j| pi[j] * (tq1[j].min(tq2[j]) - alpha * log_pi[j])).sum();
            reward[r] + (1.0 - terminated[r]) * v * gamma
        })
        .collect()
}

// ---------------------------------------------------------------------------------------
// Critics: 0.5 (Q_i(s, a) - y)^2.

/// mean 0.5 (Q(s, a) - y)^2.
pub fn critic_loss(q: Tensor<2>, actions: Tensor<1, Int>, y: Tensor<1>) -> Tensor<1> {
    let b = q.dims()[0];
    let qa: Tensor<1> = q.gather(1, actions.reshape([b, 1])).reshape([b]);
    (qa - y).powi_scalar(2).mean().mul_scalar(0.5)
}

/// [`critic_loss`] on rows of `a` values: `(0.5 mean (Q(s, a) - y)^2, its gradient at Q)`.
pub fn critic_loss_rows(q: &[f32], action: &[i64], y: &[f32], a: usize) -> (f32, Vec<f32>) {
    let b = y.len();
    let mut dq = vec![0.0f32; b * a];
    let mut sum = 0.0f32;
    for r in 0..b {
        let at = r * a + action[r] as usize;
        let e = q[at] - y[r];
        sum += e * e;
        dq[at] = e / b as f32;
    }
    (0.5 * sum / b as f32, dq)
}

// ---------------------------------------------------------------------------------------
// Actor: sum_a pi (alpha log pi - min(Q1, Q2)); temperature: log_alpha (H - H_target).

/// mean sum_a pi (alpha log pi - q).
pub fn actor_loss(probs: Tensor<2>, log_probs: Tensor<2>, q: Tensor<2>, alpha: f32) -> Tensor<1> {
    (probs * (log_probs.mul_scalar(alpha) - q)).sum_dim(1).mean()
}

/// H(pi) = -sum_a pi log pi, per row: [B].
pub fn entropy(probs: Tensor<2>, log_probs: Tensor<2>) -> Tensor<1> {
    let b = probs.dims()[0];
    (probs * log_probs).sum_dim(1).neg().reshape([b])
}

/// Per-row target entropy: ratio * ln(max(valid actions, 1)) (all actions without masking).
pub fn target_entropy(
    valid: Option<Tensor<2, Bool>>,
    rows: usize,
    actions: usize,
    ratio: f32,
    device: &Device,
) -> Tensor<1> {
    let counts: Tensor<1> = match valid {
        Some(v) => v.float().sum_dim(1).reshape([rows]),
        None => Tensor::full([rows], actions as f32, device),
    };
    counts.clamp_min(1.0).log().mul_scalar(ratio)
}

/// [`target_entropy`] on rows of `a` mask values.
pub fn target_entropy_rows(mask: &[f32], a: usize, masking: bool, ratio: f32) -> Vec<f32> {
    mask.chunks_exact(a)
        .map(|m| {
            let count = if masking { m.iter().filter(|v| **v > 0.0).count() } else { a };
            (count.max(1) as f32).ln() * ratio
        })
        .collect()
}

/// The actor's and the temperature's losses on rows, with their gradients.
pub struct ActorRows {
    /// [`actor_loss`].
    pub loss: f32,
    /// mean H(pi).
    pub entropy: f32,
    /// d loss / d logits, [B, A]: 0 at the masked actions (their logits are constants).
    pub dlogits: Vec<f32>,
    /// d/d log_alpha of log_alpha mean(H - H_target): mean(H - H_target).
    pub dlog_alpha: f32,
}

/// [`actor_loss`], [`entropy`] and the temperature's gradient on rows: `pi`, `log pi` at the
/// batch's states, `q_min` = min(Q1, Q2) there (the critics before their step), `mask`.
/// d/dlogit_j of sum_a pi_a f_a (f = alpha log pi - q) is pi_j (f_j - sum_a pi_a f_a).
#[allow(clippy::too_many_arguments)]
pub fn actor_loss_rows(
    pi: &[f32],
    log_pi: &[f32],
    q_min: &[f32],
    mask: &[f32],
    a: usize,
    masking: bool,
    alpha: f32,
    target_entropy_ratio: f32,
) -> ActorRows {
    let b = pi.len() / a;
    let mut dlogits = vec![0.0f32; b * a];
    let (mut loss, mut h_sum, mut gap) = (0.0f32, 0.0f32, 0.0f32);
    let h_target = target_entropy_rows(mask, a, masking, target_entropy_ratio);
    for (r, h_target) in h_target.iter().enumerate() {
        let row = r * a..(r + 1) * a;
        let (mut lb, mut h) = (0.0f32, 0.0f32);
        for j in row.clone() {
            lb += pi[j] * (alpha * log_pi[j] - q_min[j]);
            h -= pi[j] * log_pi[j];
        }
        for j in row {
            if !masking || mask[j] > 0.0 {
                dlogits[j] = pi[j] * ((alpha * log_pi[j] - q_min[j]) - lb) / b as f32;
            }
        }
        loss += lb;
        h_sum += h;
        gap += h - h_target;
    }
    let n = b.max(1) as f32;
    ActorRows { loss: loss / n, entropy: h_sum / n, dlogits, dlog_alpha: gap / n }
}
