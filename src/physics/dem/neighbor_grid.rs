//! Neighbour search: a dense cell grid filled by counting sort, and a half Verlet list in CSR
//! form whose touching entries carry the tangential contact history (per work chunk, in
//! `ChunkContacts`).
//!
//! At every rebuild the particles are re-sorted into cell order (the slowest cell axis is the
//! longest box axis, so a particle's partners sit within about one slab of it in storage), the
//! list is built, and the history of every pair still listed is carried over: the old list and
//! its touching sets are kept aside and each touching pair looked up in them through the
//! re-sort's order (new storage index to old). A rebuild is due when any particle has moved
//! more than half the skin since the last one.
//!
//! Periodic images are resolved once per rebuild: each entry stores, beside the partner index,
//! the code of the periodic shift to add to the partner's position, so the force kernel needs no
//! minimum-image arithmetic.

use rayon::prelude::*;

use crate::physics::dem::particles::{NO_CLUMP, ParticleSet, Shape};
use crate::physics::math::{V3, ZERO, add, norm2, scale, sub};
use crate::physics::params::Domain;

/// Rows (particles) per work chunk in a world of `n` particles: [`MAX_CHUNK`], or in a world of
/// fewer than 8 × [`MAX_CHUNK`] particles an eighth of them rounded up to a multiple of 64,
/// at least 256, so that a small world still has enough chunks to keep the threads busy (a
/// world of 2,000 particles in chunks of 1,024 had one and a half chunks of work for two
/// threads). A function of the particle count only, never of the thread count: every
/// parallel loop over particles uses these chunks, which is what makes results independent of
/// the pool size.
pub fn chunk_rows(n: usize) -> usize {
    n.div_ceil(8).next_multiple_of(64).clamp(256, MAX_CHUNK)
}

/// The largest work chunk (rows).
pub const MAX_CHUNK: usize = 1024;

/// Bits of a list entry that hold the partner index; the rest hold the periodic shift code.
pub(crate) const INDEX_BITS: u32 = 25;
pub(crate) const INDEX_MASK: u32 = (1 << INDEX_BITS) - 1;
/// Largest number of particles a world may hold (the list packs indices into 25 bits).
pub const MAX_PARTICLES: usize = INDEX_MASK as usize;

/// The cell grid of one rebuild.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub(crate) struct CellGrid {
    lo: V3,
    inv_cell: V3,
    dims: [usize; 3],
    periodic: [bool; 3],
    /// Axes from slowest to fastest varying in the linear cell index.
    order: [usize; 3],
}

