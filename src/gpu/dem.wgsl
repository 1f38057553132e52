// The DEM step on the device: the same contact laws, integrator and neighbour criterion as the
// CPU engine (src/physics/dem), in f64 throughout.
//
// One step is: `kick_drift` (first half kick and drift, flags a rebuild when a grain has moved
// half the skin), `decide` (turns the flag into the indirect dispatch sizes of the rebuild),
// the rebuild (`bin`, `scan`, `scatter`, `sort_cells`, `build_list`; zero workgroups when no
// rebuild is due), `forces` (a rebuilt list moved in, contact, wall and box-body forces
// gathered per grain in list order, the external force and local damping) and `kick` (the second half
// kick). With clumps, `clump_first` (each body's half kick and drift) comes first, and
// `kick_drift` places the members from their body's pose; `clump_second` (one workgroup a
// body: the members' loads reduced to it in a fixed tree, its second half kick, the members'
// velocities) comes last.
//
// Each pass only writes what no other invocation of it reads. Every sum runs in an order fixed
// by the list or the member order, and the list's order is fixed by the cells and the grain
// indices (a grain's cell is sorted by index after the scatter), so a run is bitwise the same
// from run to run on one device and driver. The only atomics are integer counts.

enable wgpu_f64;

// ---- parameters ------------------------------------------------------------------------------

// P (f64): the header, then the contact table, then the walls, then the box bodies.
const P_DT: u32 = 0u;
const P_HALF: u32 = 1u;
const P_G: u32 = 2u;          // 2, 3, 4
const P_ALPHA: u32 = 5u;
const P_SKIN: u32 = 6u;
const P_REBUILD2: u32 = 7u;   // (skin / 2)^2
const P_LO: u32 = 8u;         // 8, 9, 10
const P_LEN: u32 = 11u;       // 11, 12, 13
const P_CELL: u32 = 14u;      // 14, 15, 16: cell edge per axis
const P_TABLE: u32 = 32u;     // 9 per material pair
const PAIR_WORDS: u32 = 9u;
const WALL_WORDS: u32 = 8u;   // normal (3), offset, velocity (3), material
// the interface (PAIR_WORDS), half edges (3), the axis it spans a period along or -1, its clump
const BOX_WORDS: u32 = 14u;

// Q (u32)
const Q_N: u32 = 0u;
const Q_NMAT: u32 = 1u;
const Q_NWALLS: u32 = 2u;
const Q_K: u32 = 3u;
const Q_NC: u32 = 4u;         // 4, 5, 6
const Q_PERIODIC: u32 = 7u;   // bit a for axis a
const Q_HERTZ: u32 = 8u;
const Q_RATIO: u32 = 9u;
const Q_ROLL: u32 = 10u;
const Q_WALLS: u32 = 11u;     // index of the first wall word in P
const Q_NCELLS: u32 = 12u;
const Q_NCLUMPS: u32 = 13u;
const Q_NBOXES: u32 = 14u;
const Q_BOXES: u32 = 15u;     // index of the first box word in P
const NO_CLUMP: u32 = 0xffffffffu;
const CLUMP_WORDS: u32 = 40u;

// flags
const F_REBUILD: u32 = 0u;
const F_OVERFLOW: u32 = 1u;   // the largest neighbour count seen over the capacity
const F_REBUILDS: u32 = 2u;   // rebuilds done
const F_REBUILT: u32 = 3u;    // whether this step rebuilt (set by `decide`)

