//! Dense LU factorisation with partial pivoting, blocked, for the TPS system.
//!
//! Factors a square matrix `A` (row-major) as `P A = L U`, `L` unit lower triangular, `U` upper
//! triangular, `P` the row interchanges, then solves `A X = B` by forward and back substitution.
//! Right-looking blocked algorithm (Golub & Van Loan, *Matrix Computations*, §3.4): for each
//! panel of [`NB`] columns,
//!
//! ```text
//! [A₁₁ A₁₂]   [L₁₁  0] [U₁₁ U₁₂]
//! [A₂₁ A₂₂] = [L₂₁  I] [ 0  A₂₂ − L₂₁ U₁₂]
//! ```
//!
//! the panel `[A₁₁; A₂₁]` is factored column by column with row interchanges (pivot: the largest
//! magnitude in the column, the first on ties, as nalgebra's `LU`), the block row
//! `U₁₂ = L₁₁⁻¹ A₁₂` follows, and the rank-[`NB`] update of `A₂₂` runs row by row in parallel.
//! Each entry is computed by the same operations in the same order whatever the number of
//! threads, so results are deterministic. Versus nalgebra's unblocked `DMatrix::lu` the sums are
//! grouped differently (rounding differs in the last bits) and the update streams contiguous rows:
//! at n = 1004 (the TPS with 1000 landmarks) it is several times faster on 2 cores.

use rayon::prelude::*;

/// Panel width.
const NB: usize = 32;
/// Trailing blocks with fewer entries than this are updated on the calling thread (task
/// overhead would exceed the work).
const PAR_MIN: usize = 256 * 256;

/// An LU factorisation `P A = L U` (see the module docs).
#[derive(Debug, Clone)]
pub struct Lu {
    n: usize,
    /// `L` below the diagonal (unit diagonal implied) and `U` on and above it, row-major.
    lu: Vec<f64>,
    /// Row interchanges: at step `j`, rows `j` and `pivots[j]` were swapped.
    pivots: Vec<usize>,
}

impl Lu {
    /// Factors the `n × n` row-major matrix `a`. `None` when a pivot is zero or not finite
    /// (the matrix is singular, or holds NaN / ∞). Panics if `a.len() != n * n`.
    pub fn factor(mut a: Vec<f64>, n: usize) -> Option<Lu> {
        assert_eq!(a.len(), n * n, "Lu::factor: the matrix is not n × n");
        let mut pivots = vec![0; n];
        for kb in (0..n).step_by(NB) {
            let ke = (kb + NB).min(n);
            // Panel: columns kb..ke, all rows from the diagonal down.
            for j in kb..ke {
                let mut p = j;
                let mut best = a[j * n + j].abs();
                for i in j + 1..n {
                    let v = a[i * n + j].abs();
                    if v > best {
                        best = v;
                        p = i;
                    }
                }
                // A NaN diagonal entry is never beaten (comparisons with NaN are false): caught here,
                // as is a zero column; NaN elsewhere reaches the solution, which callers check.
                if best == 0.0 || !best.is_finite() {
                    return None;
                }
                pivots[j] = p;
                if p != j {
                    let (top, bottom) = a.split_at_mut(p * n);
                    top[j * n..j * n + n].swap_with_slice(&mut bottom[..n]);
                }
                let (upper, lower) = a.split_at_mut((j + 1) * n);
                let row_j = &upper[j * n..];
                let piv = row_j[j];
                for row in lower.chunks_exact_mut(n) {
                    let l = row[j] / piv;
                    row[j] = l;
                    for c in j + 1..ke {
                        row[c] -= l * row_j[c];
                    }
                }
            }
            if ke == n {
                break;
            }
            // Block row U₁₂ = L₁₁⁻¹ A₁₂ (unit lower triangular solve, rows kb..ke).
            for r in kb..ke {
                let (upper, lower) = a.split_at_mut((r + 1) * n);
                let row_r = &upper[r * n + ke..r * n + n];
                for row in lower[..(ke - r - 1) * n].chunks_exact_mut(n) {
                    let l = row[r];
                    for (x, &u) in row[ke..].iter_mut().zip(row_r) {
                        *x -= l * u;
                    }
                }
            }
            // Trailing update A₂₂ ← A₂₂ − L₂₁ U₁₂, one row per task.
            let (upper, lower) = a.split_at_mut(ke * n);
            let u12 = &upper[kb * n..];
            if (n - ke) * (n - ke) >= PAR_MIN {
                lower.par_chunks_mut(n).with_min_len(8).for_each(|row| update_row(row, u12, n, kb, ke));
            } else {
                lower.chunks_exact_mut(n).for_each(|row| update_row(row, u12, n, kb, ke));
            }
        }
        Some(Lu { n, lu: a, pivots })
    }