impl CellGrid {
    /// A grid of cells at least `cutoff` wide over the domain's periodic axes and over the
    /// particles' bounding box on the others (so that a few particles in a large box do not pay
    /// for empty cells), with at most about 4 cells per particle.
    pub(crate) fn new(domain: &Domain, cutoff: f64, shapes: &[Shape]) -> Self {
        let mut lo = domain.lo;
        let mut len = domain.len();
        for a in 0..3 {
            if !domain.periodic[a] {
                let (mn, mx) = shapes
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(mn, mx), s| {
                        (mn.min(s.pos[a]), mx.max(s.pos[a]))
                    });
                lo[a] = mn;
                len[a] = (mx - mn).max(cutoff);
            }
        }
        let mut cell = cutoff;
        let max_cells = (4 * shapes.len()).max(64) as f64;
        let count = |c: f64| {
            (0..3)
                .map(|a| (len[a] / c).floor().max(1.0))
                .product::<f64>()
        };
        // Coarsen until the grid is small enough (bounded: a non-finite extent, which the
        // step's own check reports, just gets the coarsest grid).
        for _ in 0..4096 {
            if count(cell) <= max_cells {
                break;
            }
            cell *= 1.25;
        }
        let mut dims = [1usize; 3];
        let mut inv_cell = [0.0; 3];
        for a in 0..3 {
            dims[a] = ((len[a] / cell).floor() as usize).clamp(1, 1 << 20);
            inv_cell[a] = dims[a] as f64 / len[a];
        }
        let mut order = [0usize, 1, 2];
        // Longest axis slowest: a particle's neighbours then lie within about one slab of it.
        order.sort_by(|&a, &b| len[b].total_cmp(&len[a]).then(a.cmp(&b)));
        CellGrid {
            lo,
            inv_cell,
            dims,
            periodic: domain.periodic,
            order,
        }
    }

    pub(crate) fn cell_count(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    #[inline]
    fn coord(&self, p: V3) -> [usize; 3] {
        let mut c = [0usize; 3];
        for a in 0..3 {
            // floor without a libm call (the portable x86-64 target has no rounding instruction)
            let f = (p[a] - self.lo[a]) * self.inv_cell[a];
            let t = f as i64;
            let i = t - ((t as f64) > f) as i64;
            let n = self.dims[a] as i64;
            c[a] = if self.periodic[a] {
                i.rem_euclid(n) as usize
            } else {
                i.clamp(0, n - 1) as usize
            };
        }
        c
    }

    #[inline]
    fn linear(&self, c: [usize; 3]) -> usize {
        let [a, b, d] = self.order;
        (c[a] * self.dims[b] + c[b]) * self.dims[d] + c[d]
    }

    /// The cell coordinates of a linear cell index (the inverse of [`CellGrid::linear`]).
    #[inline]
    fn unlinear(&self, lin: usize) -> [usize; 3] {
        let [a, b, d] = self.order;
        let mut c = [0usize; 3];
        c[d] = lin % self.dims[d];
        let t = lin / self.dims[d];
        c[b] = t % self.dims[b];
        c[a] = t / self.dims[b];
        c
    }

    #[inline]
    pub(crate) fn cell_of(&self, p: V3) -> usize {
        self.linear(self.coord(p))
    }

    /// The cells of the 3×3×3 stencil around `c`, each with the periodic image (in periods per
    /// axis) under which its particles are neighbours of `c`'s: a cell reached by wrapping past
    /// the upper end holds particles near the lower end, seen one period up, and the other way
    /// round. Out-of-range cells on bounded axes are dropped. A periodic axis of one or two cells
    /// yields the same cell under different images, each checked (the box is more than twice the
    /// cut-off, so at most one image of a pair is in range).
    fn stencil(&self, c: [usize; 3], out: &mut Vec<(usize, [i64; 3])>) {
        out.clear();
        for dx in -1i64..=1 {
            for dy in -1i64..=1 {
                for dz in -1i64..=1 {
                    let off = [dx, dy, dz];
                    let mut q = [0usize; 3];
                    let mut image = [0i64; 3];
                    let mut ok = true;
                    for a in 0..3 {
                        let n = self.dims[a] as i64;
                        let v = c[a] as i64 + off[a];
                        if self.periodic[a] {
                            // one step past either end at most: no division needed
                            let (w, im) = if v < 0 {
                                (v + n, -1)
                            } else if v >= n {
                                (v - n, 1)
                            } else {
                                (v, 0)
                            };
                            q[a] = w as usize;
                            image[a] = im;
                        } else if v < 0 || v >= n {
                            ok = false;
                        } else {
                            q[a] = v as usize;
                        }
                    }
                    if ok {
                        out.push((self.linear(q), image));
                    }
                }
            }
        }
    }
}

/// Touching pairs of one chunk at the last force evaluation, with their tangential history,
/// and the forces its rows owe to particles outside the chunk.
///
/// The contact history lives here rather than beside every list entry: only the touching pairs
/// hold any (at 100 g about half of the listed ones), so the force pass streams only their
/// history. Two sets alternate: `cur` is the last evaluation's, the other receives the next
/// evaluation's. A pair of the new set takes its history from the old set (zero for a pair that
/// has just come into contact); a pair that separated is left behind with the old set.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub(crate) struct ChunkContacts {
    pub sets: [Touching; 2],
    pub cur: usize,
    /// Loads on particles outside the chunk, applied after the parallel pass in chunk order.
    pub spill: Vec<Spill>,
}