@group(0) @binding(0) var<storage, read> P: array<f64>;
@group(0) @binding(1) var<storage, read> Q: array<u32>;
// xyz: centre (m), w: radius (m)
@group(0) @binding(2) var<storage, read_write> pos: array<vec4<f64>>;
// xyz: velocity (m/s), w: 1 / mass
@group(0) @binding(3) var<storage, read_write> vel: array<vec4<f64>>;
// xyz: angular velocity (rad/s), w: 1 / moment of inertia
@group(0) @binding(4) var<storage, read_write> angvel: array<vec4<f64>>;
// xyz: force of the last evaluation (N), as the kick used it
@group(0) @binding(5) var<storage, read_write> force: array<vec4<f64>>;
// xyz: torque of the last evaluation (N m)
@group(0) @binding(6) var<storage, read_write> torque: array<vec4<f64>>;
// xyz: external force (N)
@group(0) @binding(7) var<storage, read> ext: array<vec4<f64>>;
// xyz: position at the last rebuild
@group(0) @binding(8) var<storage, read_write> built: array<vec4<f64>>;
@group(0) @binding(9) var<storage, read> material: array<u32>;
@group(0) @binding(10) var<storage, read_write> cell_count: array<atomic<u32>>;
@group(0) @binding(11) var<storage, read_write> cell_start: array<u32>;
@group(0) @binding(12) var<storage, read_write> sorted: array<u32>;
@group(0) @binding(13) var<storage, read_write> cell_of: array<u32>;
// the list: K slots per grain, its count, the tangential history per slot (xyz, m; three
// words a slot, packed: `hist_at` and `set_hist`)
@group(0) @binding(14) var<storage, read_write> nbr: array<u32>;
@group(0) @binding(15) var<storage, read_write> nbr_count: array<u32>;
@group(0) @binding(16) var<storage, read_write> hist: array<f64>;
@group(0) @binding(17) var<storage, read_write> nbr_new: array<u32>;
@group(0) @binding(18) var<storage, read_write> count_new: array<u32>;
@group(0) @binding(19) var<storage, read_write> hist_new: array<f64>;
// per grain and wall: tangential history (xyz)
@group(0) @binding(20) var<storage, read_write> hist_wall: array<vec4<f64>>;
@group(0) @binding(21) var<storage, read_write> flags: array<atomic<u32>>;
// per grain: touching pair entries (x) and touching walls (y) at the last evaluation
@group(0) @binding(22) var<storage, read_write> touching: array<vec2<u32>>;
// the clumps (rigid bodies of member spheres), CLUMP_WORDS a clump: centre (0-2), velocity
// (3-5), orientation body to world as a quaternion x, y, z, w (6-9), angular momentum in the
// body frame (10-12), principal moments (13-15), mass (16), external force (17-19) and torque
// (20-22), total force (23-25) and torque (26-28) of the last evaluation, the world axis of a
// planar clump or -1 (29); a box body's index among the boxes or -1 (30), and its grain
// contacts' force (31-33), torque about its centre (34-36) and count (37) at the last evaluation
@group(0) @binding(23) var<storage, read_write> clump: array<f64>;
// per grain: its clump, or NO_CLUMP
@group(0) @binding(24) var<storage, read> member_of: array<u32>;
// per grain: a member's centre in its body frame (xyz)
@group(0) @binding(25) var<storage, read> member_off: array<vec4<f64>>;
// the members of each clump in order (CSR: clump_start[c] .. clump_start[c + 1])
@group(0) @binding(26) var<storage, read> clump_members: array<u32>;
@group(0) @binding(27) var<storage, read> clump_start: array<u32>;
// per grain and box body, three words: the contact's tangential history (xyz), its force on
// the body (xyz; w: 1 where it touches) and its torque about the body's centre (xyz)
@group(0) @binding(28) var<storage, read_write> box_contact: array<vec4<f64>>;
// indirect sizes: grains (3), cells (3), one workgroup (3); a group of its own, bound only
// with `decide`, since a dispatch may not read as storage the buffer it takes its size from
@group(1) @binding(0) var<storage, read_write> indirect: array<u32>;

const WG: u32 = 64u;

fn n_grains() -> u32 { return Q[Q_N]; }

fn gravity() -> vec3<f64> { return vec3<f64>(P[P_G], P[P_G + 1u], P[P_G + 2u]); }

// The vector from a to b, by the minimum image along periodic axes.
fn separation(a: vec3<f64>, b: vec3<f64>) -> vec3<f64> {
    var d = b - a;
    let per = Q[Q_PERIODIC];
    for (var k = 0u; k < 3u; k++) {
        if ((per & (1u << k)) != 0u) {
            let l = P[P_LEN + k];
            d[k] = d[k] - l * round(d[k] / l);
        }
    }
    return d;
}

// ---- the contact law (src/physics/dem/contact.rs, contact_force) ----------------------------

struct Pair {
    kn: f64, kt: f64, cn_abs: f64, ct_abs: f64, cn_ratio: f64, ct_ratio: f64,
    mu: f64, mu_roll: f64, inv_kt: f64,
}

fn pair_params(mi: u32, mj: u32) -> Pair {
    let b = P_TABLE + PAIR_WORDS * (mi * Q[Q_NMAT] + mj);
    return Pair(P[b], P[b + 1u], P[b + 2u], P[b + 3u], P[b + 4u], P[b + 5u], P[b + 6u],
        P[b + 7u], P[b + 8u]);
}

struct Out {
    force: vec3<f64>,
    n_cross_ft: vec3<f64>,
    roll: vec3<f64>,
    hist: vec3<f64>,
}

