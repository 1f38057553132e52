// The coupling's exchange on the device: the fluid cells' sums from the grains (the CPU's
// `CoupledWorld` averaging, step 1) and the fluid's force on each grain from the cells' fields
// (step 3), so that a coupled step moves a few words per cell instead of the grains' motion.
//
// Each cell's sums are gathered by one workgroup from the grains of the DEM's cells its weights
// can reach (the DEM's cell lists as its last rebuild sorted them, each cell in grain order,
// widened by the skin the grains may have moved since), in a fixed partition and a fixed tree
// (no floating-point atomics): bitwise the same from run to run; against the CPU's sums in
// storage order the same to rounding.

enable wgpu_f64;

// X (u32): grains (0), cells (1), cells per axis (2-4), top-face patches (5), index of the
// first patch word in F (6), of the first cell word (7), of the first row word (8), the DEM's
// cells per axis (9-11).
const X_N: u32 = 0u;
const X_NC: u32 = 1u;
const X_DIMS: u32 = 2u;
const X_NPATCH: u32 = 5u;
const X_PATCHES: u32 = 6u;
const X_CELLS: u32 = 7u;
const X_ROWS: u32 = 8u;
const X_DEM_NC: u32 = 9u;
// F (f64): the grid's lower corner (0-2) and cell edges (3-5), the water's density (6),
// gravity (7), the load's share (8), the DEM cells' lower corner (9-11) and edges (12-14), the
// widening of a cell's reach (15);
// per top-face patch its x range, y range and level (5 words); per cell the drag coefficient
// per solid volume, the fluid velocity (3), the pressure gradient (3) and 1 where the cell is
// active (CELL_WORDS); per grain row the weight correction of inertia scaling (xyz).
const F_LO: u32 = 0u;
const F_CELL: u32 = 3u;
const F_RHO: u32 = 6u;
const F_GRAV: u32 = 7u;
const F_SCALE: u32 = 8u;
const F_DEM_LO: u32 = 9u;
const F_DEM_CELL: u32 = 12u;
const F_PAD: u32 = 15u;
const PATCH_WORDS: u32 = 5u;
const CELL_WORDS: u32 = 8u;
const SUM_WORDS: u32 = 8u;
const NO_CLUMP: u32 = 0xffffffffu;
const WG: u32 = 64u;
const PI: f64 = 3.141592653589793;

@group(0) @binding(0) var<storage, read> X: array<u32>;
@group(0) @binding(1) var<storage, read> F: array<f64>;
@group(0) @binding(2) var<storage, read> pos: array<vec4<f64>>;
@group(0) @binding(3) var<storage, read> vel: array<vec4<f64>>;
@group(0) @binding(4) var<storage, read> member_of: array<u32>;
// per cell: the solid volume, its momentum (3), Σ d³ and Σ d² (SUM_WORDS, two unused)
@group(0) @binding(5) var<storage, read_write> sums: array<f64>;
// per grain row: the force the DEM step reads as external (xyz)
@group(0) @binding(6) var<storage, read_write> ext: array<vec4<f64>>;
// the DEM's cell lists: each cell's first entry in `sorted` (and the end), the grains by cell
@group(0) @binding(7) var<storage, read> cell_start: array<u32>;
@group(0) @binding(8) var<storage, read> sorted: array<u32>;

struct Axis {
    lo: u32,
    hi: u32,
    t: f64,
}

// FluidGrid::axis_weights: the cells below and above position `s` (in cells from the first
// centre) and the weight of the one above, folded onto the end cell beyond the centres.
fn axis_weights(n: u32, s: f64) -> Axis {
    if n == 1u || s <= 0.0 {
        return Axis(0u, 0u, 0.0);
    }
    if s >= f64(n - 1u) {
        return Axis(n - 1u, n - 1u, 0.0);
    }
    let i = floor(s);
    return Axis(u32(i), u32(i) + 1u, s - i);
}

