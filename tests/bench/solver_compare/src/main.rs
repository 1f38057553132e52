//! levee's IC(0)-preconditioned CG against nalgebra-sparse's sparse Cholesky on the pressure
//! systems of `levee::bench::fluid_scene` (the same scene as `levee bench fluid`).
//!
//! Usage: `cargo run --release -- NX NY NZ STEPS`. For each of STEPS fluid steps it takes the
//! assembled system and times (a) levee's solver from the previous pressure (as levee runs it)
//! and (b) a Cholesky factorisation and solve (symbolic analysis once, numeric refactorisation
//! every step, since the coefficients change with the porosity), and prints both and the
//! largest difference of the solutions relative to the pressure range.

use std::time::Instant;

use levee::bench::fluid_scene;
use levee::physics::fluid::{Pcg, StencilMatrix};
use nalgebra::DVector;
use nalgebra_sparse::factorization::CscCholesky;
use nalgebra_sparse::{CooMatrix, CscMatrix};

use faer::linalg::solvers::SolveCore;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Conj, Mat, Side};

fn to_faer(a: &StencilMatrix) -> SparseColMat<usize, f64> {
    let n = a.diag.len();
    let s = [1, a.dims[0], a.dims[0] * a.dims[1]];
    let mut t = Vec::with_capacity(7 * n);
    for c in 0..n {
        t.push(Triplet::new(c, c, a.diag[c]));
        for k in 0..3 {
            let l = a.low[k][c];
            if l != 0.0 {
                t.push(Triplet::new(c, c - s[k], l));
                t.push(Triplet::new(c - s[k], c, l));
            }
        }
    }
    SparseColMat::try_new_from_triplets(n, n, &t).unwrap()
}

fn to_csc(a: &StencilMatrix) -> CscMatrix<f64> {
    let n = a.diag.len();
    let s = [1, a.dims[0], a.dims[0] * a.dims[1]];
    let mut coo = CooMatrix::new(n, n);
    for c in 0..n {
        coo.push(c, c, a.diag[c]);
        for k in 0..3 {
            let l = a.low[k][c];
            if l != 0.0 {
                coo.push(c, c - s[k], l);
                coo.push(c - s[k], c, l);
            }
        }
    }
    CscMatrix::from(&coo)
}

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("NX NY NZ STEPS"))
        .collect();
    let (dims, steps) = ([args[0], args[1], args[2]], args[3]);
    let mut f = fluid_scene(dims, 981.0, 0.1).unwrap();
    let base = f.porosity.clone();
    let (mut t_pcg, mut t_chol, mut t_factor0, mut worst) = (0.0, 0.0, 0.0, 0.0f64);
    let mut pcg = Pcg::default();
    let mut chol: Option<CscCholesky<f64>> = None;
    let mut x_prev = vec![0.0; base.len()];
    let (mut t_faer, mut worst_faer) = (0.0, 0.0f64);
    let mut symbolic: Option<SymbolicLlt<usize>> = None;
    let skip_nalgebra = std::env::var("SKIP_NALGEBRA").is_ok();
    for s in 0..steps {
        for (c, n) in f.porosity.iter_mut().enumerate() {
            if base[c] < 1.0 {
                *n = base[c] + 1e-4 * ((c as f64) * 0.37 + s as f64).sin();
            }
        }
        f.step(4e-4).unwrap();
        let (a, b) = f.last_system();
        // (a) levee's solver, warm-started from the previous step's solution as in Fluid::step
        let mut x = x_prev.clone();
        let t = Instant::now();
        pcg.solve(a, b, &mut x, 1e-10, 5000);
        t_pcg += t.elapsed().as_secs_f64();
        // (c) faer's sparse Cholesky (fill-reducing ordering in its symbolic analysis, done
        // once; numeric factorisation every step)
        let t = Instant::now();
        let fm = to_faer(a);
        if symbolic.is_none() {
            symbolic = Some(SymbolicLlt::try_new(fm.symbolic(), Side::Lower).unwrap());
        }
        let llt = Llt::try_new_with_symbolic(symbolic.clone().unwrap(), fm.as_ref(), Side::Lower)
            .unwrap();
        let mut rhs = Mat::<f64>::from_fn(b.len(), 1, |i, _| b[i]);
        llt.solve_in_place_with_conj(Conj::No, rhs.as_mut());
        let dt = t.elapsed().as_secs_f64();
        if s > 0 {
            t_faer += dt;
        }
        let range = x.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
            - x.iter().cloned().fold(f64::INFINITY, f64::min);
        for (i, p) in x.iter().enumerate() {
            worst_faer = worst_faer.max((p - rhs[(i, 0)]).abs() / range);
        }
        if skip_nalgebra {
            x_prev = x;
            continue;
        }
        // (b) Cholesky: assembly into CSC included (levee would have to assemble it too)
        let t = Instant::now();
        let csc = to_csc(a);
        match chol.as_mut() {
            None => {
                chol = Some(CscCholesky::factor(&csc).unwrap());
                t_factor0 = t.elapsed().as_secs_f64();
            }
            Some(c) => c.refactor(csc.values()).unwrap(),
        }
        let y = chol
            .as_ref()
            .unwrap()
            .solve(&DVector::from_column_slice(b));
        let dt = t.elapsed().as_secs_f64();
        if s > 0 {
            t_chol += dt;
        }
        let range = x.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
            - x.iter().cloned().fold(f64::INFINITY, f64::min);
        for (p, q) in x.iter().zip(y.iter()) {
            worst = worst.max((p - q).abs() / range);
        }
        x_prev = x;
    }
    let per = |t: f64, k: usize| t / k.max(1) as f64;
    println!(
        "grid {}x{}x{} ({} cells): ic0-pcg {:.4e} s/solve, cholesky {:.4e} s/solve (first factorisation with symbolic analysis {:.4e} s), max difference {:.1e} of the pressure range",
        dims[0],
        dims[1],
        dims[2],
        base.len(),
        per(t_pcg, steps),
        per(t_chol, steps - 1),
        t_factor0,
        worst
    );
    println!(
        "  faer {:.4e} s/solve (numeric factorisation + solve, symbolic analysis once), max difference {:.1e}",
        per(t_faer, steps - 1),
        worst_faer
    );
}