fn contact(p: Pair, n: vec3<f64>, delta: f64, v_rel: vec3<f64>, r_eff: f64, m_eff: f64,
    w_rel: vec3<f64>, h0: vec3<f64>) -> Out {
    let dt = P[P_DT];
    let hertz = Q[Q_HERTZ] != 0u;
    let vn = dot(v_rel, n);
    let vt = v_rel - n * vn;
    var kn = p.kn;
    var kt = p.kt;
    var f_el = p.kn * delta;
    if (hertz) {
        let a = sqrt(r_eff * delta);
        kn = p.kn * a;
        kt = p.kt * a;
        f_el = (2.0lf / 3.0lf) * kn * delta;
    }
    var cn = p.cn_abs;
    var ct = p.ct_abs;
    if (Q[Q_RATIO] != 0u) {
        cn = p.cn_abs + p.cn_ratio * sqrt(m_eff * kn);
        ct = p.ct_abs + p.ct_ratio * sqrt(m_eff * kt);
    }
    let fn_mag = max(f_el - cn * vn, 0.0lf);
    // the spring in the current tangent plane, stretched by the slip
    var h = h0 - n * dot(h0, n);
    h = h + vt * dt;
    let ft_trial = h * kt + vt * ct;
    let ft2 = dot(ft_trial, ft_trial);
    let limit = p.mu * fn_mag;
    var ft = ft_trial;
    if (ft2 > limit * limit) {
        ft = ft_trial * (limit / max(sqrt(ft2), 1e-300lf));
        var inv_kt = p.inv_kt;
        if (hertz) {
            inv_kt = select(0.0lf, 1.0lf / max(kt, 1e-300lf), kt > 0.0lf);
        }
        h = (ft - vt * ct) * inv_kt;
    }
    var roll = vec3<f64>(0.0lf);
    if (Q[Q_ROLL] != 0u) {
        let wt = w_rel - n * dot(w_rel, n);
        let w2 = dot(wt, wt);
        if (w2 > 0.0lf) {
            roll = wt * (-(p.mu_roll * r_eff * fn_mag) / max(sqrt(w2), 1e-300lf));
        }
    }
    return Out(ft - n * fn_mag, cross(n, ft), roll, h);
}

// ---- box bodies (src/physics/clump/cuboid.rs) --------------------------------------------------

struct BoxHit {
    point: vec3<f64>,
    normal: vec3<f64>,
    overlap: f64,
    touching: bool,
}

// The contact of a sphere of radius r centred at p with the box of half edges `half` at the
// origin (the box frame): the closest point of the box gives the normal; a centre inside is
// pushed out through its nearest face, never through those of axis `through` (-1: none).
fn sphere_box(p: vec3<f64>, half: vec3<f64>, r: f64, through: f64) -> BoxHit {
    var q = p;
    for (var k = 0u; k < 3u; k++) {
        q[k] = clamp(p[k], -half[k], half[k]);
    }
    let d = q - p;
    let dist2 = dot(d, d);
    if (dist2 > 0.0lf) {
        if (dist2 >= r * r) {
            return BoxHit(q, vec3<f64>(0.0lf), 0.0lf, false);
        }
        let dist = sqrt(dist2);
        return BoxHit(q, d / dist, r - dist, true);
    }
    var axis = 0u;
    var depth = 1e300lf;
    var found = false;
    for (var k = 0u; k < 3u; k++) {
        if (f64(k) == through) { continue; }
        let dk = half[k] - abs(p[k]);
        if (!found || dk < depth) {
            depth = dk;
            axis = k;
            found = true;
        }
    }
    var side = -1.0lf;
    if (p[axis] >= 0.0lf) { side = 1.0lf; }
    var point = p;
    point[axis] = side * half[axis];
    var normal = vec3<f64>(0.0lf);
    normal[axis] = -side;
    return BoxHit(point, normal, r + depth, true);
}

fn box_pair(b: u32) -> Pair {
    return Pair(P[b], P[b + 1u], P[b + 2u], P[b + 3u], P[b + 4u], P[b + 5u], P[b + 6u],
        P[b + 7u], P[b + 8u]);
}

// PFC's local damping: each component reduced by alpha |F_k| against the velocity component.
fn local_damping(f: vec3<f64>, v: vec3<f64>, alpha: f64) -> vec3<f64> {
    var out = f;
    for (var k = 0u; k < 3u; k++) {
        var s = 0.0lf;
        if (v[k] > 0.0lf) { s = 1.0lf; } else if (v[k] < 0.0lf) { s = -1.0lf; }
        out[k] = f[k] - alpha * abs(f[k]) * s;
    }
    return out;
}

// ---- the step ---------------------------------------------------------------------------------

