//! The particle–particle force pass.
//!
//! Work is split into fixed chunks of [`chunk_rows`] rows. For each chunk, in parallel:
//!
//! 1. *select*: walk the chunk's list entries, reading only positions and radii, and write the
//!    touching ones into a compact array (branch-free: every entry is written, the count advances
//!    only for touching ones), asking for the records of the partners [`PREFETCH_AHEAD`]
//!    entries on, which the force phase reads next;
//! 2. *force*: gather the touching entries [`LANES`] at a time into structure-of-arrays
//!    lanes, each with its history from the last evaluation's touching set (zero for a pair
//!    that has just come into contact: a merge of two sorted arrays; a pair that separated is
//!    left behind, so separated pairs cost nothing per step), evaluate the contact law across
//!    the lanes (straight-line code that the compiler vectorises), and add the results to both
//!    particles when both are rows of the chunk, or to the row and to a spill array when the
//!    partner belongs to another chunk.
//!
//! Spills are then applied in chunk order. Every particle's force is therefore summed in an
//! order fixed by the list alone, whatever the number of threads: bitwise identical results
//! without atomics or locks.
//!
//! The chunk pass is compiled twice, for baseline x86-64 and for AVX2 with FMA, and runs on
//! AVX2 where the CPU has it ([`Kernel`]): the portable binary gets the host build's register
//! width in the pass where it counts, with bitwise the same results.

use rayon::prelude::*;

use crate::physics::dem::contact::{PairParams, contact_force};
use crate::physics::dem::kernel::Kernel;
use crate::physics::dem::neighbor_grid::{
    ChunkContacts, INDEX_BITS, INDEX_MASK, NeighborList, Spill, Touching, chunk_rows,
};
use crate::physics::dem::particles::{Load, MaterialId, Motion, ParticleSet, Shape};
use crate::physics::math::{V3, ZERO, add, axpy, cross, norm2, scale, sub};

/// Contacts evaluated side by side in the force phase (one AVX-512 register of f64).
const LANES: usize = 8;

type Lanes = [f64; LANES];

/// A block of contacts in structure-of-arrays form: inputs, pair parameters and outputs.
struct Block {
    /// Vector from i to j (m).
    d: [Lanes; 3],
    ri: Lanes,
    rj: Lanes,
    /// `v_j − v_i` (m/s).
    v: [Lanes; 3],
    /// `r_i ω_i + r_j ω_j` (m/s).
    w: [Lanes; 3],
    /// `ω_i − ω_j` (rad/s), rolling resistance only.
    wr: [Lanes; 3],
    /// `1/m_i + 1/m_j` (1/kg), ratio damping only.
    inv_m: Lanes,
    /// Tangential history in, then out (m).
    h: [Lanes; 3],
    kn: Lanes,
    kt: Lanes,
    cn_abs: Lanes,
    ct_abs: Lanes,
    cn_ratio: Lanes,
    ct_ratio: Lanes,
    mu: Lanes,
    mu_roll: Lanes,
    inv_kt: Lanes,
    /// Force on i (N).
    f: [Lanes; 3],
    /// `n × F_t` (N).
    c: [Lanes; 3],
    /// Rolling torque on i (N·m).
    mr: [Lanes; 3],
}

impl Block {
    /// Every lane a force-free contact (two touching half-unit spheres at rest) with `p`.
    fn dummy(p: &PairParams) -> Self {
        let z = [0.0; LANES];
        let mut b = Block {
            d: [[1.0; LANES], z, z],
            ri: [0.5; LANES],
            rj: [0.5; LANES],
            v: [z; 3],
            w: [z; 3],
            wr: [z; 3],
            inv_m: [2.0; LANES],
            h: [z; 3],
            kn: z,
            kt: z,
            cn_abs: z,
            ct_abs: z,
            cn_ratio: z,
            ct_ratio: z,
            mu: z,
            mu_roll: z,
            inv_kt: z,
            f: [z; 3],
            c: [z; 3],
            mr: [z; 3],
        };
        for l in 0..LANES {
            b.set_params(l, p);
        }
        b
    }

    #[inline(always)]
    fn set_params(&mut self, l: usize, p: &PairParams) {
        self.kn[l] = p.kn;
        self.kt[l] = p.kt;
        self.cn_abs[l] = p.cn_abs;
        self.ct_abs[l] = p.ct_abs;
        self.cn_ratio[l] = p.cn_ratio;
        self.ct_ratio[l] = p.ct_ratio;
        self.mu[l] = p.mu;
        self.mu_roll[l] = p.mu_roll;
        self.inv_kt[l] = p.inv_kt;
    }

