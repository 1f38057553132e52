//! Preconditioned conjugate gradients for the pressure equation: a symmetric positive definite
//! 7-point matrix on the structured grid, preconditioned by an incomplete Cholesky
//! factorisation without fill (IC(0)).
//!
//! The matrix is stored by cell: its diagonal and, per axis, the coupling to the lower
//! neighbour (the upper one is the neighbour's lower coupling). Every loop runs in cell order on
//! one thread, so the result is the same for any thread count.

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
    fn precondition(&self, d: &[f64], r: &[f64], z: &mut [f64]) {
        let s = self.strides();
        let n = d.len();
        for c in 0..n {
            let mut v = r[c];
            for a in 0..3 {
                let l = self.low[a][c];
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