@compute @workgroup_size(WG)
fn kick_drift(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= n_grains()) { return; }
    let m = member_of[i];
    if (m != NO_CLUMP) {
        // a member is placed from its body's pose (`clump_first` moved the body)
        let q = orientation(m);
        let r = rotate(q, member_off[i].xyz);
        let w = angular_velocity(m);
        let x = cq(m, 0u) + r;
        pos[i] = vec4<f64>(x, pos[i].w);
        vel[i] = vec4<f64>(cq(m, 3u) + cross(w, r), vel[i].w);
        angvel[i] = vec4<f64>(w, angvel[i].w);
        let d = x - built[i].xyz;
        if (!(dot(d, d) <= P[P_REBUILD2])) {
            atomicStore(&flags[F_REBUILD], 1u);
        }
        return;
    }
    let v4 = vel[i];
    if (v4.w == 0.0lf) { return; }
    let h = P[P_HALF];
    let g = gravity();
    let v = (v4.xyz + g * h) + force[i].xyz * (h * v4.w);
    let w4 = angvel[i];
    let w = w4.xyz + torque[i].xyz * (h * w4.w);
    vel[i] = vec4<f64>(v, v4.w);
    angvel[i] = vec4<f64>(w, w4.w);
    let p4 = pos[i];
    let x = p4.xyz + v * P[P_DT];
    pos[i] = vec4<f64>(x, p4.w);
    let d = x - built[i].xyz;
    // `!(a <= b)` is also true for NaN: a non-finite grain rebuilds, and the host sees it
    if (!(dot(d, d) <= P[P_REBUILD2])) {
        atomicStore(&flags[F_REBUILD], 1u);
    }
}

@compute @workgroup_size(1)
fn decide() {
    let r = atomicLoad(&flags[F_REBUILD]) != 0u;
    let grains = (n_grains() + WG - 1u) / WG;
    let cells = (Q[Q_NCELLS] + WG - 1u) / WG;
    indirect[0] = select(0u, grains, r);
    indirect[1] = 1u;
    indirect[2] = 1u;
    indirect[3] = select(0u, cells, r);
    indirect[4] = 1u;
    indirect[5] = 1u;
    indirect[6] = select(0u, 1u, r);
    indirect[7] = 1u;
    indirect[8] = 1u;
    atomicStore(&flags[F_REBUILD], 0u);
    atomicStore(&flags[F_REBUILT], select(0u, 1u, r));
    if (r) {
        atomicAdd(&flags[F_REBUILDS], 1u);
    }
}

fn cell_coord(x: f64, k: u32) -> u32 {
    let c = i32(floor((x - P[P_LO + k]) / P[P_CELL + k]));
    return u32(clamp(c, 0, i32(Q[Q_NC + k]) - 1));
}

@compute @workgroup_size(WG)
fn bin(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= n_grains()) { return; }
    var p4 = pos[i];
    let per = Q[Q_PERIODIC];
    for (var k = 0u; k < 3u; k++) {
        if ((per & (1u << k)) != 0u) {
            let l = P[P_LEN + k];
            p4[k] = p4[k] - l * floor((p4[k] - P[P_LO + k]) / l);
        }
    }
    // a free grain is wrapped into the box; a member keeps the place its body gives it
    if (member_of[i] == NO_CLUMP) {
        pos[i] = p4;
    }
    let c = cell_coord(p4.x, 0u) + Q[Q_NC] * (cell_coord(p4.y, 1u) + Q[Q_NC + 1u] * cell_coord(p4.z, 2u));
    cell_of[i] = c;
    atomicAdd(&cell_count[c], 1u);
}

var<workgroup> chunk_sum: array<u32, 256>;

// Exclusive prefix sum of the cells' counts into cell_start (one workgroup), then the counts
// back to zero for the scatter.
@compute @workgroup_size(256)
fn scan(@builtin(local_invocation_id) lid: vec3<u32>) {
    let t = lid.x;
    let nc = Q[Q_NCELLS];
    let per = (nc + 255u) / 256u;
    let a = min(t * per, nc);
    let b = min(a + per, nc);
    var s = 0u;
    for (var c = a; c < b; c++) {
        s += atomicLoad(&cell_count[c]);
    }
    chunk_sum[t] = s;
    workgroupBarrier();
    if (t == 0u) {
        var run = 0u;
        for (var k = 0u; k < 256u; k++) {
            let v = chunk_sum[k];
            chunk_sum[k] = run;
            run += v;
        }
    }
    workgroupBarrier();
    var run = chunk_sum[t];
    for (var c = a; c < b; c++) {
        cell_start[c] = run;
        run += atomicLoad(&cell_count[c]);
        atomicStore(&cell_count[c], 0u);
    }
    if (t == 255u) {
        cell_start[nc] = n_grains();
    }
}

@compute @workgroup_size(WG)
fn scatter(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= n_grains()) { return; }
    let c = cell_of[i];
    let slot = atomicAdd(&cell_count[c], 1u);
    sorted[cell_start[c] + slot] = i;
}

