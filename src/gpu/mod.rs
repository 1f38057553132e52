//! The DEM step on a GPU, with wgpu's compute shaders (WGSL, `dem.wgsl`).
//!
//! [`GpuWorld`] takes a built [`World`] of free (and frozen) spheres, planar walls and periodic
//! axes, with any of the contact laws (linear or Hertz–Mindlin, every damping form, Coulomb
//! friction with tangential history, rolling resistance), local damping and external forces,
//! and steps it on the device: the state stays there, and [`GpuWorld::run`] records many steps
//! in one submission (the neighbour rebuild is decided on the device, by an indirect dispatch,
//! so the host never waits on a step). It reads back on request ([`GpuWorld::state`]).
//!
//! * **Precision:** f64 everywhere, as on the CPU (the device must have `SHADER_F64`: every
//!   desktop and data-centre GPU's Vulkan driver has it, and so has Mesa's lavapipe).
//! * **Neighbours:** a counting sort of the grains into cells of at least the largest
//!   diameter plus the skin at each rebuild (integer atomics for the counts, then each cell
//!   sorted by grain index), a list of up to `K` partners per grain in cell and index order, its
//!   contacts' tangential history carried over by partner index; a rebuild when any grain has
//!   moved half the skin, as on the CPU.
//! * **Forces:** gathered per grain in list order, each pair evaluated from both sides (no
//!   floating-point atomics), so the sums are in a fixed order.
//! * **Determinism:** bitwise the same from run to run on one device and driver; against the
//!   CPU engine the same physics to rounding (the driver may fuse multiplies and adds, and each
//!   side of a pair is its own evaluation), so chaotic runs agree in their statistics, not their
//!   bits.
//!
//! * **Clumps:** each body's first half kick and drift (the rotation splitting of the CPU
//!   engine, with sin and cos of f64 by series, which SPIR-V lacks for doubles) and, after
//!   the forces, one workgroup a body: its members' loads reduced in a fixed order (a stride
//!   of the member order, then a tree) and the second half kick; members placed from their
//!   body's pose, never paired with each other.
//!
//! * **Box bodies:** every grain tested against every box in `forces` (a world has a few; no
//!   list to keep), the closest point of the box giving the normal as on the CPU, each
//!   contact's spring kept per grain and box; the body's share of each contact reduced with
//!   its clump's loads, in the grains' order.
//! * **Inertia scaling:** the scaled spheres integrate with their integration mass, and
//!   their weight correction rides on their external force, as on the CPU; the energies use
//!   their own masses.
//!
//! Not on the device: the walls' reactions ([`World::wall_reactions`] of a world handed back
//! is that of its last CPU step).

use std::sync::mpsc;
use std::time::{Duration, Instant};

mod exchange;
pub use exchange::Exchange;

use wgpu::util::DeviceExt;

use crate::physics::coupling::CoupledWorld;
use crate::physics::math::V3;
use crate::physics::world::{AdoptedClump, AdoptedMotion, AdoptedState, World};

/// Where a run's DEM steps: the CPU engine, or a GPU for what the device runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The CPU engine (rayon threads), for everything.
    #[default]
    Cpu,
    /// A GPU through wgpu for the grains, clumps and box bodies of every stage (the settling,
    /// a structure's seating, the coupled stages with their fluid on the CPU), inertia
    /// scaling included; the CPU engine for a world the device cannot hold.
    Gpu,
}

impl std::str::FromStr for Backend {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "cpu" => Ok(Backend::Cpu),
            "gpu" => Ok(Backend::Gpu),
            _ => Err(format!("unknown backend {s:?}: expected cpu or gpu")),
        }
    }
}

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Backend::Cpu => "cpu",
            Backend::Gpu => "gpu",
        })
    }
}

/// Why the GPU backend cannot run.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No adapter, or none with what the DEM needs.
    #[error("no usable GPU adapter: {0}")]
    NoAdapter(String),
    /// The device could not be opened or lost.
    #[error("GPU device: {0}")]
    Device(String),
    /// The world uses something the device step does not have.
    #[error("the GPU backend cannot run this world: {0}")]
    Unsupported(String),
    /// More neighbours than the list holds: a denser packing than the capacity allows.
    #[error(
        "a grain has {found} listed neighbours, over the GPU list's capacity of {capacity}: \
         the packing is denser than the capacity's estimate"
    )]
    ListOverflow {
        /// Neighbours found.
        found: u32,
        /// Slots per grain.
        capacity: u32,
    },
    /// A position or velocity became NaN or infinite.
    #[error("non-finite particle state by step {0}: the motion is unstable")]
    NonFinite(u64),
    /// The fluid's half of a coupled step failed.
    #[error("the coupled step: {0}")]
    Coupling(#[from] crate::physics::PhysicsError),
}

/// The wall time of a coupled step on the device ([`GpuWorld::coupled_step`]).
#[derive(Clone, Copy, Debug, Default)]
pub struct CoupledTimes {
    /// Writing the fluid's forces down and reading the motion back.
    pub handover: Duration,
    /// The substeps on the device.
    pub device: Duration,
}

/// The adapter a [`GpuWorld`] runs on, as found.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AdapterInfo {
    /// The adapter's name (e.g. `llvmpipe (LLVM 15.0.6, 256 bits)`).
    pub name: String,
    /// Vulkan, Metal, DX12, GL.
    pub backend: String,
    /// Discrete, integrated, CPU (a software rasteriser such as lavapipe), virtual.
    pub device_type: String,
    /// The driver and its version.
    pub driver: String,
}

/// Every adapter wgpu finds, with whether it has f64 in shaders (what the backend needs).
pub fn adapters() -> Vec<(AdapterInfo, bool)> {
    let inst = instance();
    pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()))
        .into_iter()
        .map(|a| {
            (
                info_of(&a.get_info()),
                a.features().contains(wgpu::Features::SHADER_F64),
            )
        })
        .collect()
}