    /// Solves `A X = B` in place: `b` holds `B` (`n × m`, row-major) and receives `X`. Panics if
    /// `b.len() != n * m`.
    pub fn solve_in_place(&self, b: &mut [f64], m: usize) {
        let n = self.n;
        assert_eq!(b.len(), n * m, "Lu::solve_in_place: the right-hand side is not n × m");
        for (j, &p) in self.pivots.iter().enumerate() {
            if p != j {
                for c in 0..m {
                    b.swap(j * m + c, p * m + c);
                }
            }
        }
        for i in 0..n {
            for j in 0..i {
                let l = self.lu[i * n + j];
                for c in 0..m {
                    b[i * m + c] -= l * b[j * m + c];
                }
            }
        }
        for i in (0..n).rev() {
            for j in i + 1..n {
                let u = self.lu[i * n + j];
                for c in 0..m {
                    b[i * m + c] -= u * b[j * m + c];
                }
            }
            let d = self.lu[i * n + i];
            for c in 0..m {
                b[i * m + c] /= d;
            }
        }
    }
}

/// `row[ke..] −= Σ_{r ∈ kb..ke} row[r] · U₁₂[r][ke..]`, the terms subtracted in order of `r`
/// (four rows of `U₁₂` per pass over `row`: the same operations as one pass per `r`).
fn update_row(row: &mut [f64], u12: &[f64], n: usize, kb: usize, ke: usize) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx2() {
        // SAFETY: AVX2 was detected.
        return unsafe { update_row_avx2(row, u12, n, kb, ke) };
    }
    update_row_impl(row, u12, n, kb, ke)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn update_row_avx2(row: &mut [f64], u12: &[f64], n: usize, kb: usize, ke: usize) {
    update_row_impl(row, u12, n, kb, ke)
}

#[inline(always)]
fn update_row_impl(row: &mut [f64], u12: &[f64], n: usize, kb: usize, ke: usize) {
    let u = |r: usize| &u12[(r - kb) * n + ke..(r - kb + 1) * n];
    let (head, tail) = row.split_at_mut(ke);
    let mut r = kb;
    while r + 4 <= ke {
        let (l0, l1, l2, l3) = (head[r], head[r + 1], head[r + 2], head[r + 3]);
        let (u0, u1, u2, u3) = (u(r), u(r + 1), u(r + 2), u(r + 3));
        for c in 0..tail.len() {
            let mut x = tail[c];
            x -= l0 * u0[c];
            x -= l1 * u1[c];
            x -= l2 * u2[c];
            x -= l3 * u3[c];
            tail[c] = x;
        }
        r += 4;
    }
    while r < ke {
        let l = head[r];
        for (x, &v) in tail.iter_mut().zip(u(r)) {
            *x -= l * v;
        }
        r += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn solves_a_hand_computed_system_with_pivoting() {
        // A zero in the first pivot position forces an interchange.
        let a = vec![0.0, 2.0, 1.0, 1.0, 1.0, 1.0, 2.0, 1.0, 3.0];
        let lu = Lu::factor(a, 3).unwrap();
        // A x = b for x = (1, 2, 3).
        let mut b = vec![7.0, 6.0, 13.0];
        lu.solve_in_place(&mut b, 1);
        for (x, e) in b.iter().zip([1.0, 2.0, 3.0]) {
            assert!((x - e).abs() < 1e-14, "{b:?}");
        }
    }

    #[test]
    fn singular_and_non_finite_matrices_are_refused() {
        assert!(Lu::factor(vec![1.0, 2.0, 2.0, 4.0], 2).is_none());
        assert!(Lu::factor(vec![1.0, f64::NAN, 0.0, 1.0], 2).is_none());
        assert!(Lu::factor(vec![0.0; 9], 3).is_none());
    }

    #[test]
    fn agrees_with_nalgebra_on_random_systems_and_is_thread_independent() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        // Sizes below, at and across panel boundaries; symmetric indefinite like the TPS system.
        for n in [1, 5, 31, 32, 33, 70, 200] {
            let mut a = vec![0.0; n * n];
            for i in 0..n {
                for j in 0..=i {
                    let v = rng.random_range(-1.0..1.0) + if i == j { 0.5 } else { 0.0 };
                    a[i * n + j] = v;
                    a[j * n + i] = v;
                }
            }
            let b: Vec<f64> = (0..n * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut x = b.clone();
            Lu::factor(a.clone(), n).unwrap().solve_in_place(&mut x, 3);
            let na = DMatrix::from_row_slice(n, n, &a).lu().solve(&DMatrix::from_row_slice(n, 3, &b)).unwrap();
            let scale = na.iter().fold(1.0f64, |m, v| m.max(v.abs()));
            for i in 0..n {
                for c in 0..3 {
                    assert!((x[i * 3 + c] - na[(i, c)]).abs() <= 1e-9 * scale, "n {n}: {} vs {}", x[i * 3 + c], na[(i, c)]);
                }
            }
            // The residual is small.
            for i in 0..n {
                for c in 0..3 {
                    let r: f64 = (0..n).map(|j| a[i * n + j] * x[j * 3 + c]).sum::<f64>() - b[i * 3 + c];
                    assert!(r.abs() < 1e-9 * scale, "n {n}: residual {r}");
                }
            }
            let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| Lu::factor(a.clone(), n).unwrap().lu);
            let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap().install(|| Lu::factor(a.clone(), n).unwrap().lu);
            assert!(one == two, "n {n}: depends on the thread count");
        }
    }
}