// The scatter's order within a cell depends on the scheduling: sort each cell by grain index.
// The cell's count goes back to zero for the next rebuild's `bin`.
@compute @workgroup_size(WG)
fn sort_cells(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    if (c >= Q[Q_NCELLS]) { return; }
    atomicStore(&cell_count[c], 0u);
    let a = cell_start[c];
    let b = cell_start[c + 1u];
    for (var k = a + 1u; k < b; k++) {
        let v = sorted[k];
        var m = k;
        while (m > a && sorted[m - 1u] > v) {
            sorted[m] = sorted[m - 1u];
            m -= 1u;
        }
        sorted[m] = v;
    }
}

// The range of cell coordinates to visit along axis k around cell c: the neighbours, wrapped
// where the axis is periodic (every cell once where it has fewer than three).
fn visit_range(c: u32, k: u32) -> vec2<i32> {
    let nc = i32(Q[Q_NC + k]);
    let periodic = (Q[Q_PERIODIC] & (1u << k)) != 0u;
    if (periodic) {
        if (nc < 3) { return vec2<i32>(0, nc - 1); }
        return vec2<i32>(i32(c) - 1, i32(c) + 1);
    }
    return vec2<i32>(max(i32(c) - 1, 0), min(i32(c) + 1, nc - 1));
}

fn wrap(c: i32, k: u32) -> u32 {
    let nc = i32(Q[Q_NC + k]);
    return u32(((c % nc) + nc) % nc);
}

// A list slot's tangential history.
fn hist_at(slot: u32) -> vec3<f64> {
    let s = 3u * slot;
    return vec3<f64>(hist[s], hist[s + 1u], hist[s + 2u]);
}

fn set_hist(slot: u32, h: vec3<f64>) {
    let s = 3u * slot;
    hist[s] = h.x;
    hist[s + 1u] = h.y;
    hist[s + 2u] = h.z;
}

@compute @workgroup_size(WG)
fn build_list(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= n_grains()) { return; }
    let K = Q[Q_K];
    let p4 = pos[i];
    let skin = P[P_SKIN];
    let c = cell_of[i];
    let cx = c % Q[Q_NC];
    let cy = (c / Q[Q_NC]) % Q[Q_NC + 1u];
    let cz = c / (Q[Q_NC] * Q[Q_NC + 1u]);
    let rx = visit_range(cx, 0u);
    let ry = visit_range(cy, 1u);
    let rz = visit_range(cz, 2u);
    let frozen = vel[i].w == 0.0lf;
    let body = member_of[i];
    var count = 0u;
    for (var z = rz.x; z <= rz.y; z++) {
        for (var y = ry.x; y <= ry.y; y++) {
            for (var x = rx.x; x <= rx.y; x++) {
                let cell = wrap(x, 0u) + Q[Q_NC] * (wrap(y, 1u) + Q[Q_NC + 1u] * wrap(z, 2u));
                for (var s = cell_start[cell]; s < cell_start[cell + 1u]; s++) {
                    let j = sorted[s];
                    // two frozen grains, or two members of one body, never need their contact
                    if (j == i || (frozen && vel[j].w == 0.0lf)) { continue; }
                    if (body != NO_CLUMP && body == member_of[j]) { continue; }
                    let q4 = pos[j];
                    let d = separation(p4.xyz, q4.xyz);
                    let cut = p4.w + q4.w + skin;
                    if (dot(d, d) < cut * cut) {
                        if (count < K) {
                            nbr_new[i * K + count] = j;
                        }
                        count += 1u;
                    }
                }
            }
        }
    }
    if (count > K) {
        atomicMax(&flags[F_OVERFLOW], count);
        count = K;
    }
    // carry each contact's history over from the old list, by partner
    let old = nbr_count[i];
    for (var e = 0u; e < count; e++) {
        let j = nbr_new[i * K + e];
        var h = vec3<f64>(0.0lf);
        for (var o = 0u; o < old; o++) {
            if (nbr[i * K + o] == j) {
                h = hist_at(i * K + o);
                break;
            }
        }
        let s = 3u * (i * K + e);
        hist_new[s] = h.x;
        hist_new[s + 1u] = h.y;
        hist_new[s + 2u] = h.z;
    }
    count_new[i] = count;
    built[i] = p4;
}

