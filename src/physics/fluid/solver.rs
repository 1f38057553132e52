//! Preconditioned conjugate gradients for the pressure equation: a symmetric positive definite
//! 7-point matrix on the structured grid, preconditioned by an incomplete Cholesky
//! factorisation without fill (IC(0)).
//!
//! The matrix is stored by cell: its diagonal and, per axis, the coupling to the lower
//! neighbour (the upper one is the neighbour's lower coupling). Every loop runs in a fixed
//! order on one thread, so the result is the same for any thread count.

/// The pressure matrix: `A x` at cell `c` is `diag[c] x[c] + Σ_a low[a][c] x[c − s_a] +
/// Σ_a low[a][c + s_a] x[c + s_a]`, with `s = (1, nx, nx ny)`. `low[a][c]` is zero where `c`
/// has no lower neighbour along `a`.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct StencilMatrix {
    /// Cells per axis.
    pub dims: [usize; 3],
    /// Diagonal.
    pub diag: Vec<f64>,
    /// Coupling to the lower neighbour per axis (≤ 0).
    pub low: [Vec<f64>; 3],
}

/// Outcome of a solve.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SolveReport {
    /// Iterations taken.
    pub iterations: u32,
    /// Final residual norm relative to the right-hand side's.
    pub relative_residual: f64,
    /// Whether the tolerance was reached within the iteration limit.
    pub converged: bool,
}

impl StencilMatrix {
    /// A zero matrix for a grid.
    pub fn new(dims: [usize; 3]) -> Self {
        let n = dims[0] * dims[1] * dims[2];
        StencilMatrix {
            dims,
            diag: vec![0.0; n],
            low: [vec![0.0; n], vec![0.0; n], vec![0.0; n]],
        }
    }

    fn strides(&self) -> [usize; 3] {
        [1, self.dims[0], self.dims[0] * self.dims[1]]
    }

    /// `y = A x`.
    pub fn apply(&self, x: &[f64], y: &mut [f64]) {
        let s = self.strides();
        let n = self.diag.len();
        for c in 0..n {
            y[c] = self.diag[c] * x[c];
        }
        for a in 0..3 {
            let low = &self.low[a];
            for c in s[a]..n {
                let l = low[c];
                if l != 0.0 {
                    y[c] += l * x[c - s[a]];
                    y[c - s[a]] += l * x[c];
                }
            }
        }
    }

    /// The IC(0) pivots: `d_c = A_cc − Σ_a low_a[c]² / d_{c − s_a}`.
    fn ic0(&self, d: &mut Vec<f64>) {
        let s = self.strides();
        d.clear();
        d.resize(self.diag.len(), 0.0);
        for c in 0..self.diag.len() {
            let mut v = self.diag[c];
            for a in 0..3 {
                let l = self.low[a][c];
                if l != 0.0 {
                    v -= l * l / d[c - s[a]];
                }
            }
            // A pivot that the dropped fill made non-positive falls back to the diagonal.
            d[c] = if v > 1e-12 * self.diag[c] {
                v
            } else {
                self.diag[c]
            };
        }
    }

    /// `z = M⁻¹ r` for `M = (D + L) D⁻¹ (D + Lᵀ)`.
    ///
    /// Both sweeps take the cells by wavefront: the rows along x whose `j + k` is the same
    /// depend only on the rows of the wavefronts before them (after them, going back), so
    /// each x takes their cells in turn and the processor overlaps their chains of
    /// divisions. Every cell's sum runs over the same terms in the same order as in a sweep
    /// in cell order, and its inputs are final when it is taken, so `z` is the same to the
    /// bit.
    fn precondition(&self, d: &[f64], r: &[f64], z: &mut [f64]) {
        let [nx, ny, nz] = self.dims;
        let s = self.strides();
        let n = d.len();
        let fronts = ny + nz - 1;
        // the rows (j, k) of wavefront f: j + k = f
        let rows = |f: usize| f.saturating_sub(nz - 1)..=f.min(ny - 1);
        for f in 0..fronts {
            for i in 0..nx {
                for j in rows(f) {
                    let c = i + nx * (j + ny * (f - j));
                    let mut v = r[c];
                    for a in 0..3 {
                        let l = self.low[a][c];
                        if l != 0.0 {
                            v -= l * z[c - s[a]];
                        }
                    }
                    z[c] = v / d[c];
                }
            }
        }
        for f in (0..fronts).rev() {
            for i in (0..nx).rev() {
                for j in rows(f) {
                    let c = i + nx * (j + ny * (f - j));
                    let mut v = 0.0;
                    for a in 0..3 {
                        if c + s[a] < n {
                            let l = self.low[a][c + s[a]];
                            if l != 0.0 {
                                v += l * z[c + s[a]];
                            }
                        }
                    }
                    z[c] -= v / d[c];
                }
            }
        }
    }
}

/// Working vectors of the solver, kept between solves.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct Pcg {
    d: Vec<f64>,
    r: Vec<f64>,
    z: Vec<f64>,
    p: Vec<f64>,
    q: Vec<f64>,
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