/// One evaluation's touching entries of a chunk: ascending list entry indices, with their rows
/// and history. The entry and row buffers keep their length (the select writes a slot for
/// every listed entry) so that no step re-initialises them; `count` says how much of each
/// buffer is valid.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub(crate) struct Touching {
    pub entry: Vec<u32>,
    pub row: Vec<u32>,
    /// Tangential spring elongation ξ of each touching entry (m).
    pub hist: Vec<V3>,
    pub count: usize,
}

impl Touching {
    /// Empties the set, keeping the buffers' allocations.
    fn clear(&mut self) {
        self.count = 0;
        self.entry.clear();
        self.row.clear();
        self.hist.clear();
    }

    fn push(&mut self, k: u32, i: u32, h: V3) {
        self.entry.push(k);
        self.row.push(i);
        self.hist.push(h);
        self.count += 1;
    }

    /// The valid part: entries, rows and history.
    pub(crate) fn valid(&self) -> (&[u32], &[u32], &[V3]) {
        let n = self.count;
        (&self.entry[..n], &self.row[..n], &self.hist[..n])
    }
}

impl ChunkContacts {
    /// The last evaluation's touching set.
    fn current(&self) -> &Touching {
        &self.sets[self.cur]
    }
}

/// A load owed to particle `j` by a contact of another chunk.
#[derive(Clone, Copy, Debug, serde::Serialize, serde::Deserialize)]
pub(crate) struct Spill {
    pub j: u32,
    pub force: V3,
    pub torque: V3,
}

/// The half Verlet list with its history.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub(crate) struct NeighborList {
    /// CSR row starts, one row per particle plus the end.
    pub row_start: Vec<u32>,
    /// Partner index (low [`INDEX_BITS`] bits) and periodic shift code (high bits).
    pub partner: Vec<u32>,
    /// Shift vectors by code (m).
    pub shifts: Vec<V3>,
    /// Positions at the last build (m), for the displacement criterion.
    pub pos_at_build: Vec<V3>,
    /// Per-chunk contact state: the touching entries and their history.
    pub chunks: Vec<ChunkContacts>,
    /// Working storage of the rebuild, kept between rebuilds so that a rebuild allocates
    /// nothing once the sizes have settled (freed and re-allocated temporaries of this size
    /// would stay in the allocator's heap as high water). Not part of the state: every rebuild
    /// overwrites it, so checkpoints leave it out.
    #[serde(skip)]
    scratch: RebuildScratch,
}

/// See [`NeighborList::scratch`].
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
struct RebuildScratch {
    /// Cell of each particle.
    cells: Vec<u32>,
    /// First particle of each cell (counting sort), and the fill cursor.
    start: Vec<u32>,
    fill: Vec<u32>,
    /// New storage order.
    order: Vec<u32>,
    /// Periodic image of each clump member (periods per axis), before and after the sort.
    image: Vec<[i8; 3]>,
    image_sorted: Vec<[i8; 3]>,
    /// Positions in the box, when some clump member lies outside it.
    wrapped: Vec<Shape>,
    /// Each chunk's row lengths and partners.
    built: Vec<(Vec<u32>, Vec<u32>)>,
    /// The list of the previous build (rows, partners and touching sets in the storage order
    /// before the re-sort), for carrying the history over.
    old: OldList,
}

fn shift_code(s: [i64; 3]) -> u32 {
    assert!(
        s.iter().all(|x| x.abs() <= 2),
        "a neighbour pair {s:?} periods apart: the list encodes at most ±2 (a clump member far \
         outside the periodic box)"
    );
    ((s[0] + 2) * 25 + (s[1] + 2) * 5 + (s[2] + 2)) as u32
}