@compute @workgroup_size(WG)
fn forces(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= n_grains()) { return; }
    let K = Q[Q_K];
    let p4 = pos[i];
    let v4 = vel[i];
    let w4 = angvel[i];
    let ri = p4.w;
    let mi = material[i];
    // a rebuild in this step left the new list beside the old one (`build_list` reads the
    // old one for the history of every grain's partners): this grain's row moves over first
    if (atomicLoad(&flags[F_REBUILT]) != 0u) {
        let c = count_new[i];
        for (var e = 0u; e < c; e++) {
            nbr[i * K + e] = nbr_new[i * K + e];
            let s = 3u * (i * K + e);
            hist[s] = hist_new[s];
            hist[s + 1u] = hist_new[s + 1u];
            hist[s + 2u] = hist_new[s + 2u];
        }
        nbr_count[i] = c;
    }
    var f = vec3<f64>(0.0lf);
    var t = vec3<f64>(0.0lf);
    var pairs = 0u;
    let count = nbr_count[i];
    for (var e = 0u; e < count; e++) {
        let slot = i * K + e;
        let j = nbr[slot];
        let q4 = pos[j];
        let d = separation(p4.xyz, q4.xyz);
        let dist = sqrt(dot(d, d));
        let rj = q4.w;
        let delta = ri + rj - dist;
        if (delta <= 0.0lf) {
            set_hist(slot, vec3<f64>(0.0lf));
            continue;
        }
        pairs += 1u;
        let n = d * (1.0lf / dist);
        let vj = vel[j];
        let wj = angvel[j];
        let wsum = w4.xyz * ri + wj.xyz * rj;
        let v_rel = (vj.xyz - v4.xyz) - cross(wsum, n);
        let r_eff = ri * rj / (ri + rj);
        let m_eff = 1.0lf / (v4.w + vj.w);
        let out = contact(pair_params(mi, material[j]), n, delta, v_rel, r_eff, m_eff,
            w4.xyz - wj.xyz, hist_at(slot));
        set_hist(slot, out.hist);
        f += out.force;
        t += out.n_cross_ft * ri + out.roll;
    }
    var walls = 0u;
    let nw = Q[Q_NWALLS];
    for (var w = 0u; w < nw; w++) {
        let b = Q[Q_WALLS] + WALL_WORDS * w;
        let wn = vec3<f64>(P[b], P[b + 1u], P[b + 2u]);
        let delta = ri - (dot(wn, p4.xyz) - P[b + 3u]);
        let slot = i * nw + w;
        if (delta <= 0.0lf || v4.w == 0.0lf) {
            hist_wall[slot] = vec4<f64>(0.0lf);
            continue;
        }
        walls += 1u;
        let n = -wn;
        let wv = vec3<f64>(P[b + 4u], P[b + 5u], P[b + 6u]);
        let v_rel = (wv - v4.xyz) - cross(w4.xyz * ri, n);
        let out = contact(pair_params(mi, u32(P[b + 7u])), n, delta, v_rel, ri, 1.0lf / v4.w,
            w4.xyz, hist_wall[slot].xyz);
        hist_wall[slot] = vec4<f64>(out.hist, 0.0lf);
        f += out.force;
        t += out.roll + out.n_cross_ft * ri;
    }
    // the box bodies, every grain against every box (there are few): the body is the partner
    // of infinite radius, with its own interface; frozen grains too, members never
    let nb = Q[Q_NBOXES];
    for (var bx = 0u; bx < nb; bx++) {
        let slot = 3u * (i * nb + bx);
        let bb = Q[Q_BOXES] + BOX_WORDS * bx;
        let c = u32(P[bb + 13u]);
        let q = orientation(c);
        let half = vec3<f64>(P[bb + 9u], P[bb + 10u], P[bb + 11u]);
        var hit = BoxHit(vec3<f64>(0.0lf), vec3<f64>(0.0lf), 0.0lf, false);
        if (member_of[i] == NO_CLUMP) {
            hit = sphere_box(rotate_back(q, separation(cq(c, 0u), p4.xyz)), half, ri, P[bb + 12u]);
        }
        if (!hit.touching) {
            box_contact[slot] = vec4<f64>(0.0lf);
            box_contact[slot + 1u] = vec4<f64>(0.0lf);
            box_contact[slot + 2u] = vec4<f64>(0.0lf);
            continue;
        }
        let n = rotate(q, hit.normal);
        let arm = rotate(q, hit.point);
        let wb = angular_velocity(c);
        let v_rel = ((cq(c, 3u) + cross(wb, arm)) - v4.xyz) - cross(w4.xyz * ri, n);
        let inv = v4.w + 1.0lf / clump[c * CLUMP_WORDS + 16u];
        let out = contact(box_pair(bb), n, hit.overlap, v_rel, ri, 1.0lf / inv, w4.xyz - wb,
            box_contact[slot].xyz);
        box_contact[slot] = vec4<f64>(out.hist, 0.0lf);
        f += out.force;
        t += out.roll + out.n_cross_ft * ri;
        let fb = -out.force;
        box_contact[slot + 1u] = vec4<f64>(fb, 1.0lf);
        box_contact[slot + 2u] = vec4<f64>(cross(arm, fb) - out.roll, 0.0lf);
    }
    touching[i] = vec2<u32>(pairs, walls);
    if (v4.w == 0.0lf || member_of[i] != NO_CLUMP) {
        force[i] = vec4<f64>(f, 0.0lf);
        torque[i] = vec4<f64>(t, 0.0lf);
        return;
    }
    f += ext[i].xyz;
    let g = gravity();
    let alpha = P[P_ALPHA];
    if (alpha > 0.0lf) {
        let m = 1.0lf / v4.w;
        f = local_damping(f + g * m, v4.xyz, alpha) - g * m;
        t = local_damping(t, w4.xyz, alpha);
    }
    force[i] = vec4<f64>(f, 0.0lf);
    torque[i] = vec4<f64>(t, 0.0lf);
}