/// The adapter a [`GpuWorld`] runs on: the first with f64 in shaders, a discrete GPU before
/// an integrated one before a software one.
fn pick_adapter() -> Result<wgpu::Adapter, GpuError> {
    let inst = instance();
    let mut found: Vec<wgpu::Adapter> =
        pollster::block_on(inst.enumerate_adapters(wgpu::Backends::all()));
    if found.is_empty() {
        return Err(GpuError::NoAdapter(
            "wgpu found no adapter (no Vulkan, Metal or DX12 driver; on Debian, \
             mesa-vulkan-drivers gives the software one)"
                .into(),
        ));
    }
    let names: Vec<String> = found.iter().map(|a| a.get_info().name).collect();
    found.retain(|a| a.features().contains(wgpu::Features::SHADER_F64));
    found.sort_by_key(|a| match a.get_info().device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    });
    let Some(adapter) = found.into_iter().next() else {
        return Err(GpuError::NoAdapter(format!(
            "none of the adapters found has f64 in shaders (SHADER_F64): {}",
            names.join(", ")
        )));
    };
    Ok(adapter)
}

/// The adapter a [`GpuWorld`] made now would run on.
pub fn preferred_adapter() -> Result<AdapterInfo, GpuError> {
    pick_adapter().map(|a| info_of(&a.get_info()))
}

fn instance() -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends: wgpu::Backends::all(),
        ..wgpu::InstanceDescriptor::new_without_display_handle()
    })
}

fn info_of(i: &wgpu::AdapterInfo) -> AdapterInfo {
    AdapterInfo {
        name: i.name.clone(),
        backend: format!("{:?}", i.backend),
        device_type: format!("{:?}", i.device_type),
        driver: format!("{} {}", i.driver, i.driver_info).trim().to_string(),
    }
}

/// The grains' state read back from the device, in the world's storage order.
#[derive(Clone, Debug, Default)]
pub struct GpuState {
    /// Centres (m).
    pub pos: Vec<V3>,
    /// Velocities (m/s).
    pub vel: Vec<V3>,
    /// Angular velocities (rad/s).
    pub angvel: Vec<V3>,
    /// Touching particle pairs at the last evaluation.
    pub touching_pairs: usize,
    /// Touching particle–wall contacts at the last evaluation.
    pub wall_contacts: usize,
    /// Neighbour rebuilds done on the device.
    pub rebuilds: u64,
}

/// A clump's state read back from the device.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ClumpState {
    /// Centre of mass (m).
    pub pos: V3,
    /// Rotation from the body frame to the world, as a unit quaternion (x, y, z, w).
    pub orientation: [f64; 4],
    /// Velocity of the centre (m/s).
    pub vel: V3,
    /// Angular momentum about the centre, in the body frame (kg·m²/s).
    pub ang_mom_body: V3,
}

/// The particles' motion and contact counts as read back, in the device's row order.
struct Motion {
    pos: Vec<V3>,
    vel: Vec<V3>,
    angvel: Vec<V3>,
    touching_pairs: usize,
    wall_contacts: usize,
}

/// A clump's state from its words in the clump buffer (dem.wgsl's layout).
fn clump_of(c: &[f64]) -> AdoptedClump {
    AdoptedClump {
        pos: [c[0], c[1], c[2]],
        vel: [c[3], c[4], c[5]],
        orientation: [c[6], c[7], c[8], c[9]],
        ang_mom_body: [c[10], c[11], c[12]],
        force: [c[23], c[24], c[25]],
        torque: [c[26], c[27], c[28]],
        contact_force: [c[31], c[32], c[33]],
        contact_torque: [c[34], c[35], c[36]],
        contacts: c[37] as usize,
    }
}

/// The external force of each row as the device reads it (`n` rows): `forces` by row (empty:
/// none) plus inertia scaling's weight correction, the shortfall times gravity.
fn external_rows(forces: &[V3], shortfall: &[f64], g: V3, n: usize) -> Vec<[f64; 4]> {
    (0..n)
        .map(|k| {
            let f = forces.get(k).copied().unwrap_or([0.0; 3]);
            match shortfall.get(k) {
                Some(&s) if s != 0.0 => {
                    v4([f[0] + s * g[0], f[1] + s * g[1], f[2] + s * g[2]], 0.0)
                }
                _ => v4(f, 0.0),
            }
        })
        .collect()
}

// Indices into the parameter buffers (dem.wgsl's P_* and Q_*).
const P_HEADER: usize = 32;
const PAIR_WORDS: usize = 9;
const WALL_WORDS: usize = 8;
const CLUMP_WORDS: usize = 40;
const BOX_WORDS: usize = 14;
const WG: u32 = 64;
/// Steps recorded in one submission.
const STEPS_PER_SUBMIT: u64 = 256;
/// A neighbour slot's tangential history: three f64 (dem.wgsl's `hist_at`), packed without
/// the fourth word a `vec4<f64>` would take, so that the list of 1.6 million grains fits one
/// storage binding of 2 GiB.
const HIST_WORDS: usize = 3;
const HIST_BYTES: u64 = 8 * HIST_WORDS as u64;

/// The neighbour list's slots a grain: the densest-packing bound `k_dense` (within 16 to
/// 256), or what one storage binding of `max_binding` bytes holds for `n` grains where that
/// is less, but never under `k_need` (the most neighbours a grain has now, or the slots a
/// caller asked for) nor under 16. A list cut below the bound is still checked every rebuild:
/// a grain with more neighbours than it holds stops the stepping with
/// [`GpuError::ListOverflow`], and a run starts the device again with a quarter more slots
/// than that grain needed, where one binding holds them.
fn list_capacity(k_dense: u32, k_need: u32, n: usize, max_binding: u64) -> Result<u32, String> {
    let want = k_dense.clamp(16, 256).max(k_need);
    let fit = max_binding / (HIST_BYTES * n as u64);
    let floor = k_need.max(16);
    if (floor as u64) > fit {
        return Err(format!(
            "the neighbour list's history ({n} grains × {floor} slots, {} MB) exceeds the \
             adapter's largest storage binding ({} MB)",
            (HIST_BYTES * n as u64 * floor as u64) >> 20,
            max_binding >> 20
        ));
    }
    Ok(want.min(fit as u32))
}

