//! escape's two patches to burn's CPU backend (third_party/burn-flex/PATCHES.md), checked
//! against references computed here in f64: batched products of small matrices (the
//! attention over three tokens, forward and backward, every layout a transpose or a
//! broadcast gives them), the same products above the small-matrix threshold (still gemm),
//! and new tensors that start at zero whatever their element size.

use burn::tensor::{Device, Distribution, Int, Tensor};

fn dev() -> Device {
    Device::flex()
}

fn vals<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// out[b, i, j] = sum_p a[b, i, p] c[b, p, j] in f64, on contiguous [B, m, k] and [B, k, n].
fn reference(a: &[f32], c: &[f32], batch: usize, m: usize, k: usize, n: usize) -> Vec<f64> {
    let mut out = vec![0.0f64; batch * m * n];
    for b in 0..batch {
        for i in 0..m {
            for j in 0..n {
                out[(b * m + i) * n + j] =
                    (0..k).map(|p| a[(b * m + i) * k + p] as f64 * c[(b * k + p) * n + j] as f64).sum();
            }
        }
    }
    out
}

fn assert_close(got: &[f32], want: &[f64], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let tol = 1e-5 * (1.0 + w.abs());
        assert!((*g as f64 - w).abs() <= tol, "{what}: element {i} is {g}, the reference {w}");
    }
}

/// [B, m, k] x [B, k, n] for shapes below and above the small-matrix threshold, with the
/// left, the right or both operands transposed views (strides other than row-major).
#[test]
fn batched_matmuls_equal_the_reference_on_every_layout() {
    dev().seed(7);
    // (batch, m, k, n): attention's scores and values at 3 tokens and 32 per head, their
    // backward shapes, a 1x1 edge, and one large enough for gemm (64 x 64 x 64).
    for (batch, m, k, n) in
        [(1024, 3, 32, 3), (1024, 3, 3, 32), (1024, 32, 3, 3), (7, 1, 1, 1), (3, 64, 64, 64)]
    {
        let a: Tensor<3> = Tensor::random([batch, m, k], Distribution::Normal(0.0, 1.0), &dev());
        let c: Tensor<3> = Tensor::random([batch, k, n], Distribution::Normal(0.0, 1.0), &dev());
        let (av, cv) = (vals(a.clone()), vals(c.clone()));
        let want = reference(&av, &cv, batch, m, k, n);
        assert_close(&vals(a.clone().matmul(c.clone())), &want, &format!("{batch}x{m}x{k}x{n}"));
        // The same operands as transposed views of tensors stored the other way round.
        let at = Tensor::from_data(a.clone().swap_dims(1, 2).into_data(), &dev()).swap_dims(1, 2);
        let ct = Tensor::from_data(c.clone().swap_dims(1, 2).into_data(), &dev()).swap_dims(1, 2);
        assert_close(&vals(at.clone().matmul(c.clone())), &want, &format!("{batch}x{m}x{k}x{n}, lhs^T"));
        assert_close(&vals(a.clone().matmul(ct.clone())), &want, &format!("{batch}x{m}x{k}x{n}, rhs^T"));
        assert_close(&vals(at.matmul(ct)), &want, &format!("{batch}x{m}x{k}x{n}, both^T"));
    }
}

/// A right operand broadcast over the batch (stride 0 in the batch dimension).
#[test]
fn a_broadcast_operand_is_read_for_every_matrix_of_the_batch() {
    dev().seed(8);
    let a: Tensor<3> = Tensor::random([5, 3, 4], Distribution::Normal(0.0, 1.0), &dev());
    let c: Tensor<3> = Tensor::random([1, 4, 2], Distribution::Normal(0.0, 1.0), &dev());
    let got = vals(a.clone().matmul(c.clone()));
    let cv = vals(c);
    let full: Vec<f32> = (0..5).flat_map(|_| cv.iter().copied()).collect();
    assert_close(&got, &reference(&vals(a), &full, 5, 3, 4, 2), "broadcast rhs");
}

/// The patched allocation: zeros of every element size are zeros, and a product written
/// into a fresh tensor does not see an earlier one's values.
#[test]
fn new_tensors_start_at_zero_for_every_element_size() {
    for _ in 0..3 {
        let f: Tensor<2> = Tensor::zeros([300, 257], &dev());
        assert!(vals(f).iter().all(|x| *x == 0.0));
        let i: Tensor<2, Int> = Tensor::zeros([300, 257], &dev());
        assert!(i.into_data().iter::<i64>().all(|x| x == 0));
        let ones: Tensor<2> = Tensor::ones([64, 64], &dev());
        let _ = vals(ones.clone().matmul(ones));
    }
}