impl NeighborList {
    /// Wraps free particles into the box on periodic axes, re-sorts every particle into cell
    /// order, and rebuilds the list, keeping the history of every pair that is still listed.
    pub(crate) fn rebuild(
        &mut self,
        ps: &mut ParticleSet,
        domain: &Domain,
        skin: f64,
        max_radius: f64,
    ) {
        let n = ps.len();
        let len = domain.len();
        self.shifts = (0..125)
            .map(|c| {
                let s = [c / 25 - 2, (c / 5) % 5 - 2, c % 5 - 2];
                let mut v = ZERO;
                for a in 0..3 {
                    if domain.periodic[a] {
                        v[a] = s[a] as f64 * len[a];
                    }
                }
                v
            })
            .collect();

        // The old list is kept aside (its history is looked up through the re-sort's order);
        // the new one is built into the buffers of the one before it.
        let mut sc = std::mem::take(&mut self.scratch);
        std::mem::swap(&mut self.row_start, &mut sc.old.row_start);
        std::mem::swap(&mut self.partner, &mut sc.old.partner);
        sc.old.sets.clear();
        if sc.old.row_start.len() != n + 1 || self.chunks.len() != n.div_ceil(chunk_rows(n)) {
            // The first build (or one after particles were added): nothing to carry.
            sc.old.row_start.clear();
        } else {
            // Each chunk's current touching set, taken out (the chunk's other set receives the
            // new one, and this one's buffers go back to the chunk after the transfer).
            sc.old.sets.extend(
                self.chunks
                    .iter_mut()
                    .map(|cc| std::mem::take(&mut cc.sets[cc.cur])),
            );
            sc.old.index_rows(n);
        }

        // Wrap free particles into the box. Clump members are placed from their body's pose
        // and keep their position; `image` counts the periods that bring each into the box.
        sc.image.clear();
        let mut any_image = false;
        for a in 0..3 {
            if domain.periodic[a] {
                if sc.image.is_empty() {
                    sc.image.resize(n, [0; 3]);
                }
                for ((s, &c), im) in ps.shape.iter_mut().zip(&ps.clump).zip(sc.image.iter_mut()) {
                    let w = domain.lo[a] + (s.pos[a] - domain.lo[a]).rem_euclid(len[a]);
                    if c == NO_CLUMP {
                        s.pos[a] = w;
                    } else {
                        im[a] = ((w - s.pos[a]) / len[a]).round() as i8;
                        any_image |= im[a] != 0;
                    }
                }
            }
        }

        // Counting sort into cell order (stable: ties keep their current order).
        let cutoff = 2.0 * max_radius + skin;
        let grid = CellGrid::new(domain, cutoff, &ps.shape);
        sc.cells.clear();
        ps.shape
            .par_iter()
            .map(|s| grid.cell_of(s.pos) as u32)
            .collect_into_vec(&mut sc.cells);
        let start = &mut sc.start;
        start.clear();
        start.resize(grid.cell_count() + 1, 0);
        for &c in &sc.cells {
            start[c as usize + 1] += 1;
        }
        for c in 0..grid.cell_count() {
            start[c + 1] += start[c];
        }
        sc.fill.clear();
        sc.fill.extend_from_slice(start);
        sc.order.clear();
        sc.order.resize(n, 0);
        for (k, &c) in sc.cells.iter().enumerate() {
            sc.order[sc.fill[c as usize] as usize] = k as u32;
            sc.fill[c as usize] += 1;
        }
        ps.permute(&sc.order);
        // Images in the new order (all zero without periodic axes: an empty table).
        sc.image_sorted.clear();
        if !sc.image.is_empty() {
            let image = &sc.image;
            sc.image_sorted
                .extend(sc.order.iter().map(|&o| image[o as usize]));
        }
        // Positions in the box (members shifted by their image), for the search; the stored
        // positions themselves when no member is outside the box.
        sc.wrapped.clear();
        if any_image {
            sc.wrapped
                .extend(ps.shape.iter().zip(&sc.image_sorted).map(|(s, im)| Shape {
                    pos: std::array::from_fn(|a| s.pos[a] + im[a] as f64 * len[a]),
                    radius: s.radius,
                }));
        }
        // Build the half list: each pair once, in the row of its lower storage index.
        let shapes: &[Shape] = if any_image { &sc.wrapped } else { &ps.shape };
        let image = |j: usize| -> [i8; 3] {
            if any_image {
                sc.image_sorted[j]
            } else {
                [0; 3]
            }
        };
        // Without clumps and frozen particles nothing is excluded from the list.
        let simple =
            ps.clump.iter().all(|&c| c == NO_CLUMP) && ps.motion.iter().all(|m| m.inv_mass > 0.0);
        let clump = &ps.clump;
        let motion = &ps.motion;
        let start = &sc.start;
        let (cells, order) = (&sc.cells, &sc.order);
        let chunk = chunk_rows(n);
        let nchunks = n.div_ceil(chunk);
        sc.built.resize_with(nchunks, Default::default);
        sc.built.truncate(nchunks);
        sc.built
            .par_iter_mut()
            .enumerate()
            .for_each(|(c, (counts, partners))| {
                let lo = c * chunk;
                let hi = (lo + chunk).min(n);
                counts.clear();
                partners.clear();
                let mut stencil = Vec::with_capacity(27);
                let mut cands = Candidates::default();
                let mut keep: Vec<u8> = Vec::new();
                // Rows in the same cell (consecutive in storage) share their stencil: its
                // candidates are gathered once for the group, in stencil order and ascending
                // within each cell, and each row keeps those after it and in range. A row's
                // entries are thus the same, in the same order, as a per-row walk of the
                // stencil would give.
                let mut i = lo;
                while i < hi {
                    // The group: the rest of row i's cell in this chunk (the sort's cells).
                    let lin = cells[order[i] as usize] as usize;
                    let g1 = (start[lin + 1] as usize).min(hi);
                    grid.stencil(grid.unlinear(lin), &mut stencil);
                    cands.clear();
                    for &(q, im) in &stencil {
                        let (a, b) = (start[q] as usize, start[q + 1] as usize);
                        let a = a.max(i + 1);
                        if a >= b {
                            continue;
                        }
                        let shift: V3 = std::array::from_fn(|a| im[a] as f64 * len[a]);
                        let code = shift_code(im) << INDEX_BITS;
                        let im8: [i8; 3] = std::array::from_fn(|a| im[a] as i8);
                        // A cell's particles are consecutive: one exact-length copy per column.
                        let cell = &shapes[a..b];
                        let idx = a as u32..b as u32;
                        cands.x.extend(cell.iter().map(|s| s.pos[0] + shift[0]));
                        cands.y.extend(cell.iter().map(|s| s.pos[1] + shift[1]));
                        cands.z.extend(cell.iter().map(|s| s.pos[2] + shift[2]));
                        cands.r.extend(cell.iter().map(|s| s.radius));
                        cands.j.extend(idx.clone());
                        cands.code.extend(idx.map(|j| code | j));
                        if !simple {
                            cands.im.extend(std::iter::repeat_n(im8, b - a));
                        }
                    }
                    for i in i..g1 {
                        let si = shapes[i];
                        let before = partners.len();
                        if simple {
                            // No exclusions and no clump members (whose images would add to
                            // the cell's): test every candidate (straight-line code over
                            // the candidate arrays), then keep the ones after the row and in
                            // range (branch-free: every entry written, the count advanced
                            // for the kept ones; the test is unpredictable).
                            let [xi, yi, zi] = si.pos;
                            let ri = si.radius;
                            keep.clear();
                            keep.extend(
                                cands
                                    .x
                                    .iter()
                                    .zip(&cands.y)
                                    .zip(&cands.z)
                                    .zip(&cands.r)
                                    .zip(&cands.j)
                                    .map(|((((&x, &y), &z), &rj), &j)| {
                                        let (dx, dy, dz) = (x - xi, y - yi, z - zi);
                                        let r = ri + rj + skin;
                                        ((dx * dx + dy * dy + dz * dz < r * r) & (j as usize > i))
                                            as u8
                                    }),
                            );
                            partners.resize(before + keep.len(), 0);
                            let out = &mut partners[before..];
                            let mut cnt = 0usize;
                            for (&k, &e) in keep.iter().zip(&cands.code) {
                                out[cnt] = e;
                                cnt += k as usize;
                            }
                            partners.truncate(before + cnt);
                        } else {
                            let frozen_i = motion[i].inv_mass == 0.0;
                            let im_i = image(i);
                            for k in 0..cands.j.len() {
                                let j = cands.j[k] as usize;
                                let d = sub([cands.x[k], cands.y[k], cands.z[k]], si.pos);
                                let r = si.radius + cands.r[k] + skin;
                                // exclusions tested only for the few candidates in range
                                if j > i
                                    && norm2(d) < r * r
                                    && !(clump[i] != NO_CLUMP && clump[i] == clump[j])
                                    && !(frozen_i && motion[j].inv_mass == 0.0)
                                {
                                    // the shift the kernel adds to the stored (unwrapped)
                                    // positions
                                    let im_j = image(j);
                                    let s: [i64; 3] = std::array::from_fn(|a| {
                                        cands.im[k][a] as i64 + im_j[a] as i64 - im_i[a] as i64
                                    });
                                    partners.push(j as u32 | (shift_code(s) << INDEX_BITS));
                                }
                            }
                        }
                        counts.push((partners.len() - before) as u32);
                    }
                    i = g1;
                }
            });
        self.row_start.clear();
        self.row_start.reserve(n + 1);
        self.row_start.push(0);
        let mut total = 0u32;
        for (counts, _) in &sc.built {
            for &k in counts {
                total += k;
                self.row_start.push(total);
            }
        }
        self.partner.clear();
        self.partner.reserve(total as usize);
        for (_, p) in &sc.built {
            self.partner.extend_from_slice(p);
        }

        // Carry the history over: each chunk's touching set starts as the entries that hold
        // some (the next evaluation takes their history from it).
        let shapes = &ps.shape;
        let shift_table = &self.shifts;
        let row_start = &self.row_start;
        let partner = &self.partner;
        let old = &sc.old;
        self.chunks.resize_with(nchunks, ChunkContacts::default);
        self.chunks.truncate(nchunks);
        self.chunks.par_iter_mut().enumerate().for_each(|(c, cc)| {
            let lo = c * chunk;
            let hi = (lo + chunk).min(n);
            cc.cur = 1 - cc.cur;
            let set = &mut cc.sets[cc.cur];
            set.clear();
            for i in lo..hi {
                let si = shapes[i];
                for k in row_start[i] as usize..row_start[i + 1] as usize {
                    let p = partner[k];
                    let j = (p & INDEX_MASK) as usize;
                    // The force evaluation that follows sees these same positions and
                    // drops the history of every pair not touching: look up only the
                    // touching ones.
                    let sj = shapes[j];
                    let d = sub(add(sj.pos, shift_table[(p >> INDEX_BITS) as usize]), si.pos);
                    let r = si.radius + sj.radius;
                    if norm2(d) < r * r {
                        let h = old.lookup(order[i], order[j]);
                        if h != ZERO {
                            set.push(k as u32, i as u32, h);
                        }
                    }
                }
            }
        });
        for (cc, old) in self.chunks.iter_mut().zip(sc.old.sets.drain(..)) {
            cc.sets[1 - cc.cur] = old;
        }
        self.scratch = sc;
        self.pos_at_build.clear();
        self.pos_at_build.extend(ps.shape.iter().map(|s| s.pos));
    }