const KERNELS: [&str; 11] = [
    "kick_drift",
    "decide",
    "bin",
    "scan",
    "scatter",
    "sort_cells",
    "build_list",
    "forces",
    "kick",
    "clump_first",
    "clump_second",
];

/// A DEM world on the device.
pub struct GpuWorld {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: AdapterInfo,
    pipelines: Vec<wgpu::ComputePipeline>,
    bind_group: wgpu::BindGroup,
    indirect_group: wgpu::BindGroup,
    buffers: Buffers,
    n: usize,
    capacity: u32,
    nwalls: usize,
    nclumps: usize,
    /// Box bodies, and the clump each one is.
    nboxes: usize,
    box_clumps: Vec<usize>,
    /// Inertia scaling's mass shortfall of each row (kg, ≤ 0; empty when nothing is scaled)
    /// and the gravity its weight correction is for.
    shortfall: Vec<f64>,
    gravity: V3,
    dt: f64,
    steps: u64,
    time: f64,
    /// Persistent id of each row (the world's storage order at the upload).
    ids: Vec<u32>,
    /// The world's own masses (kg), for the energies.
    mass: Vec<f64>,
    inertia: Vec<f64>,
    /// The DEM's cells (lower corner, edges, counts per axis) and the skin.
    dem_cells: ([f64; 3], [f64; 3], [u32; 3]),
    skin: f64,
    /// The cells' exchange with a coupled world's fluid, once a step has used it.
    cells: Option<exchange::Cells>,
}

struct Buffers {
    pos: wgpu::Buffer,
    vel: wgpu::Buffer,
    angvel: wgpu::Buffer,
    force: wgpu::Buffer,
    torque: wgpu::Buffer,
    nbr: wgpu::Buffer,
    count: wgpu::Buffer,
    hist: wgpu::Buffer,
    hist_wall: wgpu::Buffer,
    clump: wgpu::Buffer,
    member_of: wgpu::Buffer,
    cell_start: wgpu::Buffer,
    sorted: wgpu::Buffer,
    box_contact: wgpu::Buffer,
    ext: wgpu::Buffer,
    flags: wgpu::Buffer,
    indirect: wgpu::Buffer,
    touching: wgpu::Buffer,
}

fn v4(a: V3, w: f64) -> [f64; 4] {
    [a[0], a[1], a[2], w]
}

impl GpuWorld {
    /// Uploads `world` to the first adapter with f64 shaders (a discrete GPU before an
    /// integrated one before a software one), or fails with the reason.
    pub fn new(world: &World) -> Result<GpuWorld, GpuError> {
        Self::with_capacity(world, 0)
    }