// The second half kick, a pass of its own: `forces` reads every partner's velocity.
@compute @workgroup_size(WG)
fn kick(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= n_grains()) { return; }
    let v4 = vel[i];
    if (v4.w == 0.0lf || member_of[i] != NO_CLUMP) { return; }
    let h = P[P_HALF];
    let w4 = angvel[i];
    vel[i] = vec4<f64>((v4.xyz + gravity() * h) + force[i].xyz * (h * v4.w), v4.w);
    angvel[i] = vec4<f64>(w4.xyz + torque[i].xyz * (h * w4.w), w4.w);
}

// ---- clumps (src/physics/clump/mod.rs) --------------------------------------------------------

// sin and cos of x (f64: SPIR-V's extended instructions have neither for doubles): the
// quadrant by x / (pi/2) rounded, then Taylor series to x^17 on |y| <= pi/4
fn sincos(x: f64) -> vec2<f64> {
    let half_pi_hi = 1.5707963267948966lf;
    let half_pi_lo = 6.123233995736766e-17lf;
    let q = round(x / half_pi_hi);
    let y = (x - q * half_pi_hi) - q * half_pi_lo;
    let y2 = y * y;
    var s = 1.0lf;
    var c = 1.0lf;
    // Horner from the highest terms: sin y = y (1 - y²/3! (1 - y²/(4·5) (1 - ...)))
    for (var k = 8; k >= 1; k--) {
        let a = f64(2 * k);
        s = 1.0lf - y2 / (a * (a + 1.0lf)) * s;
        c = 1.0lf - y2 / ((a - 1.0lf) * a) * c;
    }
    s = y * s;
    let n = i32(q) & 3;
    if (n == 0) { return vec2<f64>(s, c); }
    if (n == 1) { return vec2<f64>(c, -s); }
    if (n == 2) { return vec2<f64>(-s, -c); }
    return vec2<f64>(-c, s);
}

fn cq(c: u32, k: u32) -> vec3<f64> {
    let b = c * CLUMP_WORDS + k;
    return vec3<f64>(clump[b], clump[b + 1u], clump[b + 2u]);
}

fn set_cq(c: u32, k: u32, v: vec3<f64>) {
    let b = c * CLUMP_WORDS + k;
    clump[b] = v.x;
    clump[b + 1u] = v.y;
    clump[b + 2u] = v.z;
}

fn orientation(c: u32) -> vec4<f64> {
    let b = c * CLUMP_WORDS + 6u;
    return vec4<f64>(clump[b], clump[b + 1u], clump[b + 2u], clump[b + 3u]);
}

// v turned by the unit quaternion q (x, y, z, w), as nalgebra's `q * v`
fn rotate(q: vec4<f64>, v: vec3<f64>) -> vec3<f64> {
    let t = cross(q.xyz, v) * 2.0lf;
    return t * q.w + cross(q.xyz, t) + v;
}

fn rotate_back(q: vec4<f64>, v: vec3<f64>) -> vec3<f64> {
    return rotate(vec4<f64>(-q.xyz, q.w), v);
}

fn qmul(a: vec4<f64>, b: vec4<f64>) -> vec4<f64> {
    return vec4<f64>(a.w * b.xyz + b.w * a.xyz + cross(a.xyz, b.xyz), a.w * b.w - dot(a.xyz, b.xyz));
}

fn angular_velocity(c: u32) -> vec3<f64> {
    return rotate(orientation(c), cq(c, 10u) / cq(c, 13u));
}

// v += h F / M, L_b += h R^T T; a planar clump keeps its velocity in the plane and its spin
// about the plane's normal
fn clump_kick(c: u32, h: f64) {
    let b = c * CLUMP_WORDS;
    var v = cq(c, 3u) + cq(c, 23u) * (h / clump[b + 16u]);
    set_cq(c, 3u, v);
    set_cq(c, 10u, cq(c, 10u) + rotate_back(orientation(c), cq(c, 26u)) * h);
    let a = clump[b + 29u];
    if (a >= 0.0lf) {
        let k = u32(a);
        v[k] = 0.0lf;
        set_cq(c, 3u, v);
        var w = angular_velocity(c);
        for (var m = 0u; m < 3u; m++) {
            if (m != k) { w[m] = 0.0lf; }
        }
        set_cq(c, 10u, rotate_back(orientation(c), w) * cq(c, 13u));
    }
}