    /// Number of listed pairs.
    pub(crate) fn entries(&self) -> usize {
        self.partner.len()
    }

    /// The tangential history of entry `k`, in row `i` (m): zero unless the pair touched at the
    /// last force evaluation.
    pub(crate) fn history(&self, i: usize, k: usize) -> V3 {
        let n = self.row_start.len().saturating_sub(1);
        let Some(cc) = self.chunks.get(i / chunk_rows(n)) else {
            return ZERO;
        };
        let (entries, _, hist) = cc.current().valid();
        entries.binary_search(&(k as u32)).map_or(ZERO, |t| hist[t])
    }

    /// Partner storage index and shift vector of entry `k`.
    #[inline(always)]
    pub(crate) fn partner_of(&self, k: usize) -> (usize, V3) {
        let p = self.partner[k];
        (
            (p & INDEX_MASK) as usize,
            self.shifts[(p >> INDEX_BITS) as usize],
        )
    }

    /// Vector from particle `i` to its partner in entry `k` (m).
    #[inline(always)]
    pub(crate) fn separation(&self, ps: &ParticleSet, i: usize, k: usize) -> (usize, V3) {
        let (j, s) = self.partner_of(k);
        (j, sub(add(ps.shape[j].pos, s), ps.shape[i].pos))
    }
}