    /// The contact law in every lane.
    #[inline(always)]
    fn evaluate<const HERTZ: bool, const RATIO: bool, const ROLL: bool>(&mut self, dt: f64) {
        for l in 0..LANES {
            let d = [self.d[0][l], self.d[1][l], self.d[2][l]];
            let (ri, rj) = (self.ri[l], self.rj[l]);
            let dist = norm2(d).sqrt();
            let n = scale(d, 1.0 / dist);
            let delta = ri + rj - dist;
            let v = [self.v[0][l], self.v[1][l], self.v[2][l]];
            let w = [self.w[0][l], self.w[1][l], self.w[2][l]];
            let v_rel = sub(v, cross(w, n));
            let r_eff = if HERTZ || ROLL {
                ri * rj / (ri + rj)
            } else {
                0.0
            };
            let m_eff = if RATIO { 1.0 / self.inv_m[l] } else { 0.0 };
            let w_rel = if ROLL {
                [self.wr[0][l], self.wr[1][l], self.wr[2][l]]
            } else {
                ZERO
            };
            let p = PairParams {
                kn: self.kn[l],
                kt: self.kt[l],
                cn_abs: self.cn_abs[l],
                ct_abs: self.ct_abs[l],
                cn_ratio: self.cn_ratio[l],
                ct_ratio: self.ct_ratio[l],
                mu: self.mu[l],
                mu_roll: self.mu_roll[l],
                inv_kt: self.inv_kt[l],
            };
            let h = [self.h[0][l], self.h[1][l], self.h[2][l]];
            let out = contact_force::<HERTZ, RATIO, ROLL>(
                &p, dt, n, delta, v_rel, r_eff, m_eff, w_rel, h,
            );
            for a in 0..3 {
                self.f[a][l] = out.force[a];
                self.c[a][l] = out.n_cross_ft[a];
                self.mr[a][l] = out.roll_torque[a];
                self.h[a][l] = out.hist[a];
            }
        }
    }
}

/// Computes every particle–particle contact force into `ps.load` (overwriting it) and returns
/// the number of touching pairs. `kernel` must be one this CPU runs (at most
/// [`Kernel::detect`]'s); a wider one is run as the widest this CPU has.
pub(crate) fn pair_forces<const HERTZ: bool, const RATIO: bool, const ROLL: bool>(
    list: &mut NeighborList,
    ps: &mut ParticleSet,
    table: &[PairParams],
    nmat: usize,
    dt: f64,
    kernel: Kernel,
) -> usize {
    let n = ps.len();
    let NeighborList {
        row_start,
        partner,
        shifts,
        chunks,
        ..
    } = list;
    let shared = Shared {
        row_start,
        partner,
        shifts,
        shape: &ps.shape,
        motion: &ps.motion,
        material: &ps.material,
        table,
        nmat,
        dt,
    };
    let chunk = chunk_rows(n);
    let kernel = kernel.min(Kernel::detect());
    ps.load
        .par_chunks_mut(chunk)
        .zip(chunks.par_iter_mut())
        .enumerate()
        .for_each(|(c, (load, cc))| {
            let lo = c * chunk;
            let hi = (lo + chunk).min(n);
            let args = &shared;
            match kernel {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `kernel` is at most what `Kernel::detect` found this CPU to run.
                Kernel::Avx2 => unsafe {
                    chunk_forces_avx2::<HERTZ, RATIO, ROLL>(lo, hi, load, cc, args)
                },
                _ => chunk_forces::<HERTZ, RATIO, ROLL>(lo, hi, load, cc, args),
            }
        });

    let mut touching = 0usize;
    for cc in chunks.iter() {
        touching += cc.sets[cc.cur].count;
        for (k, s) in cc.spill.iter().enumerate() {
            // In a world larger than the cache the spills and the loads they go to have left
            // it; this loop is short per spill, so it asks for both well ahead.
            if let Some(a) = cc.spill.get(k + SPILL_AHEAD) {
                prefetch(&ps.load, a.j as usize);
                if k + 2 * SPILL_AHEAD < cc.spill.len() {
                    prefetch(&cc.spill, k + 2 * SPILL_AHEAD);
                }
            }
            let l: &mut Load = &mut ps.load[s.j as usize];
            l.force = add(l.force, s.force);
            l.torque = add(l.torque, s.torque);
        }
    }
    touching
}

