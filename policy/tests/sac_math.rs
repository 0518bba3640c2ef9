//! The SAC pieces against numbers computed by hand (in f64, here, independently of burn).

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use escape_policy::sac::{
    actor_loss, critic_loss, entropy, masked_policy, soft_value, target_entropy, td_target,
};

fn dev() -> Device {
    Device::flex()
}

fn t2(v: &[f32], r: usize, c: usize) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v.to_vec(), [r, c]), &dev())
}

fn t1(v: &[f32]) -> Tensor<1> {
    Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), &dev())
}

fn vals<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn close(a: &[f32], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert!((*x as f64 - y).abs() < tol, "{a:?} vs {b:?}");
    }
}

/// Softmax over the valid entries of a row, by hand.
fn softmax_masked(logits: &[f64], valid: &[bool]) -> Vec<f64> {
    let m = logits.iter().zip(valid).filter(|(_, v)| **v).map(|(l, _)| *l).fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = logits.iter().zip(valid).map(|(l, v)| if *v { (l - m).exp() } else { 0.0 }).collect();
    let s: f64 = e.iter().sum();
    e.iter().map(|x| x / s).collect()
}

#[test]
fn masked_softmax_value_target_and_losses_by_hand() {
    // Two states, three actions; action 2 is invalid in state 0.
    let logits = [1.0, 2.0, 3.0, 0.5, -0.5, 0.0];
    let valid = [true, true, false, true, true, true];
    let q = [1.0, 3.0, 10.0, -1.0, 0.0, 2.0];
    let alpha = 0.5f64;

    let valid_t: Tensor<2, Bool> = Tensor::from_data(TensorData::new(valid.to_vec(), [2, 3]), &dev());
    let (p, lp) = masked_policy(t2(&logits.map(|x| x as f32), 2, 3), Some(valid_t.clone()));
    let mut want_p = softmax_masked(&logits[..3], &valid[..3]);
    want_p.extend(softmax_masked(&logits[3..], &valid[3..]));
    close(&vals(p.clone()), &want_p, 1e-6);
    assert_eq!(vals(p.clone())[2], 0.0, "the invalid action has probability exactly 0");

    // V = sum pi (q - alpha log pi), invalid terms contribute nothing.
    let want_v: Vec<f64> = (0..2)
        .map(|r| {
            (0..3)
                .filter(|&a| valid[r * 3 + a])
                .map(|a| {
                    let pi = want_p[r * 3 + a];
                    pi * (q[r * 3 + a] - alpha * pi.ln())
                })
                .sum()
        })
        .collect();
    let v = soft_value(p.clone(), lp.clone(), t2(&q.map(|x| x as f32), 2, 3), alpha as f32);
    close(&vals(v.clone()), &want_v, 1e-5);

    // y = r + gamma (1 - terminated) V: the terminated row does not bootstrap.
    let y = td_target(t1(&[1.0, -0.5]), t1(&[0.0, 1.0]), v, 0.9);
    close(&vals(y.clone()), &[1.0 + 0.9 * want_v[0], -0.5], 1e-5);

    // Critic loss: mean 0.5 (Q(s, a) - y)^2 at actions [1, 2].
    let actions: Tensor<1, Int> = Tensor::from_data(TensorData::new(vec![1i64, 2], [2]), &dev());
    let yv = vals(y.clone());
    let want_c = 0.5 * ((q[1] - yv[0] as f64).powi(2) + (q[5] - yv[1] as f64).powi(2)) / 2.0;
    close(&vals(critic_loss(t2(&q.map(|x| x as f32), 2, 3), actions, y)), &[want_c], 1e-4);

    // Actor loss: mean sum pi (alpha log pi - q).
    let want_a: f64 = (0..2)
        .map(|r| {
            (0..3)
                .filter(|&a| valid[r * 3 + a])
                .map(|a| {
                    let pi = want_p[r * 3 + a];
                    pi * (alpha * pi.ln() - q[r * 3 + a])
                })
                .sum::<f64>()
        })
        .sum::<f64>()
        / 2.0;
    close(
        &vals(actor_loss(p.clone(), lp.clone(), t2(&q.map(|x| x as f32), 2, 3), alpha as f32)),
        &[want_a],
        1e-5,
    );

    // Entropy and its per-state target 0.5 ln(valid actions).
    let want_h: Vec<f64> = (0..2)
        .map(|r| {
            -(0..3)
                .filter(|&a| valid[r * 3 + a])
                .map(|a| want_p[r * 3 + a] * want_p[r * 3 + a].ln())
                .sum::<f64>()
        })
        .collect();
    close(&vals(entropy(p, lp)), &want_h, 1e-5);
    close(&vals(target_entropy(Some(valid_t), 2, 3, 0.5, &dev())), &[0.5 * 2f64.ln(), 0.5 * 3f64.ln()], 1e-6);
}

#[test]
fn a_row_with_no_valid_action_stays_finite() {
    let valid: Tensor<2, Bool> = Tensor::from_data(TensorData::new(vec![false; 3], [1, 3]), &dev());
    let (p, lp) = masked_policy(t2(&[1.0, 2.0, 3.0], 1, 3), Some(valid));
    let v = soft_value(p, lp, t2(&[0.0, 0.0, 0.0], 1, 3), 0.2);
    assert!(vals(v)[0].is_finite());
}

#[test]
fn the_gradient_of_the_actor_loss_ignores_invalid_actions() {
    let device = Device::flex().autodiff();
    let logits: Tensor<2> =
        Tensor::from_data(TensorData::new(vec![0.1f32, 0.2, 0.3], [1, 3]), &device).require_grad();
    let valid: Tensor<2, Bool> = Tensor::from_data(TensorData::new(vec![true, true, false], [1, 3]), &device);
    let q: Tensor<2> = Tensor::from_data(TensorData::new(vec![1.0f32, 0.0, 100.0], [1, 3]), &device);
    let (p, lp) = masked_policy(logits.clone(), Some(valid));
    let loss = actor_loss(p, lp, q, 0.1);
    let grads = loss.backward();
    let g = logits.grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap();
    assert_eq!(g[2], 0.0, "no gradient flows to the masked logit: {g:?}");
    assert!(g[0] < 0.0 && g[1] > 0.0, "more weight on the better valid action: {g:?}");
}