fn axes(p: vec3<f64>) -> array<Axis, 3> {
    var out: array<Axis, 3>;
    for (var a = 0u; a < 3u; a++) {
        let s = (p[a] - F[F_LO + a]) / F[F_CELL + a] - 0.5;
        out[a] = axis_weights(X[X_DIMS + a], s);
    }
    return out;
}

fn inside_grid(p: vec3<f64>) -> bool {
    let top = F[F_LO + 2u] + f64(X[X_DIMS + 2u]) * F[F_CELL + 2u];
    return p.z >= F[F_LO + 2u] && p.z <= top;
}

fn cell_index(c: vec3<u32>) -> u32 {
    return c.x + X[X_DIMS] * (c.y + X[X_DIMS + 1u] * c.z);
}

struct Corner {
    cell: u32,
    w: f64,
}

// The cell of corner `m` (bit a: the cell above along axis a) and its weight.
fn corner(ax: array<Axis, 3>, m: u32) -> Corner {
    var c = vec3<u32>(0u);
    var w: f64 = 1.0;
    for (var a = 0u; a < 3u; a++) {
        if ((m >> a) & 1u) == 1u {
            c[a] = ax[a].hi;
            w *= ax[a].t;
        } else {
            c[a] = ax[a].lo;
            w *= 1.0 - ax[a].t;
        }
    }
    return Corner(cell_index(c), w);
}

var<workgroup> part: array<array<f64, 6>, WG>;

// The DEM cell of x along axis a, clamped to the grid as the DEM's binning does.
fn dem_coord(x: f64, a: u32) -> u32 {
    let c = i32(floor((x - F[F_DEM_LO + a]) / F[F_DEM_CELL + a]));
    return u32(clamp(c, 0, i32(X[X_DEM_NC + a]) - 1));
}

// One workgroup a cell: each thread the DEM cells of its stride among those the cell's
// weights reach (its centre ± a cell, to the grid's end where the weights fold, widened by
// the skin), each DEM cell's grains in order; then a tree over the threads.
@compute @workgroup_size(WG)
fn cell_sums(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let c = wid.x;
    let l = lid.x;
    let nx = X[X_DIMS];
    let ny = X[X_DIMS + 1u];
    let cc = vec3<u32>(c % nx, (c / nx) % ny, c / (nx * ny));
    var from_c = vec3<u32>(0u);
    var span = vec3<u32>(1u);
    for (var a = 0u; a < 3u; a++) {
        let h = F[F_CELL + a];
        let centre = F[F_LO + a] + (f64(cc[a]) + 0.5) * h;
        var lo = 0u;
        var hi = X[X_DEM_NC + a] - 1u;
        if cc[a] > 0u {
            lo = dem_coord(centre - h - F[F_PAD], a);
        }
        if cc[a] + 1u < X[X_DIMS + a] {
            hi = dem_coord(centre + h + F[F_PAD], a);
        }
        from_c[a] = lo;
        span[a] = hi - lo + 1u;
    }
    let reach = span.x * span.y * span.z;
    var s = array<f64, 6>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for (var e = l; e < reach; e += WG) {
        let dc = from_c + vec3<u32>(e % span.x, (e / span.x) % span.y, e / (span.x * span.y));
        let q = dc.x + X[X_DEM_NC] * (dc.y + X[X_DEM_NC + 1u] * dc.z);
        for (var j = cell_start[q]; j < cell_start[q + 1u]; j++) {
            let k = sorted[j];
            if member_of[k] != NO_CLUMP {
                continue;
            }
            let p = pos[k].xyz;
            if !inside_grid(p) {
                continue;
            }
            let ax = axes(p);
            let r = pos[k].w;
            let vp = 4.0 / 3.0 * PI * r * r * r;
            let d = 2.0 * r;
            let v = vel[k].xyz;
            for (var m = 0u; m < 8u; m++) {
                let cn = corner(ax, m);
                let wt = cn.w;
                if cn.cell != c || wt == 0.0 {
                    continue;
                }
                s[0] += wt * vp;
                s[1] += wt * vp * v.x;
                s[2] += wt * vp * v.y;
                s[3] += wt * vp * v.z;
                s[4] += wt * d * d * d;
                s[5] += wt * d * d;
            }
        }
    }
    part[l] = s;
    workgroupBarrier();
    for (var half = WG / 2u; half > 0u; half >>= 1u) {
        if l < half {
            for (var e = 0u; e < 6u; e++) {
                part[l][e] += part[l + half][e];
            }
        }
        workgroupBarrier();
    }
    if l == 0u && c < X[X_NC] {
        for (var e = 0u; e < 6u; e++) {
            sums[c * SUM_WORDS + e] = part[0][e];
        }
    }
}

