//! The kernels every pass is made of: matrix products through `gemm` (the kernels burn's
//! flex backend calls) on strided views, and the element-wise steps fused around them (bias
//! and ReLU, column sums, the ReLU's backward mask, eight-lane sums). The one `unsafe` block
//! of the policy is here: gemm's raw-pointer API.

/// A matrix in a slice: element (i, j) at `i * rs + j * cs`.
#[derive(Clone, Copy)]
pub(super) struct View<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    /// Row-major, rows packed.
    pub(super) fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self { data, rows, cols, rs: cols, cs: 1 }
    }

    /// Row-major with row stride `rs`.
    pub(super) fn strided(data: &'a [f32], rows: usize, cols: usize, rs: usize) -> Self {
        Self { data, rows, cols, rs, cs: 1 }
    }

    pub(super) fn t(self) -> Self {
        Self { data: self.data, rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs }
    }

    fn check(&self) {
        if self.rows > 0 && self.cols > 0 {
            assert!(
                (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len(),
                "view out of bounds"
            );
        }
    }
}

/// `out` (rows of stride `ld`) = a b, or += a b when `acc`.
#[expect(unsafe_code, reason = "gemm's raw-pointer API; the views are bounds-checked above")]
pub(super) fn matmul(a: View, b: View, out: &mut [f32], ld: usize, acc: bool) {
    assert_eq!(a.cols, b.rows, "matmul: inner dimensions differ");
    let (m, k, n) = (a.rows, a.cols, b.cols);
    a.check();
    b.check();
    if m == 0 || n == 0 {
        return;
    }
    assert!((m - 1) * ld + n <= out.len(), "matmul: output out of bounds");
    if k == 0 {
        if !acc {
            for i in 0..m {
                out[i * ld..i * ld + n].fill(0.0);
            }
        }
        return;
    }
    // SAFETY: the three views were checked to lie inside their slices above, `out` is a
    // unique borrow, and gemm reads and writes only within those extents.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            ld as isize,
            acc,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Sum of `a[i] * b[i]`, in eight lanes (a plain float sum is one long dependency chain the
/// compiler may not reorder).
#[inline]
pub(super) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f32; 8];
    let split = n / 8 * 8;
    for (x, y) in a[..split].chunks_exact(8).zip(b[..split].chunks_exact(8)) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut tail = 0.0;
    for i in split..n {
        tail += a[i] * b[i];
    }
    acc.iter().sum::<f32>() + tail
}

/// Sum of `a`, in eight lanes.
#[inline]
pub(super) fn sum(a: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let split = a.len() / 8 * 8;
    for x in a[..split].chunks_exact(8) {
        for i in 0..8 {
            acc[i] += x[i];
        }
    }
    acc.iter().sum::<f32>() + a[split..].iter().sum::<f32>()
}

/// Adds `bias` to each of `rows` rows (stride `ld`) and, with `relu`, clamps at 0.
pub(super) fn bias_act(out: &mut [f32], rows: usize, ld: usize, bias: &[f32], relu: bool) {
    let n = bias.len();
    for r in 0..rows {
        let row = &mut out[r * ld..r * ld + n];
        if relu {
            for (x, b) in row.iter_mut().zip(bias) {
                *x = (*x + b).max(0.0);
            }
        } else {
            for (x, b) in row.iter_mut().zip(bias) {
                *x += b;
            }
        }
    }
}

/// `out[j] = sum over rows of m[r, j]` (rows of stride `ld`, `out.len()` columns).
pub(super) fn colsum(m: &[f32], rows: usize, ld: usize, out: &mut [f32]) {
    let n = out.len();
    out.fill(0.0);
    for r in 0..rows {
        for (o, x) in out.iter_mut().zip(&m[r * ld..r * ld + n]) {
            *o += x;
        }
    }
}

/// Zeroes `grad` where the ReLU's output `act` is 0 (where its input was <= 0).
pub(super) fn relu_back(grad: &mut [f32], act: &[f32]) {
    for (g, a) in grad.iter_mut().zip(act) {
        if *a <= 0.0 {
            *g = 0.0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::gradcheck::{check, random};
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn matmul_handles_transposed_and_strided_views() {
        // a [2, 3], b [3, 2] stored transposed ([2, 3]).
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let bt = [1.0, 0.0, -1.0, 2.0, 1.0, 0.5];
        let mut out = [0.0; 6];
        matmul(View::new(&a, 2, 3), View::new(&bt, 2, 3).t(), &mut out, 3, false);
        assert_eq!([out[0], out[1], out[3], out[4]], [-2.0, 5.5, -2.0, 16.0]);
        matmul(View::new(&a, 2, 3), View::new(&bt, 2, 3).t(), &mut out, 3, true);
        assert_eq!([out[0], out[1], out[3], out[4]], [-4.0, 11.0, -4.0, 32.0]);
        // Row stride 3 over the first two columns of a: [[1, 2], [4, 5]] times I.
        let eye = [1.0, 0.0, 0.0, 1.0];
        let mut out = [0.0; 4];
        matmul(View::strided(&a, 2, 2, 3), View::new(&eye, 2, 2), &mut out, 2, false);
        assert_eq!(out, [1.0, 2.0, 4.0, 5.0]);
    }

    /// `relu(x W + b)` and its backward pass as the network's passes compose them (matmul,
    /// bias_act, relu_back, colsum): each gradient against finite differences.
    #[test]
    fn a_linear_layer_with_relus_gradients_are_its_derivatives() {
        let (rows, i, o) = (5, 7, 6);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (x, w, bias, up) = (
            random(rows * i, &mut rng),
            random(i * o, &mut rng),
            random(o, &mut rng),
            random(rows * o, &mut rng),
        );
        let forward = |x: &[f32], w: &[f32], bias: &[f32]| {
            let mut y = vec![0.0; rows * o];
            matmul(View::new(x, rows, i), View::new(w, i, o), &mut y, o, false);
            bias_act(&mut y, rows, o, bias, true);
            y
        };
        let y = forward(&x, &w, &bias);
        assert!(y.contains(&0.0) && y.iter().any(|v| *v > 0.0), "both sides of the ReLU are exercised");
        let mut dy = up.clone();
        relu_back(&mut dy, &y);
        let (mut dw, mut db, mut dx) = (vec![0.0; i * o], vec![0.0; o], vec![0.0; rows * i]);
        matmul(View::new(&x, rows, i).t(), View::new(&dy, rows, o), &mut dw, o, false);
        colsum(&dy, rows, o, &mut db);
        matmul(View::new(&dy, rows, o), View::new(&w, i, o).t(), &mut dx, i, false);
        for (what, err) in [
            ("weight", check(&w, &up, |w| forward(&x, w, &bias), &dw)),
            ("bias", check(&bias, &up, |b| forward(&x, &w, b), &db)),
            ("input", check(&x, &up, |x| forward(x, &w, &bias), &dx)),
        ] {
            assert!(err < 1e-3, "the linear layer's {what} gradient is off by {err:.2e}");
        }
    }

    #[test]
    fn the_eight_lane_sums_are_sums() {
        let v: Vec<f32> = (0..19).map(|i| i as f32 * 0.5).collect();
        assert_eq!(sum(&v), v.iter().sum::<f32>());
        assert_eq!(dot(&v, &v), v.iter().map(|x| x * x).sum::<f32>());
    }
}
