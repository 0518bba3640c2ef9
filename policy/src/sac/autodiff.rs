//! [`Sac::update`] through burn's autodiff: the tensor losses of [`super::losses`] on the
//! networks' forward passes, differentiated by burn; any device.

use super::losses::{actor_loss, critic_loss, entropy, masked_policy, soft_value, target_entropy, td_target};
use super::{ObsTensors, Sac, UpdateStats, polyak};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Int, Tensor, TensorData};

impl Sac {
    /// [`Sac::update`] through burn's autodiff, whatever [`Sac::fused`] says.
    ///
    /// The critics' side and the actor's side run on two threads: the actor is trained
    /// against the critics' values from before this update's critic step, and the TD target
    /// needs only the pre-update actor and the target critics, so the two halves meet only
    /// to swap two small tensors (min Q on the batch's states one way, the TD target the
    /// other). The numbers are the same as in the sequential order; on two cores an update
    /// takes 56% as long (BENCHMARKS.md).
    #[expect(clippy::expect_used, reason = "both sides are computed from one batch")]
    pub fn update_autodiff(&mut self, batch: &crate::batch::Batch) -> UpdateStats {
        let (b, shape, dev) = (batch.size, self.shape, self.device.clone());
        let cfg = self.config.clone();
        let alpha = self.temperature.alpha();
        // No-grad copies on the inner device for the passes that need no gradient.
        let actor_before = self.actor.valid();
        let targets = (self.targets.q1.valid(), self.targets.q2.valid());
        let inner = actor_before.devices().first().cloned().unwrap_or_else(Device::flex);
        let obs = ObsTensors::new(&batch.lidar, &batch.target, &batch.mask, b, &shape, &dev);
        let actions: Tensor<1, Int> = Tensor::from_data(TensorData::new(batch.action.clone(), [b]), &dev);
        let (q_tx, q_rx) = std::sync::mpsc::sync_channel::<TensorData>(1);
        let (y_tx, y_rx) = std::sync::mpsc::sync_channel::<TensorData>(1);
        let (critics, critic_opt) = (&mut self.critics, &mut self.critic_opt);
        let (actor, actor_opt) = (&mut self.actor, &mut self.actor_opt);
        let (temperature, alpha_opt) = (&mut self.temperature, &mut self.alpha_opt);
        let (obs, cfg, batch) = (&obs, &cfg, batch);
        let (dev_c, dev_a) = (dev.clone(), dev.clone());

        let (critic_side, actor_side) = std::thread::scope(|scope| {
            let critic_side = scope.spawn(move || {
                let dev = dev_c;
                let q1 = critics.q1.forward(obs.lidar.clone(), obs.target.clone(), obs.mask.clone());
                let q2 = critics.q2.forward(obs.lidar.clone(), obs.target.clone(), obs.mask.clone());
                let q_mean = q1.clone().mean().into_scalar::<f32>();
                // The other side waits for this; if it has gone (a panic there), the join
                // below reports it.
                let _ = q_tx.send(q1.clone().min_pair(q2.clone()).detach().into_data());
                let y = y_rx.recv().ok()?;
                let y: Tensor<1> = Tensor::from_data(y, &dev);
                let c_loss = critic_loss(q1, actions.clone(), y.clone()) + critic_loss(q2, actions, y);
                let c_value = c_loss.clone().into_scalar::<f32>();
                let grads = GradientsParams::from_grads(c_loss.backward(), &*critics);
                *critics = critic_opt.step(cfg.lr, critics.clone(), grads);
                Some((c_value, q_mean))
            });
            let actor_side = scope.spawn(move || {
                let dev = dev_a;
                // Target: y = r + gamma (1 - terminated) V(s'), no gradient.
                let next = ObsTensors::new(
                    &batch.next_lidar,
                    &batch.next_target,
                    &batch.next_mask,
                    b,
                    &shape,
                    &inner,
                );
                let reward: Tensor<1> = Tensor::from_data(TensorData::new(batch.reward.clone(), [b]), &inner);
                let terminated: Tensor<1> =
                    Tensor::from_data(TensorData::new(batch.terminated.clone(), [b]), &inner);
                let logits_next =
                    actor_before.forward(next.lidar.clone(), next.target.clone(), next.mask.clone());
                let (np, nlp) = masked_policy(logits_next, cfg.masking.then(|| next.valid()));
                let tq1 = targets.0.forward(next.lidar.clone(), next.target.clone(), next.mask.clone());
                let tq2 = targets.1.forward(next.lidar.clone(), next.target.clone(), next.mask.clone());
                let v_next = soft_value(np, nlp, tq1.min_pair(tq2), alpha);
                let _ = y_tx.send(td_target(reward, terminated, v_next, cfg.gamma).into_data());

                // Actor, against the critics' values before their step.
                let valid = cfg.masking.then(|| obs.valid());
                let logits_now = actor.forward(obs.lidar.clone(), obs.target.clone(), obs.mask.clone());
                let (p, lp) = masked_policy(logits_now, valid.clone());
                let q_min: Tensor<2> = Tensor::from_data(q_rx.recv().ok()?, &dev);
                let a_loss = actor_loss(p.clone(), lp.clone(), q_min, alpha);
                let a_value = a_loss.clone().into_scalar::<f32>();
                let grads = GradientsParams::from_grads(a_loss.backward(), &*actor);
                *actor = actor_opt.step(cfg.lr, actor.clone(), grads);

                // The temperature's loss, on the policy's entropy at these states.
                let h = entropy(p.detach(), lp.detach());
                let h_mean = h.clone().mean().into_scalar::<f32>();
                let h_target = target_entropy(valid, b, shape.actions, cfg.target_entropy_ratio, &dev);
                let t_loss = (temperature.log_alpha.val() * (h - h_target).mean()).sum();
                let grads = GradientsParams::from_grads(t_loss.backward(), &*temperature);
                *temperature = alpha_opt.step(cfg.lr, temperature.clone(), grads);
                Some((a_value, h_mean))
            });
            (critic_side.join(), actor_side.join())
        });
        let critic_side = critic_side.unwrap_or_else(|e| std::panic::resume_unwind(e));
        let actor_side = actor_side.unwrap_or_else(|e| std::panic::resume_unwind(e));
        let ((c_value, q_mean), (a_value, h_mean)) = critic_side.zip(actor_side).expect(
            "one side of the SAC update stopped without a panic, which only a panic on the other side causes",
        );
        self.targets = polyak(self.targets.clone(), &self.critics, cfg.tau);
        self.updates += 1;
        UpdateStats { critic_loss: c_value, actor_loss: a_value, alpha, entropy: h_mean, q_mean }
    }
}
