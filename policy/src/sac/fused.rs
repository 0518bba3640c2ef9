//! [`Sac::update`] on the CPU through the hand-written network passes of [`crate::fused`]:
//! the row losses of [`super::losses`] (the same equations as the autodiff path's tensor
//! losses) give each network's output gradient, the passes its parameters' gradient, and
//! burn's optimisers (Adam, the same clipping) step with them, so the parameters, the
//! optimiser states and the checkpoint format are exactly the autodiff path's.

use super::losses::{ActorRows, actor_loss_rows, critic_loss_rows, masked_policy_rows, td_target_rows};
use super::{Critics, Sac, UpdateStats, polyak};
use crate::batch::Batch;
use crate::config::{ObservationShape, PolicyConfig};
use crate::fused::{Cache, Net, Unsupported};
use crate::network::PolicyNet;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};

/// What the update keeps between calls: the five networks' flat parameters, the forward
/// caches and the gradients, so that an update allocates little.
#[derive(Default)]
pub struct Scratch {
    actor: Option<Net>,
    q1: Option<Net>,
    q2: Option<Net>,
    t1: Option<Net>,
    t2: Option<Net>,
    c_q1: Cache,
    c_q2: Cache,
    c_actor: Cache,
    c_next: Cache,
    g_actor: Vec<f32>,
    g_q1: Vec<f32>,
    g_q2: Vec<f32>,
}

/// Reads `net` into `slot`, reusing its buffer.
fn refresh(
    slot: &mut Option<Net>,
    net: &PolicyNet,
    config: &PolicyConfig,
    shape: &ObservationShape,
) -> Result<(), Unsupported> {
    let params = slot.take().map(Net::into_buffer).unwrap_or_default();
    *slot = Some(Net::read_into(net, config, shape, params)?);
    Ok(())
}

/// What the critics' side hands the actor's side once its forward passes are done.
struct Handover<'s> {
    /// min(Q1, Q2) on the batch's states, for the actor's loss.
    q_min: Vec<f32>,
    /// The second critic and its forward pass: its backward pass runs on the actor's side.
    q2: &'s Net,
    c_q2: &'s mut Cache,
    /// The actor's forward pass on the batch's states, run on the critics' side.
    c_actor: &'s mut Cache,
}

/// Why [`update`] left an update to the autodiff path (nothing changed by it).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Fallback {
    /// The batch is not of the shape the networks take: a buffer of another length, or an
    /// action outside `0..actions`.
    #[error(
        "the batch is not of the networks' shape (a buffer of another length, or an action out of range)"
    )]
    Batch,
    /// A network is not one these passes compute (GELU, dropout, another structure).
    #[error(transparent)]
    Networks(#[from] Unsupported),
    /// A side of the update ended without a result and without a refusal, or handed back
    /// none of what it was asked for: not reachable by any input (a bug to report); nothing
    /// was changed, and the caller takes the autodiff path as for the others.
    #[error("a side of the fused update stopped without a cause")]
    Stopped,
}

/// One SAC update of `sac` on `batch` with the gradients computed here, the optimisers'
/// steps, the temperature's and the Polyak averaging as in [`Sac::update_autodiff`].
/// An error (nothing changed) where this module does not cover the networks or the batch is
/// not of the shape they take: the caller then takes the autodiff path.
pub fn update(sac: &mut Sac, batch: &Batch) -> Result<UpdateStats, Fallback> {
    run(sac, batch, true).map(|(stats, _)| stats)
}

/// Whether `batch` has the lengths and the actions networks of `shape` take.
fn fits(shape: &ObservationShape, batch: &Batch) -> bool {
    let (b, a) = (batch.size, shape.actions);
    b > 0
        && batch.lidar.len() == b * shape.beams
        && batch.next_lidar.len() == b * shape.beams
        && batch.target.len() == b * shape.target
        && batch.next_target.len() == b * shape.target
        && batch.mask.len() == b * a
        && batch.next_mask.len() == b * a
        && batch.reward.len() == b
        && batch.terminated.len() == b
        && batch.action.len() == b
        && batch.action.iter().all(|&x| x >= 0 && (x as usize) < a)
}

/// The gradients one update would step with, the networks unchanged.
pub struct Gradients {
    /// Both critics' (one optimiser steps them).
    pub critics: GradientsParams,
    pub actor: GradientsParams,
    pub temperature: GradientsParams,
}

/// What [`update`] would do to `sac` on `batch`, without doing it: its gradients and its
/// figures (for tests against burn's autodiff).
pub fn gradients(sac: &mut Sac, batch: &Batch) -> Result<(UpdateStats, Gradients), Fallback> {
    let (stats, grads) = run(sac, batch, false)?;
    grads.map(|g| (stats, g)).ok_or(Fallback::Stopped)
}

/// [`run_fitted`] on a batch of the networks' shape; an error, nothing changed, otherwise or
/// where a network is not one these passes read.
fn run(sac: &mut Sac, batch: &Batch, step: bool) -> Result<(UpdateStats, Option<Gradients>), Fallback> {
    if !fits(&sac.shape, batch) {
        return Err(Fallback::Batch);
    }
    run_fitted(sac, batch, step)
}