// free rotation about principal axis k for tau: the body turns by tau L_k / I_k about it
fn rotate_about_principal(c: u32, k: u32, tau: f64) {
    let inertia = cq(c, 13u);
    if (inertia[k] <= 0.0lf) { return; }
    let l = cq(c, 10u);
    let phi = tau * l[k] / inertia[k];
    let sc = sincos(0.5lf * phi);
    var axis = vec3<f64>(0.0lf);
    axis[k] = 1.0lf;
    let r = vec4<f64>(axis * sc.x, sc.y);
    set_cq(c, 10u, rotate_back(r, l));
    var q = qmul(orientation(c), r);
    q = q * (0.5lf * (3.0lf - dot(q, q)));
    let b = c * CLUMP_WORDS + 6u;
    clump[b] = q.x;
    clump[b + 1u] = q.y;
    clump[b + 2u] = q.z;
    clump[b + 3u] = q.w;
}

// The first half of a clump's step: half kick with its stored load, then the drift (the
// splitting 1/2, 1/2, 1, 1/2, 1/2 about the principal axes).
@compute @workgroup_size(WG)
fn clump_first(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    if (c >= Q[Q_NCLUMPS]) { return; }
    let h = P[P_HALF];
    let dt = P[P_DT];
    clump_kick(c, h);
    set_cq(c, 0u, cq(c, 0u) + cq(c, 3u) * dt);
    rotate_about_principal(c, 0u, 0.5lf * dt);
    rotate_about_principal(c, 1u, 0.5lf * dt);
    rotate_about_principal(c, 2u, dt);
    rotate_about_principal(c, 1u, 0.5lf * dt);
    rotate_about_principal(c, 0u, 0.5lf * dt);
}

// One workgroup a body: its members' loads (a box body's: its grain contacts') summed by each
// invocation over a fixed stride of the member (grain) order, then in a fixed tree; gravity, the external load and local damping, the second
// half kick, and the members' velocities from the body's.
const RW: u32 = 128u;
var<workgroup> red_f: array<vec3<f64>, RW>;
var<workgroup> red_t: array<vec3<f64>, RW>;
var<workgroup> red_c: array<f64, RW>;

@compute @workgroup_size(RW)
fn clump_second(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let c = wid.x;
    let t = lid.x;
    let b = c * CLUMP_WORDS;
    let centre = cq(c, 0u);
    let end = clump_start[c + 1u];
    var f = vec3<f64>(0.0lf);
    var tq = vec3<f64>(0.0lf);
    for (var s = clump_start[c] + t; s < end; s += RW) {
        let k = clump_members[s];
        let fm = force[k].xyz;
        let r = pos[k].xyz - centre;
        f += fm;
        tq += cross(r, fm) + torque[k].xyz;
    }
    let bx = clump[b + 30u];
    var touch = 0.0lf;
    if (bx >= 0.0lf) {
        let nb = Q[Q_NBOXES];
        for (var i = t; i < n_grains(); i += RW) {
            let s = 3u * (i * nb + u32(bx));
            let fb = box_contact[s + 1u];
            f += fb.xyz;
            touch += fb.w;
            tq += box_contact[s + 2u].xyz;
        }
    }
    red_f[t] = f;
    red_t[t] = tq;
    red_c[t] = touch;
    workgroupBarrier();
    for (var w = RW / 2u; w > 0u; w /= 2u) {
        if (t < w) {
            red_f[t] += red_f[t + w];
            red_t[t] += red_t[t + w];
            red_c[t] += red_c[t + w];
        }
        workgroupBarrier();
    }
    if (t == 0u) {
        if (bx >= 0.0lf) {
            set_cq(c, 31u, red_f[0]);
            set_cq(c, 34u, red_t[0]);
            clump[b + 37u] = red_c[0];
        }
        var ft = red_f[0] + gravity() * clump[b + 16u] + cq(c, 17u);
        var tt = red_t[0] + cq(c, 20u);
        let alpha = P[P_ALPHA];
        if (alpha > 0.0lf) {
            ft = local_damping(ft, cq(c, 3u), alpha);
            tt = local_damping(tt, angular_velocity(c), alpha);
        }
        set_cq(c, 23u, ft);
        set_cq(c, 26u, tt);
        clump_kick(c, P[P_HALF]);
        // the body's new velocities, for every invocation
        red_f[0] = cq(c, 3u);
        red_t[0] = angular_velocity(c);
    }
    workgroupBarrier();
    let v = red_f[0];
    let w = red_t[0];
    for (var s = clump_start[c] + t; s < end; s += RW) {
        let k = clump_members[s];
        let r = pos[k].xyz - centre;
        vel[k] = vec4<f64>(v + cross(w, r), vel[k].w);
        angvel[k] = vec4<f64>(w, angvel[k].w);
    }
}