/// The neighbour candidates of a group of rows, in columns: the particles of the stencil's
/// cells, at their positions under each cell's periodic image.
#[derive(Default)]
struct Candidates {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    r: Vec<f64>,
    /// Storage index.
    j: Vec<u32>,
    /// The list entry of a particle without an image of its own: the index with the cell's
    /// periodic shift code.
    code: Vec<u32>,
    /// The cell's periodic image (periods per axis); only where some pairs are excluded or
    /// clump members carry images of their own (the branchy path).
    im: Vec<[i8; 3]>,
}

impl Candidates {
    fn clear(&mut self) {
        self.x.clear();
        self.y.clear();
        self.z.clear();
        self.r.clear();
        self.j.clear();
        self.code.clear();
        self.im.clear();
    }
}

/// See [`RebuildScratch::old`].
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
struct OldList {
    row_start: Vec<u32>,
    partner: Vec<u32>,
    /// Each chunk's touching set (taken out of the chunks for the rebuild).
    sets: Vec<Touching>,
    /// Each row's first slot in its chunk's touching set.
    first: Vec<u32>,
}

impl OldList {
    /// Indexes the touching sets by row (see [`OldList::first`]) for a list of `n` rows.
    fn index_rows(&mut self, n: usize) {
        self.first.clear();
        self.first.resize(n, 0);
        self.first
            .par_chunks_mut(chunk_rows(n))
            .zip(self.sets.par_iter())
            .enumerate()
            .for_each(|(c, (first, set))| {
                let lo = c * chunk_rows(n);
                let (_, rows, _) = set.valid();
                let mut t = 0usize;
                for (i, f) in (lo..).zip(first.iter_mut()) {
                    while t < rows.len() && (rows[t] as usize) < i {
                        t += 1;
                    }
                    *f = t as u32;
                }
            });
    }

    /// The history of the pair of old storage indices `a` and `b`, oriented from `a` to `b`
    /// (zero when they were not touching, or not listed). The old half list holds the pair in
    /// the row of its lower index, oriented from that particle to its partner.
    fn lookup(&self, a: u32, b: u32) -> V3 {
        let (lo, hi) = if a < b { (a, b) } else { (b, a) };
        let (lo, n) = (lo as usize, self.first.len());
        if lo + 1 >= self.row_start.len() {
            return ZERO;
        }
        let chunk = chunk_rows(n);
        let (entries, _, hist) = self.sets[lo / chunk].valid();
        let t0 = self.first[lo] as usize;
        let t1 = if lo + 1 < n && (lo + 1) % chunk != 0 {
            self.first[lo + 1] as usize
        } else {
            entries.len()
        };
        for (&k, &h) in entries[t0..t1].iter().zip(&hist[t0..t1]) {
            if self.partner[k as usize] & INDEX_MASK == hi {
                return if a < b { h } else { scale(h, -1.0) };
            }
        }
        ZERO
    }
}