/// The update, split over two threads so that both cores stay busy. The critics' side
/// runs both critics' forward passes and the actor's on the batch's states while the actor's
/// side runs the three on the next states for the TD target; then the critics' side runs the
/// first critic's backward pass, the critics' optimiser step and the targets' averaging, and
/// the actor's side the second critic's backward pass (from the forward pass the critics'
/// side handed over), then the actor's and the temperature's. Both sides do about the same
/// work; the order of operations on each network is that of the sequential update. `batch`
/// has passed [`fits`]. Each side reads (and checks) the networks it uses first, the
/// actor before both: a network the passes do not compute stops both sides before either
/// steps, nothing changed.
fn run_fitted(
    sac: &mut Sac,
    batch: &Batch,
    step: bool,
) -> Result<(UpdateStats, Option<Gradients>), Fallback> {
    let (b, shape, cfg) = (batch.size, sac.shape, sac.config.clone());
    let a = shape.actions;
    let device = Device::flex();
    let alpha = sac.temperature.alpha();
    let s = &mut sac.scratch;
    refresh(&mut s.actor, &sac.actor, &cfg, &shape)?;
    let Scratch { actor, q1, q2, t1, t2, c_q1, c_q2, c_actor, c_next, g_actor, g_q1, g_q2 } = s;
    let actor: &Net = actor.as_ref().ok_or(Fallback::Stopped)?;
    // What stopped a side: a network it read that the passes do not compute.
    let (mut refused_c, mut refused_a) = (None, None);
    let (refused_c_ref, refused_a_ref) = (&mut refused_c, &mut refused_a);
    let now = [&batch.lidar[..], &batch.target[..], &batch.mask[..]];
    let next = [&batch.next_lidar[..], &batch.next_target[..], &batch.next_mask[..]];
    let (hand_tx, hand_rx) = std::sync::mpsc::sync_channel::<Handover>(1);
    let (y_tx, y_rx) = std::sync::mpsc::sync_channel::<Vec<f32>>(1);
    let (back_tx, back_rx) = std::sync::mpsc::sync_channel::<(&mut Vec<f32>, f32)>(1);
    let targets = &sac.targets;
    let (critics, critic_opt) = (&mut sac.critics, &mut sac.critic_opt);
    let (actor_net, actor_opt) = (&mut sac.actor, &mut sac.actor_opt);
    let (temperature, alpha_opt) = (&mut sac.temperature, &mut sac.alpha_opt);
    let (cfg, dev_c, dev_a) = (&cfg, device.clone(), device);

    let (critic_side, actor_side) = std::thread::scope(|scope| {
        let critic_side = scope.spawn(move || {
            // Each side reads the parameters it uses (burn's tensors into flat vectors).
            if let Err(e) =
                refresh(q1, &critics.q1, cfg, &shape).and_then(|_| refresh(q2, &critics.q2, cfg, &shape))
            {
                *refused_c_ref = Some(e);
                return None;
            }
            let q1: &Net = q1.as_ref()?;
            let q2: &Net = (*q2).as_ref()?;
            q1.forward(now, b, c_q1);
            q2.forward(now, b, c_q2);
            let q_mean = c_q1.out.iter().sum::<f32>() / (b * a) as f32;
            let q_min: Vec<f32> = c_q1.out.iter().zip(&c_q2.out).map(|(x, y)| x.min(*y)).collect();
            actor.forward(now, b, c_actor);
            // The other side waits for this; if it has gone (a panic there), the join
            // reports it.
            hand_tx.send(Handover { q_min, q2, c_q2, c_actor }).ok()?;
            let y = y_rx.recv().ok()?;
            let (loss1, dout) = critic_loss_rows(&c_q1.out, &batch.action, &y, a);
            q1.backward(now, &dout, c_q1, g_q1);
            let (g_q2, loss2) = back_rx.recv().ok()?;
            let mut grads = GradientsParams::new();
            q1.register(g_q1, &mut grads, &dev_c);
            q2.register(g_q2, &mut grads, &dev_c);
            if !step {
                return Some((loss1 + loss2, q_mean, Some(grads), None));
            }
            *critics = critic_opt.step(cfg.lr, critics.clone(), grads);
            let averaged = Critics {
                q1: polyak(targets.q1.clone(), &critics.q1, cfg.tau),
                q2: polyak(targets.q2.clone(), &critics.q2, cfg.tau),
            };
            Some((loss1 + loss2, q_mean, None, Some(averaged)))
        });
        let actor_side = scope.spawn(move || {
            if let Err(e) =
                refresh(t1, &targets.q1, cfg, &shape).and_then(|_| refresh(t2, &targets.q2, cfg, &shape))
            {
                *refused_a_ref = Some(e);
                return None;
            }
            let (t1, t2) = (t1.as_ref()?, t2.as_ref()?);
            // Target: y = r + gamma (1 - terminated) V(s'), no gradient.
            actor.forward(next, b, c_next);
            let (np, nlp) = masked_policy_rows(&c_next.out, &batch.next_mask, a, cfg.masking);
            t1.forward(next, b, c_next);
            let tq1 = c_next.out.clone();
            t2.forward(next, b, c_next);
            let y = td_target_rows(
                &np,
                &nlp,
                &tq1,
                &c_next.out,
                &batch.reward,
                &batch.terminated,
                alpha,
                cfg.gamma,
            );
            let _ = y_tx.send(y.clone());
            let hand = hand_rx.recv().ok()?;

            // The second critic's backward pass.
            let (loss2, dout) = critic_loss_rows(&hand.c_q2.out, &batch.action, &y, a);
            hand.q2.backward(now, &dout, hand.c_q2, g_q2);
            back_tx.send((g_q2, loss2)).ok()?;

            // Actor and temperature, against the critics before their step.
            let (p, lp) = masked_policy_rows(&hand.c_actor.out, &batch.mask, a, cfg.masking);
            let ActorRows { loss, entropy, dlogits, dlog_alpha } = actor_loss_rows(
                &p,
                &lp,
                &hand.q_min,
                &batch.mask,
                a,
                cfg.masking,
                alpha,
                cfg.target_entropy_ratio,
            );
            actor.backward(now, &dlogits, hand.c_actor, g_actor);
            let mut actor_grads = GradientsParams::new();
            actor.register(g_actor, &mut actor_grads, &dev_a);
            let mut alpha_grads = GradientsParams::new();
            alpha_grads.register::<1>(
                temperature.log_alpha.id,
                Tensor::from_data(TensorData::new(vec![dlog_alpha], [1]), &dev_a),
            );
            let grads = if step {
                *actor_net = actor_opt.step(cfg.lr, actor_net.clone(), actor_grads);
                *temperature = alpha_opt.step(cfg.lr, temperature.clone(), alpha_grads);
                None
            } else {
                Some((actor_grads, alpha_grads))
            };
            Some((loss, entropy, grads))
        });
        (critic_side.join(), actor_side.join())
    });
    let critic_side = critic_side.unwrap_or_else(|e| std::panic::resume_unwind(e));
    let actor_side = actor_side.unwrap_or_else(|e| std::panic::resume_unwind(e));
    // A side stops early only where a network it read is not one the passes compute,
    // before either side has stepped (the other then stops at its channel): the caller
    // takes the autodiff path.
    if let Some(e) = refused_c.or(refused_a) {
        return Err(Fallback::Networks(e));
    }
    let ((c_value, q_mean, critic_grads, averaged), (a_value, h_mean, actor_grads)) =
        critic_side.zip(actor_side).ok_or(Fallback::Stopped)?;
    let stats = UpdateStats { critic_loss: c_value, actor_loss: a_value, alpha, entropy: h_mean, q_mean };
    if !step {
        let (critics, (actor, temperature)) = critic_grads.zip(actor_grads).ok_or(Fallback::Stopped)?;
        return Ok((stats, Some(Gradients { critics, actor, temperature })));
    }
    sac.targets = averaged.ok_or(Fallback::Stopped)?;
    sac.updates += 1;
    Ok((stats, None))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::PolicyConfig;

    /// A network the passes do not compute although the config says they do (a post-norm
    /// layer in the second critic): refused by its structure on the critics' side, nothing
    /// changed, and [`Sac::update`] takes the autodiff path and counts it.
    #[test]
    fn a_network_refused_by_its_structure_changes_nothing_and_falls_back() {
        let shape = ObservationShape { beams: 12, target: 5, actions: 6 };
        let config = PolicyConfig { d_model: 16, d_ff: 16, hidden: 8, ..PolicyConfig::default() };
        let mut sac = Sac::seeded(config, shape, 1);
        sac.critics.q2.encoder.layers[0].norm_first = false;
        let b = 4;
        let batch = Batch {
            size: b,
            lidar: vec![0.5; b * shape.beams],
            target: vec![0.1; b * shape.target],
            mask: vec![1.0; b * shape.actions],
            action: vec![1; b],
            reward: vec![0.0; b],
            terminated: vec![0.0; b],
            next_lidar: vec![0.4; b * shape.beams],
            next_target: vec![0.2; b * shape.target],
            next_mask: vec![1.0; b * shape.actions],
        };
        let before = crate::weights::record_bytes(&sac.actor).unwrap();
        let e = update(&mut sac, &batch).err();
        assert!(matches!(&e, Some(Fallback::Networks(u)) if u.0.contains("post-norm")), "{e:?}");
        assert_eq!(sac.updates, 0, "a refused fused update changes nothing");
        let after = crate::weights::record_bytes(&sac.actor).unwrap();
        assert_eq!(before, after, "the actor is as it was");
        sac.update(&batch);
        assert_eq!((sac.updates, sac.fused_fallbacks), (1, 1));
    }
}