    /// [`GpuWorld::new`] with at least `slots` neighbour slots a grain (a world that overflowed
    /// the estimate, made again from its last state read back).
    pub fn with_capacity(world: &World, slots: u32) -> Result<GpuWorld, GpuError> {
        let adapter = pick_adapter()?;
        let info = info_of(&adapter.get_info());
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("levee dem"),
            required_features: wgpu::Features::SHADER_F64,
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| GpuError::Device(e.to_string()))?;
        Self::upload(world, device, queue, info, &limits, slots)
    }

    fn upload(
        world: &World,
        device: wgpu::Device,
        queue: wgpu::Queue,
        info: AdapterInfo,
        limits: &wgpu::Limits,
        slots: u32,
    ) -> Result<GpuWorld, GpuError> {
        let ps = &world.particles;
        let n = ps.len();
        if n == 0 {
            return Err(GpuError::Unsupported("the world has no particles".into()));
        }
        if n > 65_535 * WG as usize {
            return Err(GpuError::Unsupported(format!(
                "{n} particles: one dispatch reaches {} (65,535 workgroups of {WG})",
                65_535 * WG as usize
            )));
        }
        let params = world.params();
        let dom = params.domain;
        let len = dom.len();
        let skin = world.skin();
        let rmax = world.max_radius();
        let rmin = ps
            .shape
            .iter()
            .map(|s| s.radius)
            .fold(f64::INFINITY, f64::min);
        // Cells of at least the largest cut-off, and no more than eight a grain (a large open
        // box would otherwise be mostly empty cells): grains out of a bounded axis's range
        // fall into its end cells, which the distance test keeps correct.
        let cut = 2.0 * rmax + skin;
        let cap = (8 * n).max(4096) as f64;
        let mut edge = cut;
        let count = |edge: f64| -> f64 {
            (0..3)
                .map(|a| (len[a] / edge).floor().clamp(1.0, 65_536.0))
                .product()
        };
        while count(edge) > cap {
            edge *= 1.25;
        }
        let mut nc = [1u32; 3];
        let mut cell = [0.0; 3];
        for a in 0..3 {
            nc[a] = (len[a] / edge).floor().clamp(1.0, 65_536.0) as u32;
            cell[a] = len[a] / nc[a] as f64;
        }
        let ncells = nc[0] as usize * nc[1] as usize * nc[2] as usize;
        // The list's capacity: as many of the smallest grains as fit, at the densest packing,
        // in the shell a largest grain reaches (r + 2 r_min + skin).
        let shell = (rmax + 2.0 * rmin + skin).powi(3) - rmax.powi(3);
        let k_dense = (0.7405 * shell / rmin.powi(3)).ceil() as u32;
        let pairs = world.listed_pairs_with_history();
        let mut rows: Vec<Vec<(u32, V3)>> = vec![Vec::new(); n];
        for &(i, j, h) in &pairs {
            rows[i].push((j as u32, h));
            rows[j].push((i as u32, [-h[0], -h[1], -h[2]]));
        }
        let k_now = rows.iter().map(Vec::len).max().unwrap_or(0) as u32;
        let capacity = list_capacity(
            k_dense,
            k_now.max(slots),
            n,
            limits.max_storage_buffer_binding_size,
        )
        .map_err(GpuError::Unsupported)?;

        let (table, nmat, law) = world.pair_table();
        let walls = world.walls();
        let mut pf = vec![0.0f64; P_HEADER];
        pf[0] = world.dt();
        pf[1] = 0.5 * world.dt();
        pf[2..5].copy_from_slice(&params.gravity);
        pf[5] = params.local_damping;
        pf[6] = skin;
        pf[7] = 0.25 * skin * skin;
        pf[8..11].copy_from_slice(&dom.lo);
        pf[11..14].copy_from_slice(&len);
        pf[14..17].copy_from_slice(&cell);
        for p in table {
            pf.extend_from_slice(&[
                p.kn, p.kt, p.cn_abs, p.ct_abs, p.cn_ratio, p.ct_ratio, p.mu, p.mu_roll, p.inv_kt,
            ]);
        }
        debug_assert_eq!(pf.len(), P_HEADER + PAIR_WORDS * nmat * nmat);
        let wall_base = pf.len();
        for w in walls {
            pf.extend_from_slice(&[
                w.normal[0],
                w.normal[1],
                w.normal[2],
                w.offset,
                w.velocity[0],
                w.velocity[1],
                w.velocity[2],
                w.material.0 as f64,
            ]);
        }
        debug_assert_eq!(pf.len(), wall_base + WALL_WORDS * walls.len());
        // The box bodies: each one's interface (a contact-table row), half edges, the axis it
        // spans a period along (or -1) and its clump.
        let box_base = pf.len();
        let mut box_of = vec![-1.0f64; world.clumps.len()];
        let mut box_clumps = Vec::new();
        for (c, cl) in world.clumps.iter().enumerate() {
            let Some(cub) = &cl.cuboid else { continue };
            let p = &cub.contact;
            box_of[c] = box_clumps.len() as f64;
            box_clumps.push(c);
            pf.extend_from_slice(&[
                p.kn,
                p.kt,
                p.cn_abs,
                p.ct_abs,
                p.cn_ratio,
                p.ct_ratio,
                p.mu,
                p.mu_roll,
                p.inv_kt,
                cub.half.x,
                cub.half.y,
                cub.half.z,
                cub.through.map_or(-1.0, |a| a as f64),
                c as f64,
            ]);
        }
        let nboxes = box_clumps.len();
        debug_assert_eq!(pf.len(), box_base + BOX_WORDS * nboxes);
        let periodic = (0..3).fold(0u32, |b, a| b | ((dom.periodic[a] as u32) << a));
        let q: Vec<u32> = vec![
            n as u32,
            nmat as u32,
            walls.len() as u32,
            capacity,
            nc[0],
            nc[1],
            nc[2],
            periodic,
            law.0 as u32,
            law.1 as u32,
            law.2 as u32,
            wall_base as u32,
            ncells as u32,
            world.clumps.len() as u32,
            nboxes as u32,
            box_base as u32,
        ];
        // The clumps: their state (dem.wgsl's CLUMP_WORDS a clump), each grain's clump and
        // body-frame offset, each clump's members in order.
        let nclumps = world.clumps.len();
        let mut clump_f = vec![0.0f64; (CLUMP_WORDS * nclumps).max(4)];
        let mut member_of = vec![u32::MAX; n];
        let mut member_off = vec![[0.0f64; 4]; n];
        let mut clump_members = Vec::new();
        let mut clump_start = vec![0u32];
        for (c, cl) in world.clumps.iter().enumerate() {
            let q = cl.orientation.coords;
            let b = c * CLUMP_WORDS;
            let put = |f: &mut Vec<f64>, k: usize, v: &nalgebra::Vector3<f64>| {
                f[b + k..b + k + 3].copy_from_slice(v.as_slice());
            };
            put(&mut clump_f, 0, &cl.pos);
            put(&mut clump_f, 3, &cl.vel);
            clump_f[b + 6..b + 10].copy_from_slice(q.as_slice());
            put(&mut clump_f, 10, &cl.ang_mom_body);
            put(&mut clump_f, 13, &cl.inertia);
            clump_f[b + 16] = cl.mass;
            put(&mut clump_f, 17, &cl.ext_force);
            put(&mut clump_f, 20, &cl.ext_torque);
            put(&mut clump_f, 23, &cl.force);
            put(&mut clump_f, 26, &cl.torque);
            clump_f[b + 29] = cl.planar.map_or(-1.0, |a| a as f64);
            clump_f[b + 30] = box_of[c];
            if let Some((f, t)) = world.body_loads().get(c) {
                put(&mut clump_f, 31, f);
                put(&mut clump_f, 34, t);
            }
            for m in &cl.members {
                let k = ps.index_of[m.id.0 as usize] as usize;
                member_of[k] = c as u32;
                member_off[k] = [m.offset.x, m.offset.y, m.offset.z, 0.0];
                clump_members.push(k as u32);
            }
            clump_start.push(clump_members.len() as u32);
        }
        if clump_members.is_empty() {
            clump_members.push(0);
        }

        let k = capacity as usize;
        let mut nbr = vec![0u32; n * k];
        let mut count = vec![0u32; n];
        let mut hist = vec![0.0f64; HIST_WORDS * n * k];
        for (i, row) in rows.iter().enumerate() {
            count[i] = row.len() as u32;
            for (e, &(j, h)) in row.iter().enumerate() {
                nbr[i * k + e] = j;
                let s = HIST_WORDS * (i * k + e);
                hist[s..s + HIST_WORDS].copy_from_slice(&h);
            }
        }
        let nw = walls.len();
        let mut hist_wall = vec![[0.0f64; 4]; (n * nw).max(1)];
        for (i, w, h) in world.wall_histories() {
            hist_wall[i * nw + w] = v4(h, 0.0);
        }
        // per grain and box body: the contact's tangential history, and its force and torque
        // on the body (w: 1 where it touches) for the body's reduction
        let mut box_contact = vec![[0.0f64; 4]; (3 * n * nboxes).max(1)];
        for (i, c, h) in world.body_histories() {
            let b = box_of[c];
            if b >= 0.0 {
                box_contact[3 * (i * nboxes + b as usize)] = v4(h, 0.0);
            }
        }
        let pos: Vec<[f64; 4]> = ps.shape.iter().map(|s| v4(s.pos, s.radius)).collect();
        let vel: Vec<[f64; 4]> = ps.motion.iter().map(|m| v4(m.vel, m.inv_mass)).collect();
        let angvel: Vec<[f64; 4]> = ps
            .motion
            .iter()
            .map(|m| v4(m.angvel, m.inv_inertia))
            .collect();
        let force: Vec<[f64; 4]> = ps.load.iter().map(|l| v4(l.force, 0.0)).collect();
        let torque: Vec<[f64; 4]> = ps.load.iter().map(|l| v4(l.torque, 0.0)).collect();
        // inertia scaling: a scaled sphere's weight correction rides on its external force,
        // as on the CPU
        let shortfall = world.weight_shortfall_by_row();
        let ext = external_rows(
            &world.external_forces_by_row(),
            &shortfall,
            params.gravity,
            n,
        );
        let material: Vec<u32> = ps.material.iter().map(|m| m.0 as u32).collect();
        // The first step rebuilds: the list above is the CPU's, carried over by partner.
        let built = pos.clone();
        let flags = [1u32, 0, 0, 0];

        let rw = wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_SRC
            | wgpu::BufferUsages::COPY_DST;
        let init = |label: &str, bytes: &[u8], usage: wgpu::BufferUsages| {
            device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytes,
                usage,
            })
        };
        let zeroed = |label: &str, size: usize| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: size.max(16) as u64,
                usage: rw,
                mapped_at_creation: false,
            })
        };
        let b = |x: &[[f64; 4]]| bytemuck::cast_slice::<[f64; 4], u8>(x).to_vec();
        let p = init("P", bytemuck::cast_slice(&pf), rw);
        let qb = init("Q", bytemuck::cast_slice(&q), rw);
        let posb = init("pos", &b(&pos), rw);
        let velb = init("vel", &b(&vel), rw);
        let angb = init("angvel", &b(&angvel), rw);
        let forceb = init("force", &b(&force), rw);
        let torqueb = init("torque", &b(&torque), rw);
        let extb = init("ext", &b(&ext), rw);
        let builtb = init("built", &b(&built), rw);
        let matb = init("material", bytemuck::cast_slice(&material), rw);
        let cell_count = zeroed("cell_count", 4 * (ncells + 1));
        let cell_start = zeroed("cell_start", 4 * (ncells + 1));
        let sorted = zeroed("sorted", 4 * n);
        let cell_of = zeroed("cell_of", 4 * n);
        let nbrb = init("nbr", bytemuck::cast_slice(&nbr), rw);
        let countb = init("nbr_count", bytemuck::cast_slice(&count), rw);
        let histb = init("hist", bytemuck::cast_slice(&hist), rw);
        let nbr_new = zeroed("nbr_new", 4 * n * k);
        let count_new = zeroed("count_new", 4 * n);
        let hist_new = zeroed("hist_new", HIST_BYTES as usize * n * k);
        let hist_wallb = init("hist_wall", &b(&hist_wall), rw);
        let flagsb = init("flags", bytemuck::cast_slice(&flags), rw);
        let indirect = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("indirect"),
            size: 4 * 9,
            usage: rw | wgpu::BufferUsages::INDIRECT,
            mapped_at_creation: false,
        });
        let touching = zeroed("touching", 8 * n);
        let clumpb = init("clump", bytemuck::cast_slice(&clump_f), rw);
        let member_ofb = init("member_of", bytemuck::cast_slice(&member_of), rw);
        let member_offb = init("member_off", &b(&member_off), rw);
        let clump_membersb = init("clump_members", bytemuck::cast_slice(&clump_members), rw);
        let clump_startb = init("clump_start", bytemuck::cast_slice(&clump_start), rw);
        let box_contactb = init("box_contact", &b(&box_contact), rw);
        let all = [
            &p,
            &qb,
            &posb,
            &velb,
            &angb,
            &forceb,
            &torqueb,
            &extb,
            &builtb,
            &matb,
            &cell_count,
            &cell_start,
            &sorted,
            &cell_of,
            &nbrb,
            &countb,
            &histb,
            &nbr_new,
            &count_new,
            &hist_new,
            &hist_wallb,
            &flagsb,
            &touching,
            &clumpb,
            &member_ofb,
            &member_offb,
            &clump_membersb,
            &clump_startb,
            &box_contactb,
        ];
        let read_only = [0usize, 1, 7, 9, 24, 25, 26, 27];
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("dem"),
            entries: &(0..all.len())
                .map(|k| wgpu::BindGroupLayoutEntry {
                    binding: k as u32,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Storage {
                            read_only: read_only.contains(&k),
                        },
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                })
                .collect::<Vec<_>>(),
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("dem"),
            layout: &layout,
            entries: &all
                .iter()
                .enumerate()
                .map(|(k, buf)| wgpu::BindGroupEntry {
                    binding: k as u32,
                    resource: buf.as_entire_binding(),
                })
                .collect::<Vec<_>>(),
        });
        let storage_rw = |binding: u32| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only: false },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let layout1 = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("dem indirect"),
            entries: &[storage_rw(0)],
        });
        let indirect_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("dem indirect"),
            layout: &layout1,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: indirect.as_entire_binding(),
            }],
        });
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("dem.wgsl"),
            source: wgpu::ShaderSource::Wgsl(include_str!("dem.wgsl").into()),
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("dem"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pl_decide = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("dem decide"),
            bind_group_layouts: &[Some(&layout), Some(&layout1)],
            immediate_size: 0,
        });
        let pipelines = KERNELS
            .iter()
            .map(|entry| {
                device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(entry),
                    layout: Some(if *entry == "decide" { &pl_decide } else { &pl }),
                    module: &module,
                    entry_point: Some(entry),
                    compilation_options: Default::default(),
                    cache: None,
                })
            })
            .collect();
        // every sphere's own mass and moment of inertia (not a scaled integration mass's)
        let own = |k: usize| {
            let m = &ps.motion[k];
            shortfall.get(k).map_or(1.0, |s| 1.0 + s * m.inv_mass)
        };
        let mass = (0..n)
            .map(|k| {
                let m = &ps.motion[k];
                if m.inv_mass > 0.0 {
                    own(k) / m.inv_mass
                } else {
                    0.0
                }
            })
            .collect();
        let inertia = (0..n)
            .map(|k| {
                let m = &ps.motion[k];
                if m.inv_inertia > 0.0 {
                    own(k) / m.inv_inertia
                } else {
                    0.0
                }
            })
            .collect();
        Ok(GpuWorld {
            device,
            queue,
            info,
            pipelines,
            bind_group,
            indirect_group,
            buffers: Buffers {
                pos: posb,
                vel: velb,
                angvel: angb,
                force: forceb.clone(),
                torque: torqueb.clone(),
                nbr: nbrb.clone(),
                count: countb.clone(),
                hist: histb.clone(),
                hist_wall: hist_wallb.clone(),
                clump: clumpb.clone(),
                member_of: member_ofb.clone(),
                cell_start: cell_start.clone(),
                sorted: sorted.clone(),
                box_contact: box_contactb.clone(),
                ext: extb.clone(),
                flags: flagsb,
                indirect,
                touching,
            },
            n,
            capacity,
            nwalls: nw,
            nclumps,
            nboxes,
            box_clumps,
            shortfall,
            gravity: params.gravity,
            dt: world.dt(),
            steps: world.steps(),
            time: world.time(),
            ids: ps.id.iter().map(|i| i.0).collect(),
            mass,
            inertia,
            dem_cells: (dom.lo, cell, nc),
            skin,
            cells: None,
        })
    }

    /// The adapter this world runs on.
    pub fn adapter(&self) -> &AdapterInfo {
        &self.info
    }

    /// Neighbour slots per grain.
    pub fn capacity(&self) -> u32 {
        self.capacity
    }

    /// The time step (s).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// Steps taken (those of the world it was made from included).
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Simulated time (s).
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Number of particles.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether there are no particles (never: a world without any is refused).
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Sets clump `c`'s external force (N) for the steps to come, as
    /// [`crate::physics::clump::Clump::ext_force`].
    pub fn set_clump_force(&mut self, c: usize, f: V3) {
        if c < self.nclumps {
            let at = (8 * (c * CLUMP_WORDS + 17)) as u64;
            self.queue
                .write_buffer(&self.buffers.clump, at, bytemuck::cast_slice(&f));
        }
    }

    /// Sets clump `c`'s external force (N) and torque (N·m, world frame) for the steps to
    /// come, as [`crate::physics::clump::Clump::ext_force`] and `ext_torque`.
    pub fn set_clump_load(&mut self, c: usize, f: V3, t: V3) {
        if c < self.nclumps {
            let at = (8 * (c * CLUMP_WORDS + 17)) as u64;
            let load = [f[0], f[1], f[2], t[0], t[1], t[2]];
            self.queue
                .write_buffer(&self.buffers.clump, at, bytemuck::cast_slice(&load));
        }
    }

    /// Sets each particle's external force (N) for the steps to come, by persistent id as
    /// [`World::set_particle_forces`] takes them (empty: none).
    pub fn set_particle_forces(&mut self, by_id: &[V3]) {
        let rows: Vec<V3> = if by_id.is_empty() {
            Vec::new()
        } else {
            self.ids
                .iter()
                .map(|&id| by_id.get(id as usize).copied().unwrap_or([0.0; 3]))
                .collect()
        };
        let ext = external_rows(&rows, &self.shortfall, self.gravity, self.n);
        self.queue
            .write_buffer(&self.buffers.ext, 0, bytemuck::cast_slice(&ext));
    }

    /// Hands the device's motion to `world`, the world it was made from (read, not stepped,
    /// since): each particle's position, velocity and angular velocity, each clump's pose,
    /// velocity and angular momentum, the time, the step count and the contact counts, in one
    /// read-back. What a coupled step's fluid half and the probes read; the springs stay on
    /// the device ([`GpuWorld::download`] hands them over).
    pub fn sync_motion(&self, world: &mut World) -> Result<(), GpuError> {
        let (m, clumps) = self.read_motion(true)?;
        world
            .adopt_motion(AdoptedMotion {
                ids: &self.ids,
                pos: m.pos,
                vel: m.vel,
                angvel: m.angvel,
                time: self.time,
                steps: self.steps,
                touching_pairs: m.touching_pairs,
                wall_contacts: m.wall_contacts,
                clumps,
            })
            .map_err(|e| GpuError::Unsupported(e.to_string()))
    }

    /// The bytes a coupled step moves: each particle's force down (32) and its position,
    /// velocity, angular velocity (3 × 32) and contact counts (8) up; each clump's load down
    /// (48) and its state up (the body's words, 256).
    pub fn handover_bytes(&self) -> usize {
        self.n * (32 + 3 * 32 + 8) + self.nclumps * (48 + 8 * CLUMP_WORDS)
    }

    /// One coupled step of `cw`, whose DEM world is the one this device world was made from
    /// (handed its motion back since, not stepped): the fluid's half on the CPU from the motion
    /// as it is ([`CoupledWorld::step_fluid`]: the averages, the fluid step, the forces), the
    /// forces on the particles by id and each clump's load written down, the substeps run
    /// here, and the motion read back into `cw.dem` ([`GpuWorld::sync_motion`]). The fluid
    /// stays on the CPU: its grid is small, and what crosses is the particles' forces down and
    /// their motion up. The substeps' time is added to `cw`'s DEM time.
    pub fn coupled_step(&mut self, cw: &mut CoupledWorld) -> Result<CoupledTimes, GpuError> {
        cw.step_fluid()?;
        let t = Instant::now();
        self.set_particle_forces(cw.dem.particle_forces());
        for (k, c) in cw.dem.clumps.iter().enumerate() {
            self.set_clump_load(k, c.ext_force.into(), c.ext_torque.into());
        }
        let mut times = CoupledTimes {
            handover: t.elapsed(),
            ..Default::default()
        };
        let t = Instant::now();
        let ran = self.run(cw.substeps() as u64);
        times.device = t.elapsed();
        cw.counters.dem_time += times.device;
        ran?;
        let t = Instant::now();
        self.sync_motion(&mut cw.dem)?;
        times.handover += t.elapsed();
        Ok(times)
    }

    /// Copies the first bytes of several buffers back in one submission and waits once.
    fn read_many(&self, parts: &[(&wgpu::Buffer, u64)]) -> Result<Vec<Vec<u8>>, GpuError> {
        let total: u64 = parts.iter().map(|p| p.1).sum();
        if total == 0 {
            return Ok(vec![Vec::new(); parts.len()]);
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: total,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        let mut at = 0;
        for &(buf, size) in parts {
            if size > 0 {
                enc.copy_buffer_to_buffer(buf, 0, &staging, at, size);
            }
            at += size;
        }
        self.queue.submit([enc.finish()]);
        let (tx, rx) = mpsc::channel();
        staging
            .slice(..)
            .map_async(wgpu::MapMode::Read, move |r| drop(tx.send(r)));
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| GpuError::Device(e.to_string()))?;
        rx.recv()
            .map_err(|e| GpuError::Device(e.to_string()))?
            .map_err(|e| GpuError::Device(e.to_string()))?;
        let view = staging
            .slice(..)
            .get_mapped_range()
            .map_err(|e| GpuError::Device(e.to_string()))?;
        let mut out = Vec::with_capacity(parts.len());
        let mut at = 0usize;
        for &(_, size) in parts {
            out.push(view[at..at + size as usize].to_vec());
            at += size as usize;
        }
        drop(view);
        staging.unmap();
        Ok(out)
    }

    /// Runs `n` steps, 256 to a submission, and waits for them.
    pub fn run(&mut self, n: u64) -> Result<(), GpuError> {
        let grains = (self.n as u32).div_ceil(WG);
        let clumps = (self.nclumps as u32).div_ceil(WG);
        let mut left = n;
        while left > 0 {
            let m = left.min(STEPS_PER_SUBMIT);
            let mut enc = self.device.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("dem steps"),
                    timestamp_writes: None,
                });
                pass.set_bind_group(0, &self.bind_group, &[]);
                let ind = &self.buffers.indirect;
                for _ in 0..m {
                    let p = &self.pipelines;
                    if clumps > 0 {
                        pass.set_pipeline(&p[9]);
                        pass.dispatch_workgroups(clumps, 1, 1);
                    }
                    pass.set_pipeline(&p[0]);
                    pass.dispatch_workgroups(grains, 1, 1);
                    pass.set_pipeline(&p[1]);
                    pass.set_bind_group(1, &self.indirect_group, &[]);
                    pass.dispatch_workgroups(1, 1, 1);
                    // bin, scan, scatter, sort_cells, build_list
                    for (k, off) in [(2, 0), (3, 24), (4, 0), (5, 12), (6, 0)] {
                        pass.set_pipeline(&p[k]);
                        pass.dispatch_workgroups_indirect(ind, off);
                    }
                    // forces, kick
                    for k in [7, 8] {
                        pass.set_pipeline(&p[k]);
                        pass.dispatch_workgroups(grains, 1, 1);
                    }
                    if clumps > 0 {
                        // one workgroup a body
                        pass.set_pipeline(&p[10]);
                        pass.dispatch_workgroups(self.nclumps as u32, 1, 1);
                    }
                }
            }
            self.queue.submit([enc.finish()]);
            left -= m;
            self.steps += m;
            self.time += m as f64 * self.dt;
        }
        let flags: Vec<u32> = self.read(&self.buffers.flags, 16)?;
        if flags[1] > self.capacity {
            return Err(GpuError::ListOverflow {
                found: flags[1],
                capacity: self.capacity,
            });
        }
        Ok(())
    }

    /// Copies `size` bytes of `buf` back and waits for them.
    fn read<T: bytemuck::Pod>(&self, buf: &wgpu::Buffer, size: u64) -> Result<Vec<T>, GpuError> {
        let bytes = self.read_many(&[(buf, size)])?;
        Ok(bytemuck::pod_collect_to_vec(&bytes[0]))
    }

    /// Reads the grains' state back (and checks that it is finite).
    pub fn state(&self) -> Result<GpuState, GpuError> {
        let (m, _) = self.read_motion(false)?;
        let flags: Vec<u32> = self.read(&self.buffers.flags, 16)?;
        Ok(GpuState {
            pos: m.pos,
            vel: m.vel,
            angvel: m.angvel,
            touching_pairs: m.touching_pairs,
            wall_contacts: m.wall_contacts,
            rebuilds: flags[2] as u64,
        })
    }

    /// The particles' motion and contact counts (and, with `clumps`, the bodies' states) in
    /// one read-back, checked to be finite.
    fn read_motion(&self, clumps: bool) -> Result<(Motion, Vec<AdoptedClump>), GpuError> {
        let n = self.n as u64;
        let nc = if clumps {
            (8 * CLUMP_WORDS * self.nclumps) as u64
        } else {
            0
        };
        let b = &self.buffers;
        let parts = self.read_many(&[
            (&b.pos, 32 * n),
            (&b.vel, 32 * n),
            (&b.angvel, 32 * n),
            (&b.touching, 8 * n),
            (&b.clump, nc),
        ])?;
        let xyz = |bytes: &[u8]| -> Vec<V3> {
            bytemuck::pod_collect_to_vec::<u8, [f64; 4]>(bytes)
                .iter()
                .map(|a| [a[0], a[1], a[2]])
                .collect()
        };
        let (pos, vel, angvel) = (xyz(&parts[0]), xyz(&parts[1]), xyz(&parts[2]));
        let finite = pos
            .iter()
            .chain(&vel)
            .chain(&angvel)
            .all(|v| v.iter().all(|x| x.is_finite()));
        if !finite {
            return Err(GpuError::NonFinite(self.steps));
        }
        let touching = bytemuck::pod_collect_to_vec::<u8, [u32; 2]>(&parts[3]);
        let pair_entries: usize = touching.iter().map(|t| t[0] as usize).sum();
        let bodies = bytemuck::pod_collect_to_vec::<u8, f64>(&parts[4])
            .chunks_exact(CLUMP_WORDS)
            .map(clump_of)
            .collect();
        let m = Motion {
            pos,
            vel,
            angvel,
            touching_pairs: pair_entries / 2,
            wall_contacts: touching.iter().map(|t| t[1] as usize).sum(),
        };
        Ok((m, bodies))
    }

    /// Hands the device's state back to `world`, the world it was made from (or one it was
    /// handed back to before): positions, velocities, loads, time and steps, and every
    /// contact's tangential history, so that the world's next step goes on as the device's
    /// would have (to rounding). The world's lists are rebuilt.
    pub fn download(&self, world: &mut World) -> Result<(), GpuError> {
        let (s, clumps) = self.read_motion(true)?;
        let n = self.n as u64;
        let k = self.capacity as usize;
        let xyz = |v: Vec<[f64; 4]>| -> Vec<V3> { v.iter().map(|a| [a[0], a[1], a[2]]).collect() };
        let force = xyz(self.read(&self.buffers.force, 32 * n)?);
        let torque = xyz(self.read(&self.buffers.torque, 32 * n)?);
        let nbr: Vec<u32> = self.read(&self.buffers.nbr, 4 * n * k as u64)?;
        let count: Vec<u32> = self.read(&self.buffers.count, 4 * n)?;
        let hist: Vec<f64> = self.read(&self.buffers.hist, HIST_BYTES * n * k as u64)?;
        let nw = self.nwalls;
        let mut pairs = std::collections::HashMap::new();
        for i in 0..self.n {
            for e in 0..count[i] as usize {
                let s = HIST_WORDS * (i * k + e);
                let h = &hist[s..s + HIST_WORDS];
                if h[0] != 0.0 || h[1] != 0.0 || h[2] != 0.0 {
                    let j = nbr[i * k + e] as usize;
                    pairs.insert((self.ids[i], self.ids[j]), [h[0], h[1], h[2]]);
                }
            }
        }
        let mut walls = Vec::new();
        if nw > 0 {
            let hw: Vec<[f64; 4]> = self.read(&self.buffers.hist_wall, 32 * n * nw as u64)?;
            for i in 0..self.n {
                for w in 0..nw {
                    let h = hw[i * nw + w];
                    if h[0] != 0.0 || h[1] != 0.0 || h[2] != 0.0 {
                        walls.push((self.ids[i], w as u32, [h[0], h[1], h[2]]));
                    }
                }
            }
        }
        let mut bodies = Vec::new();
        if self.nboxes > 0 {
            let nb = self.nboxes;
            let bc: Vec<[f64; 4]> = self.read(&self.buffers.box_contact, 96 * n * nb as u64)?;
            for i in 0..self.n {
                for (b, &c) in self.box_clumps.iter().enumerate() {
                    let h = bc[3 * (i * nb + b)];
                    if h[0] != 0.0 || h[1] != 0.0 || h[2] != 0.0 {
                        bodies.push((self.ids[i], c as u32, [h[0], h[1], h[2]]));
                    }
                }
            }
        }
        world
            .adopt_state(AdoptedState {
                ids: self.ids.clone(),
                pos: s.pos,
                vel: s.vel,
                angvel: s.angvel,
                force,
                torque,
                time: self.time,
                steps: self.steps,
                pairs,
                walls,
                bodies,
                touching_pairs: s.touching_pairs,
                wall_contacts: s.wall_contacts,
                clumps,
            })
            .map_err(|e| GpuError::Unsupported(e.to_string()))
    }

    /// The clumps' centres (m), orientations (body to world, quaternion x, y, z, w),
    /// velocities (m/s) and angular momenta in the body frame (kg·m²/s), read back.
    pub fn clumps(&self) -> Result<Vec<ClumpState>, GpuError> {
        if self.nclumps == 0 {
            return Ok(Vec::new());
        }
        let f: Vec<f64> =
            self.read(&self.buffers.clump, (8 * CLUMP_WORDS * self.nclumps) as u64)?;
        Ok(f.chunks_exact(CLUMP_WORDS)
            .map(|c| {
                let a = clump_of(c);
                ClumpState {
                    pos: a.pos,
                    orientation: a.orientation,
                    vel: a.vel,
                    ang_mom_body: a.ang_mom_body,
                }
            })
            .collect())
    }

    /// Translational and rotational kinetic energy of a read-back state (J).
    pub fn kinetic_energy(&self, s: &GpuState) -> (f64, f64) {
        let tr = s
            .vel
            .iter()
            .zip(&self.mass)
            .map(|(v, m)| 0.5 * m * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]))
            .sum();
        let rot = s
            .angvel
            .iter()
            .zip(&self.inertia)
            .map(|(w, i)| 0.5 * i * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]))
            .sum();
        (tr, rot)
    }

    /// A hash of the read-back positions and velocities, bit for bit (xxh3), for determinism
    /// checks.
    pub fn state_hash(s: &GpuState) -> u64 {
        let mut bytes = Vec::with_capacity(s.pos.len() * 72);
        for v in s.pos.iter().chain(&s.vel).chain(&s.angvel) {
            for x in v {
                bytes.extend_from_slice(&x.to_le_bytes());
            }
        }
        xxhash_rust::xxh3::xxh3_64(&bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_list_takes_the_bound_or_what_one_binding_holds() {
        let gib2 = (1u64 << 31) - 1;
        // the settle benchmark's grains at 400k: the bound fits
        assert_eq!(list_capacity(45, 12, 400_000, gib2), Ok(45));
        // at 1.6 million: 2 GiB holds 55 slots of 24 bytes a grain, so the bound of 45 fits
        // (32-byte slots would have held 41)
        assert_eq!(list_capacity(45, 12, 1_600_000, gib2), Ok(45));
        // a wide grading (bound 256) at el-shamy's size on a 128 MiB binding: cut to 250
        assert_eq!(list_capacity(900, 30, 22_303, 128 << 20), Ok(250));
        // never under the neighbours a grain has now, nor under 16
        assert_eq!(list_capacity(4, 3, 10, gib2), Ok(16));
        assert_eq!(list_capacity(20, 90, 10, gib2), Ok(90));
        let why = list_capacity(45, 12, 400_000, 128 << 20).unwrap_err();
        assert!(why.contains("400000 grains × 16 slots, 146 MB"), "{why}");
        assert!(why.contains("largest storage binding (128 MB)"), "{why}");
        assert!(list_capacity(20, 1 << 26, 10, gib2).is_err());
    }
}