impl Pcg {
    /// Solves `A x = b` from the initial guess in `x` until `‖b − A x‖ ≤ tol ‖b‖` or
    /// `max_iter` iterations.
    pub fn solve(
        &mut self,
        a: &StencilMatrix,
        b: &[f64],
        x: &mut [f64],
        tol: f64,
        max_iter: u32,
    ) -> SolveReport {
        let n = b.len();
        a.ic0(&mut self.d);
        for v in [&mut self.r, &mut self.z, &mut self.p, &mut self.q] {
            v.clear();
            v.resize(n, 0.0);
        }
        a.apply(x, &mut self.q);
        for c in 0..n {
            self.r[c] = b[c] - self.q[c];
        }
        let bnorm = dot(b, b).sqrt();
        let scale = if bnorm > 0.0 { bnorm } else { 1.0 };
        let mut rnorm = dot(&self.r, &self.r).sqrt();
        if rnorm <= tol * scale {
            return SolveReport {
                iterations: 0,
                relative_residual: rnorm / scale,
                converged: true,
            };
        }
        a.precondition(&self.d, &self.r, &mut self.z);
        self.p.copy_from_slice(&self.z);
        let mut rz = dot(&self.r, &self.z);
        let mut it = 0;
        while it < max_iter {
            it += 1;
            a.apply(&self.p, &mut self.q);
            let pq = dot(&self.p, &self.q);
            if pq <= 0.0 {
                break;
            }
            let alpha = rz / pq;
            for c in 0..n {
                x[c] += alpha * self.p[c];
                self.r[c] -= alpha * self.q[c];
            }
            rnorm = dot(&self.r, &self.r).sqrt();
            if rnorm <= tol * scale {
                break;
            }
            a.precondition(&self.d, &self.r, &mut self.z);
            let rz_new = dot(&self.r, &self.z);
            let beta = rz_new / rz;
            rz = rz_new;
            for c in 0..n {
                self.p[c] = self.z[c] + beta * self.p[c];
            }
        }
        SolveReport {
            iterations: it,
            relative_residual: rnorm / scale,
            converged: rnorm <= tol * scale,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The preconditioner swept in cell order, both ways.
    fn precondition_in_cell_order(m: &StencilMatrix, d: &[f64], r: &[f64], z: &mut [f64]) {
        let s = m.strides();
        let n = d.len();
        for c in 0..n {
            let mut v = r[c];
            for a in 0..3 {
                let l = m.low[a][c];
                if l != 0.0 {
                    v -= l * z[c - s[a]];
                }
            }
            z[c] = v / d[c];
        }
        for c in (0..n).rev() {
            let mut v = 0.0;
            for a in 0..3 {
                if c + s[a] < n {
                    let l = m.low[a][c + s[a]];
                    if l != 0.0 {
                        v += l * z[c + s[a]];
                    }
                }
            }
            z[c] -= v / d[c];
        }
    }

    /// A diagonally dominant 7-point matrix with couplings in (-1, 0), about one in eight of
    /// them cut (a closed face), from a fixed sequence.
    fn matrix(dims: [usize; 3], seed: u64) -> StencilMatrix {
        let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut m = StencilMatrix::new(dims);
        let n = m.diag.len();
        for c in 0..n {
            let at = [
                c % dims[0],
                (c / dims[0]) % dims[1],
                c / (dims[0] * dims[1]),
            ];
            for a in 0..3 {
                if at[a] > 0 && next() > 0.125 {
                    m.low[a][c] = -next();
                }
            }
        }
        let s = m.strides();
        for c in 0..n {
            let mut sum = 0.1 + next();
            for a in 0..3 {
                sum -= m.low[a][c];
                if c + s[a] < n {
                    sum -= m.low[a][c + s[a]];
                }
            }
            m.diag[c] = sum;
        }
        m
    }

    #[test]
    fn the_wavefront_sweeps_give_the_cell_order_sweeps_bits() {
        for (k, dims) in [
            [44, 3, 8],
            [5, 4, 3],
            [1, 1, 7],
            [7, 1, 1],
            [3, 5, 2],
            [2, 9, 4],
        ]
        .into_iter()
        .enumerate()
        {
            let m = matrix(dims, k as u64 + 1);
            let mut d = Vec::new();
            m.ic0(&mut d);
            let n = d.len();
            let r: Vec<f64> = (0..n).map(|c| ((c * 7919) % 101) as f64 - 50.0).collect();
            let mut want = vec![0.0; n];
            precondition_in_cell_order(&m, &d, &r, &mut want);
            let mut got = vec![0.0; n];
            m.precondition(&d, &r, &mut got);
            for c in 0..n {
                assert_eq!(got[c].to_bits(), want[c].to_bits(), "{dims:?}, cell {c}");
            }
            // and it is the preconditioner: M z = r
            let mut back = vec![0.0; n];
            let mut y = vec![0.0; n];
            let s = m.strides();
            // (D + Lᵀ) z, then D⁻¹, then (D + L)
            for c in 0..n {
                y[c] = d[c] * got[c];
                for a in 0..3 {
                    if c + s[a] < n {
                        y[c] += m.low[a][c + s[a]] * got[c + s[a]];
                    }
                }
            }
            for c in 0..n {
                back[c] = y[c];
                for a in 0..3 {
                    if m.low[a][c] != 0.0 {
                        back[c] += m.low[a][c] * y[c - s[a]] / d[c - s[a]];
                    }
                }
            }
            let worst = (0..n).map(|c| (back[c] - r[c]).abs()).fold(0.0, f64::max);
            assert!(worst < 1e-9, "{dims:?}: M z - r reaches {worst:e}");
        }
    }
}
