//! The particle–particle force pass.
//!
//! Work is split into fixed chunks of [`CHUNK`] rows. For each chunk, in parallel:
//!
//! 1. *select*: walk the chunk's list entries, reading only positions and radii, and write the
//!    touching ones into a compact array (branch-free: every entry is written, the count advances
//!    only for touching ones);
//! 2. *forget*: clear the history of entries that touched at the last evaluation and no longer
//!    do (a merge of two sorted arrays, so separated pairs cost nothing per step);
//! 3. *force*: evaluate the contact law for the touching entries and add the results to both
//!    particles when both are rows of the chunk, or to the row and to a spill array when the
//!    partner belongs to another chunk.
//!
//! Spills are then applied in chunk order. Every particle's force is therefore summed in an
//! order fixed by the list alone, whatever the number of threads: bitwise identical results
//! without atomics or locks.

use rayon::prelude::*;

use crate::physics::dem::contact::{PairParams, contact_force, relative_velocity};
use crate::physics::dem::neighbor_grid::{
    CHUNK, ChunkContacts, INDEX_BITS, INDEX_MASK, NeighborList, Spill,
};
use crate::physics::dem::particles::{Load, ParticleSet};
use crate::physics::math::{V3, ZERO, add, axpy, norm2, scale, sub};

/// Computes every particle–particle contact force into `ps.load` (overwriting it) and returns
/// the number of touching pairs.
pub(crate) fn pair_forces<const HERTZ: bool, const RATIO: bool, const ROLL: bool>(
    list: &mut NeighborList,
    ps: &mut ParticleSet,
    table: &[PairParams],
    nmat: usize,
    dt: f64,
) -> usize {
    let n = ps.len();
    let nchunks = n.div_ceil(CHUNK);
    let NeighborList {
        row_start,
        partner,
        hist,
        shifts,
        chunks,
        ..
    } = list;
    let (row_start, partner, shifts) = (&row_start[..], &partner[..], &shifts[..]);

    // Each chunk's rows own a contiguous run of entries: hand each its slice of the history.
    let mut hist_slices: Vec<&mut [V3]> = Vec::with_capacity(nchunks);
    let mut rest: &mut [V3] = &mut hist[..];
    for c in 0..nchunks {
        let lo = row_start[c * CHUNK] as usize;
        let hi = row_start[((c + 1) * CHUNK).min(n)] as usize;
        let (a, b) = rest.split_at_mut(hi - lo);
        hist_slices.push(a);
        rest = b;
    }

    let shape = &ps.shape[..];
    let motion = &ps.motion[..];
    let material = &ps.material[..];
    ps.load
        .par_chunks_mut(CHUNK)
        .zip(hist_slices.into_par_iter())
        .zip(chunks.par_iter_mut())
        .enumerate()
        .for_each(|(c, ((load, hist), cc))| {
            let lo = c * CHUNK;
            let hi = (lo + CHUNK).min(n);
            let base = row_start[lo] as usize;
            let ne = row_start[hi] as usize - base;
            let nxt = 1 - cc.cur;
            let ChunkContacts {
                entry,
                row,
                count,
                cur,
                spill,
            } = cc;
            let [e0, e1] = entry;
            let [r0, r1] = row;
            let (old_e, new_e, new_r) = if nxt == 1 {
                (&*e0, e1, r1)
            } else {
                (&*e1, e0, r0)
            };
            let old_e = &old_e[..count[*cur]];
            if new_e.len() < ne {
                new_e.resize(ne, 0);
                new_r.resize(ne, 0);
            }

            // This chunk's rows start from zero: only this task adds to them before the spills.
            load.fill(Load::default());

            // 1. select
            let mut cnt = 0usize;
            for i in lo..hi {
                let si = at(shape, i);
                for k in row_start[i] as usize..row_start[i + 1] as usize {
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
            let new_e_valid = &new_e[..cnt];

            // 2. forget the history of pairs that separated
            let mut b = 0usize;
            for &k in old_e {
                while b < cnt && new_e_valid[b] < k {
                    b += 1;
                }
                if b >= cnt || new_e_valid[b] != k {
                    hist[k as usize - base] = ZERO;
                }
            }

            // 3. force
            spill.clear();
            for t in 0..cnt {
                let k = at(new_e, t) as usize;
                let i = at(new_r, t) as usize;
                let p = at(partner, k);
                let j = (p & INDEX_MASK) as usize;
                let si = at(shape, i);
                let sj = at(shape, j);
                let d = sub(add(sj.pos, at(shifts, (p >> INDEX_BITS) as usize)), si.pos);
                let dist = norm2(d).sqrt();
                let nrm = scale(d, 1.0 / dist);
                let delta = si.radius + sj.radius - dist;
                let mi = at(motion, i);
                let mj = at(motion, j);
                let v_rel = relative_velocity(
                    mi.vel, mi.angvel, si.radius, mj.vel, mj.angvel, sj.radius, nrm,
                );
                let r_eff = if HERTZ || ROLL {
                    si.radius * sj.radius / (si.radius + sj.radius)
                } else {
                    0.0
                };
                let m_eff = if RATIO {
                    1.0 / (mi.inv_mass + mj.inv_mass)
                } else {
                    0.0
                };
                let w_rel = if ROLL {
                    sub(mi.angvel, mj.angvel)
                } else {
                    ZERO
                };
                let pp = if nmat == 1 {
                    &table[0]
                } else {
                    &table[material[i].0 as usize * nmat + material[j].0 as usize]
                };
                let h = at_mut(hist, k - base);
                let out = contact_force::<HERTZ, RATIO, ROLL>(
                    pp, dt, nrm, delta, v_rel, r_eff, m_eff, w_rel, *h,
                );
                *h = out.hist;
                let li = at_mut(load, i - lo);
                li.force = add(li.force, out.force);
                li.torque = add(li.torque, axpy(out.roll_torque, out.n_cross_ft, si.radius));
                let tj = sub(scale(out.n_cross_ft, sj.radius), out.roll_torque);
                if (lo..hi).contains(&j) {
                    let lj = at_mut(load, j - lo);
                    lj.force = sub(lj.force, out.force);
                    lj.torque = add(lj.torque, tj);
                } else {
                    spill.push(Spill {
                        j: j as u32,
                        force: scale(out.force, -1.0),
                        torque: tj,
                    });
                }
            }
            count[nxt] = cnt;
            *cur = nxt;
        });

    let mut touching = 0usize;
    for cc in chunks.iter() {
        touching += cc.count[cc.cur];
        for s in &cc.spill {
            let l: &mut Load = &mut ps.load[s.j as usize];
            l.force = add(l.force, s.force);
            l.torque = add(l.torque, s.torque);
        }
    }
    touching
}

/// Reads `s[i]` without a bounds check in release builds.
///
/// Used only in the force pass, with indices that are in range by construction of the list:
/// partners and rows are storage indices of the particle set the list was built for (the list
/// is rebuilt whenever the set is re-sorted and particles are never added after the build),
/// entry indices lie in the chunk's own rows, shift codes below 125, and the touching buffers
/// hold at least as many slots as the chunk has entries. Debug builds check every access.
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