/// What every chunk's pass reads: the list, the particles' shapes, motions and materials, the
/// pair table, the number of materials and the step.
struct Shared<'a> {
    row_start: &'a [u32],
    partner: &'a [u32],
    shifts: &'a [V3],
    shape: &'a [Shape],
    motion: &'a [Motion],
    material: &'a [MaterialId],
    table: &'a [PairParams],
    nmat: usize,
    dt: f64,
}

/// [`chunk_forces`] compiled for AVX2 with FMA.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn chunk_forces_avx2<const HERTZ: bool, const RATIO: bool, const ROLL: bool>(
    lo: usize,
    hi: usize,
    load: &mut [Load],
    cc: &mut ChunkContacts,
    args: &Shared<'_>,
) {
    chunk_forces::<HERTZ, RATIO, ROLL>(lo, hi, load, cc, args)
}

/// The force pass over the rows `lo..hi` of one chunk, whose loads are `load` and whose
/// contact state is `cc` (see the module documentation).
#[inline(always)]
fn chunk_forces<const HERTZ: bool, const RATIO: bool, const ROLL: bool>(
    lo: usize,
    hi: usize,
    load: &mut [Load],
    cc: &mut ChunkContacts,
    &Shared {
        row_start,
        partner,
        shifts,
        shape,
        motion,
        material,
        table,
        nmat,
        dt,
    }: &Shared<'_>,
) {
    let base = row_start[lo] as usize;
    let ne = row_start[hi] as usize - base;
    let ChunkContacts { sets, cur, spill } = cc;
    let [s0, s1] = sets;
    let (old, new) = if *cur == 0 { (&*s0, s1) } else { (&*s1, s0) };
    let (old_e, _, old_h) = old.valid();
    let Touching {
        entry: new_e,
        row: new_r,
        hist: new_h,
        count: new_count,
    } = new;
    if new_e.len() < ne {
        new_e.resize(ne, 0);
        new_r.resize(ne, 0);
    }

    // This chunk's rows start from zero: only this task adds to them before the spills.
    load.fill(Load::default());

    // 1. select
    let mut cnt = 0usize;
    let end = row_start[hi] as usize;
    for i in lo..hi {
        let si = at(shape, i);
        for k in row_start[i] as usize..row_start[i + 1] as usize {
            if k + PREFETCH_AHEAD < end {
                let q = (at(partner, k + PREFETCH_AHEAD) & INDEX_MASK) as usize;
                prefetch(shape, q);
                prefetch(motion, q);
            }
            let p = at(partner, k);
            let sj = at(shape, (p & INDEX_MASK) as usize);
            let d = sub(add(sj.pos, at(shifts, (p >> INDEX_BITS) as usize)), si.pos);
            let r = si.radius + sj.radius;
            // cnt ≤ entries of this chunk so far < ne ≤ new_e.len()
            *at_mut(new_e, cnt) = k as u32;
            *at_mut(new_r, cnt) = i as u32;
            cnt += (norm2(d) < r * r) as usize;
        }
    }

    if new_h.len() < cnt {
        new_h.resize(cnt, ZERO);
    }

    // 2. force, LANES touching contacts at a time: gather their inputs into
    // structure-of-arrays lanes, evaluate the contact law across the lanes (straight-line
    // code the compiler vectorises), scatter. Unused lanes of the last block hold a
    // force-free dummy contact.
    spill.clear();
    let mut blk = Block::dummy(&table[0]);
    let mut t0 = 0usize;
    let mut b = 0usize;
    while t0 < cnt {
        let m = (cnt - t0).min(LANES);
        if m < LANES {
            blk = Block::dummy(&table[0]);
        }
        for l in 0..m {
            let k = at(new_e, t0 + l) as usize;
            let i = at(new_r, t0 + l) as usize;
            let p = at(partner, k);
            let j = (p & INDEX_MASK) as usize;
            let (si, sj) = (at(shape, i), at(shape, j));
            let (mi, mj) = (at(motion, i), at(motion, j));
            let d = sub(add(sj.pos, at(shifts, (p >> INDEX_BITS) as usize)), si.pos);
            let v = sub(mj.vel, mi.vel);
            let w = axpy(scale(mi.angvel, si.radius), mj.angvel, sj.radius);
            // the history: a merge with the last evaluation's touching set
            while b < old_e.len() && at(old_e, b) < k as u32 {
                b += 1;
            }
            let h = if b < old_e.len() && at(old_e, b) == k as u32 {
                at(old_h, b)
            } else {
                ZERO
            };
            for a in 0..3 {
                blk.d[a][l] = d[a];
                blk.v[a][l] = v[a];
                blk.w[a][l] = w[a];
                blk.h[a][l] = h[a];
                if ROLL {
                    blk.wr[a][l] = mi.angvel[a] - mj.angvel[a];
                }
            }
            blk.ri[l] = si.radius;
            blk.rj[l] = sj.radius;
            if RATIO {
                blk.inv_m[l] = mi.inv_mass + mj.inv_mass;
            }
            if nmat > 1 {
                blk.set_params(
                    l,
                    &table[material[i].0 as usize * nmat + material[j].0 as usize],
                );
            }
        }
        blk.evaluate::<HERTZ, RATIO, ROLL>(dt);
        for l in 0..m {
            let k = at(new_e, t0 + l) as usize;
            let i = at(new_r, t0 + l) as usize;
            let j = (at(partner, k) & INDEX_MASK) as usize;
            let f = [blk.f[0][l], blk.f[1][l], blk.f[2][l]];
            let c = [blk.c[0][l], blk.c[1][l], blk.c[2][l]];
            let mr = if ROLL {
                [blk.mr[0][l], blk.mr[1][l], blk.mr[2][l]]
            } else {
                ZERO
            };
            *at_mut(new_h, t0 + l) = [blk.h[0][l], blk.h[1][l], blk.h[2][l]];
            let li = at_mut(load, i - lo);
            li.force = add(li.force, f);
            li.torque = add(li.torque, axpy(mr, c, blk.ri[l]));
            let tj = sub(scale(c, blk.rj[l]), mr);
            if (lo..hi).contains(&j) {
                let lj = at_mut(load, j - lo);
                lj.force = sub(lj.force, f);
                lj.torque = add(lj.torque, tj);
            } else {
                spill.push(Spill {
                    j: j as u32,
                    force: scale(f, -1.0),
                    torque: tj,
                });
            }
        }
        t0 += m;
    }
    *new_count = cnt;
    *cur = 1 - *cur;
}