// The level of the last top-face patch over (x, y), or a negative count where none covers it.
fn free_level(p: vec3<f64>) -> vec2<f64> {
    let np = X[X_NPATCH];
    for (var e = 0u; e < np; e++) {
        let b = X[X_PATCHES] + PATCH_WORDS * (np - 1u - e);
        if p.x >= F[b] && p.x <= F[b + 1u] && p.y >= F[b + 2u] && p.y <= F[b + 3u] {
            return vec2<f64>(1.0, F[b + 4u]);
        }
    }
    return vec2<f64>(0.0, 0.0);
}

// The fluid's force on each grain (the CPU's `apply_forces`), plus inertia scaling's weight
// correction, written as the grain's external force.
@compute @workgroup_size(WG)
fn fluid_forces(@builtin(global_invocation_id) gid: vec3<u32>) {
    let k = gid.x;
    if k >= X[X_N] {
        return;
    }
    let rb = X[X_ROWS] + 3u * k;
    let corr = vec3<f64>(F[rb], F[rb + 1u], F[rb + 2u]);
    if member_of[k] != NO_CLUMP {
        ext[k] = vec4<f64>(corr, 0.0);
        return;
    }
    let p = pos[k].xyz;
    let r = pos[k].w;
    let vp = 4.0 / 3.0 * PI * r * r * r;
    let scale = F[F_SCALE];
    if !inside_grid(p) {
        // the free water over the grid is still: under its level buoyancy alone
        let lv = free_level(p);
        var f = vec3<f64>(0.0);
        if lv.x > 0.0 && p.z < lv.y {
            f.z = scale * vp * F[F_RHO] * F[F_GRAV];
        }
        ext[k] = vec4<f64>(f + corr, 0.0);
        return;
    }
    let ax = axes(p);
    // the trilinear weights renormalised over the active cells
    var cells: array<u32, 8>;
    var wts: array<f64, 8>;
    var sum: f64 = 0.0;
    for (var m = 0u; m < 8u; m++) {
        let cn = corner(ax, m);
        cells[m] = cn.cell;
        wts[m] = cn.w;
        if F[X[X_CELLS] + CELL_WORDS * cn.cell + 7u] > 0.0 {
            sum += cn.w;
        }
    }
    let v = vel[k].xyz;
    var f = vec3<f64>(0.0);
    for (var m = 0u; m < 8u; m++) {
        let b = X[X_CELLS] + CELL_WORDS * cells[m];
        var wt: f64 = 0.0;
        if F[b + 7u] > 0.0 && sum > 0.0 {
            wt = wts[m] / sum;
        }
        if wt == 0.0 {
            continue;
        }
        let beta = F[b];
        let u = vec3<f64>(F[b + 1u], F[b + 2u], F[b + 3u]);
        let grad = vec3<f64>(F[b + 4u], F[b + 5u], F[b + 6u]);
        f += wt * (beta * (u - v) - grad);
    }
    f.z += F[F_RHO] * F[F_GRAV];
    ext[k] = vec4<f64>(scale * vp * f + corr, 0.0);
}