/// List entries between a partner's prefetch in the select and its own entry (about ten
/// rows). A partner's records are first read at the leading edge of the sweep, about one
/// cell slab ahead of the row. In a world larger than the cache the hardware prefetchers did
/// not have them there in time: at 400,000 particles a quarter of the force pass's samples
/// waited on the partner's `Motion` without this prefetch.
const PREFETCH_AHEAD: usize = 64;

/// Spills between a target's prefetch and its own addition.
const SPILL_AHEAD: usize = 64;

/// Asks for the cache line of `s[i]`: a hint, with no effect on results, and none where the
/// target has no prefetch instruction. Callers pass indices in range (checked in debug
/// builds); one out of range would only prefetch a useless line.
#[inline(always)]
pub(crate) fn prefetch<T>(s: &[T], i: usize) {
    debug_assert!(i < s.len());
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch never faults, whatever the address, and `wrapping_add` forms the
    // address without the in-bounds requirement of `add`.
    unsafe {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        _mm_prefetch::<_MM_HINT_T0>(s.as_ptr().wrapping_add(i).cast::<i8>());
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (s, i);
}

/// Reads `s[i]` without a bounds check in release builds.
///
/// Used only in the force pass, with indices that are in range by construction of the list:
/// partners and rows are storage indices of the particle set the list was built for (the list
/// is rebuilt whenever the set is re-sorted and particles are never added after the build),
/// entry indices lie in the chunk's own rows, shift codes below 125, the touching entry and row
/// buffers hold at least as many slots as the chunk has entries, and the history buffer as many
/// as it has touching ones. Debug builds check every access.
#[inline(always)]
fn at<T: Copy>(s: &[T], i: usize) -> T {
    debug_assert!(i < s.len());
    // SAFETY: `i < s.len()` by the list invariants stated above (asserted in debug builds).
    unsafe { *s.get_unchecked(i) }
}

/// Mutable counterpart of [`at`], under the same invariants.
#[inline(always)]
fn at_mut<T>(s: &mut [T], i: usize) -> &mut T {
    debug_assert!(i < s.len());
    // SAFETY: `i < s.len()` by the list invariants stated on [`at`] (asserted in debug builds).
    unsafe { s.get_unchecked_mut(i) }
}
