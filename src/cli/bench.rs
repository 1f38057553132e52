//! `levee bench dem`: the DEM settle benchmark (DESIGN §4).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use levee::gpu::{Backend, Exchange};
use levee::physics::dem::Kernel;
use levee::tools::bench::{
    SETTLE_PARTICLES, SettleInit, coupled_world, fluid_scene, generate_init, parse_init_csv,
    settle_world,
};

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// The DEM settle benchmark: spheres released from a lattice into a box, timed over a fixed
    /// number of steps (the same work as tests/bench/liggghts/in.settle).
    Dem(DemArgs),
    /// The coupled benchmark: the settle scene in pore water on the paper's fluid grid, with
    /// the time split between DEM substeps, fluid steps and the coupling.
    Coupled(CoupledArgs),
    /// The pressure solve alone on a grid of any size (a porous bed with a structure's
    /// footprint and two water levels), timed per fluid step.
    Fluid(FluidArgs),
    /// The GPU adapters wgpu finds, and whether each can run the DEM (f64 in shaders); exits
    /// 1 when none can.
    Adapters {
        /// Print one JSON line.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args, Debug)]
pub struct CoupledArgs {
    /// Initial state `id,x,y,z,d` (SI); without it the reference lattice is generated.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Fluid steps timed.
    #[arg(long, default_value_t = 500)]
    fluid_steps: u64,
    /// DEM steps per fluid step (the paper's 20).
    #[arg(long, default_value_t = 20)]
    substeps: u32,
    /// Fluid grid cells per axis (the paper's 44,3,8).
    #[arg(long, value_delimiter = ',', default_values_t = [44, 3, 8])]
    grid: Vec<usize>,
    /// Worker threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Gravity (m/s²); the paper's 100 g by default.
    #[arg(long, default_value_t = 981.0)]
    gravity: f64,
    /// Pore fluid viscosity (Pa·s); the paper's 0.1 (100 × water).
    #[arg(long, default_value_t = 0.1)]
    viscosity: f64,
    /// DEM time step (s).
    #[arg(long, default_value_t = 2e-5)]
    dt: f64,
    /// Where the grains step: cpu, or gpu (the fluid on the CPU; the hand-over's time is
    /// reported on its own).
    #[arg(long, default_value = "cpu")]
    backend: Backend,
    /// With --backend gpu, what a fluid step exchanges: `motion` (the grains' forces down and
    /// their motion up) or `cells` (the cells' sums up and their fields down, the averaging
    /// and the forces on the device).
    #[arg(long, default_value = "motion")]
    exchange: Exchange,
    /// Print one JSON line.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
pub struct FluidArgs {
    /// Cells per axis.
    #[arg(long, value_delimiter = ',', default_values_t = [44, 3, 8])]
    grid: Vec<usize>,
    /// Fluid steps timed (each with a slightly changed porosity, so that every solve works).
    /// The clear water above the bed accelerates between the two levels: past about 425 steps
    /// of the default grid and step it crosses the Courant limit and the fluid refuses the step.
    #[arg(long, default_value_t = 20)]
    steps: u64,
    /// Fluid step (s): 20 DEM steps of 2e-5 s.
    #[arg(long, default_value_t = 4e-4)]
    dt: f64,
    /// Gravity (m/s²).
    #[arg(long, default_value_t = 981.0)]
    gravity: f64,
    /// Viscosity (Pa·s).
    #[arg(long, default_value_t = 0.1)]
    viscosity: f64,
    /// Print one JSON line.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
pub struct DemArgs {
    /// Initial state `id,x,y,z,d` (SI) from tests/bench/gen_settle_init.py; without it
    /// the same lattice is generated here.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Particle count of a generated lattice (ignored with --init).
    #[arg(long, default_value_t = SETTLE_PARTICLES)]
    particles: usize,
    /// Timed steps.
    #[arg(long, default_value_t = 20_000)]
    steps: u64,
    /// Worker threads (the result is bitwise the same for any count).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Gravity (m/s², downwards); 981 is the paper's 100 g.
    #[arg(long, default_value_t = 9.81)]
    gravity: f64,
    /// Time step (s).
    #[arg(long, default_value_t = 2e-5)]
    dt: f64,
    /// Verlet skin (m).
    #[arg(long, default_value_t = 1e-3)]
    skin: f64,
    /// Seed of a generated lattice.
    #[arg(long, default_value_t = 20_240_611)]
    seed: u64,
    /// Instruction set of the force pass, the kick and the list build: portable or avx2 (avx2
    /// where this CPU has it, by default; the results are bitwise the same with either).
    #[arg(long)]
    kernel: Option<Kernel>,
    /// Particle count of a second generated lattice, stepped in turn with the first,
    /// `--slice` steps at a time, and the ratio of its rate to the first's: a host whose speed
    /// drifts then slows both alike (the scaling target, 400,000 against 22,303).
    #[arg(long)]
    against: Option<usize>,
    /// Steps per turn with `--against`.
    #[arg(long, default_value_t = 250)]
    slice: u64,
    /// Print one JSON line instead of a table.
    #[arg(long)]
    json: bool,
    /// Where the DEM runs: the CPU engine, or a GPU (wgpu; an error naming the reason when
    /// no adapter with f64 shaders is found, never a fallback to the CPU).
    #[arg(long, default_value = "cpu")]
    backend: Backend,
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Dem(a) => dem(a),
        BenchCommand::Coupled(a) => coupled(a),
        BenchCommand::Fluid(a) => fluid(a),
        BenchCommand::Adapters { json } => adapters(json),
    }
}

fn dem(a: DemArgs) -> Result<()> {
    if a.threads == 0 {
        bail!("--threads must be at least 1");
    }
    let init = match &a.init {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            parse_init_csv(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => {
            if a.particles == 0 {
                bail!("--particles must be at least 1");
            }
            generate_init(a.particles, a.seed)
        }
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads)
        .build()
        .context("starting the thread pool")?;
    if let Some(n) = a.against {
        return dem_pair(&a, init, n, &pool);
    }
    if a.backend == Backend::Gpu {
        return dem_gpu(&a, &init);
    }
    let (world, wall_s) = pool.install(|| -> Result<_> {
        let mut world = settle_world(&init, a.gravity, a.dt, a.skin)?;
        drop(init);
        set_kernel(&mut world, a.kernel)?;
        let t = Instant::now();
        world.run(a.steps)?;
        Ok((world, t.elapsed().as_secs_f64()))
    })?;
    let out = dem_report(&world, &a, wall_s, peak_rss_bytes());
    if a.json {
        println!("{out}");
    } else {
        print_dem(&out);
    }
    Ok(())
}

/// `levee bench adapters`.
fn adapters(json: bool) -> Result<()> {
    let found = levee::gpu::adapters();
    if json {
        let list: Vec<_> = found
            .iter()
            .map(|(a, f64)| serde_json::json!({"adapter": a, "shader_f64": f64}))
            .collect();
        println!("{}", serde_json::Value::Array(list));
    } else if found.is_empty() {
        println!("no adapter found (no Vulkan, Metal or DX12 driver)");
    } else {
        for (a, f64) in &found {
            println!(
                "{} ({}, {}, {}): {}",
                a.name,
                a.backend,
                a.device_type,
                a.driver,
                if *f64 {
                    "runs the DEM (f64 in shaders)"
                } else {
                    "no f64 in shaders: cannot run the DEM"
                }
            );
        }
    }
    if !found.iter().any(|(_, f64)| *f64) {
        bail!("no adapter can run the DEM on the GPU");
    }
    Ok(())
}

/// `levee bench dem --backend gpu`: the same world built on the CPU, stepped on the device.
fn dem_gpu(a: &DemArgs, init: &SettleInit) -> Result<()> {
    if a.kernel.is_some() {
        bail!(
            "--kernel picks the CPU engine's instruction set; it has no meaning with --backend gpu"
        );
    }
    let world = settle_world(init, a.gravity, a.dt, a.skin)?;
    let mut gpu = levee::gpu::GpuWorld::new(&world).context("--backend gpu")?;
    // the shaders compile and the first rebuild runs before the clock starts
    gpu.run(1)?;
    let t = Instant::now();
    gpu.run(a.steps)?;
    let state = gpu.state()?;
    let wall_s = t.elapsed().as_secs_f64();
    let n = gpu.len();
    let (ke, ke_rot) = gpu.kinetic_energy(&state);
    let info = gpu.adapter();
    let out = serde_json::json!({
        "particles": n,
        "steps": a.steps,
        "backend": "gpu",
        "adapter": info.name,
        "adapter_backend": info.backend,
        "adapter_type": info.device_type,
        "driver": info.driver,
        "gravity_m_s2": a.gravity,
        "dt_s": gpu.dt(),
        "wall_s": wall_s,
        "particle_steps_per_s": n as f64 * a.steps as f64 / wall_s,
        "state_hash": format!("{:016x}", levee::gpu::GpuWorld::state_hash(&state)),
        "kinetic_energy_j": ke,
        "rotational_energy_j": ke_rot,
        "contacts_per_particle": 2.0 * state.touching_pairs as f64 / n as f64,
        "wall_contacts": state.wall_contacts,
        "neighbor_rebuilds": state.rebuilds,
        "list_capacity": gpu.capacity(),
        "peak_rss_bytes": peak_rss_bytes(),
    });
    if a.json {
        println!("{out}");
    } else {
        let f = |k: &str| out[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "DEM settle benchmark on the GPU: {n} particles, {} steps, g = {} m/s², dt = {:.3e} s, {} ({}, {}, {})",
            a.steps,
            a.gravity,
            gpu.dt(),
            info.name,
            info.backend,
            info.device_type,
            info.driver
        );
        println!(
            "  particle-steps/s      {:.4e}   ({:.3} s)",
            f("particle_steps_per_s"),
            wall_s
        );
        println!(
            "  kinetic energy        {:.6e} J translational, {:.6e} J rotational",
            ke, ke_rot
        );
        println!(
            "  contacts / particle   {:.4}   ({} rebuilds, {} list slots a grain)",
            f("contacts_per_particle"),
            state.rebuilds,
            gpu.capacity()
        );
    }
    Ok(())
}

/// `levee bench dem --against N`: the two worlds stepped in turn, `--slice` steps each, every
/// turn timed on its own. Each turn starts with the cache holding the other world's data; a
/// 22k world refills its few megabytes in about a millisecond, against about a second for a
/// turn of 250 steps (an estimate from the sizes, not a measurement). Peak memory is left out
/// of the reports: the process holds both worlds.
fn dem_pair(a: &DemArgs, init: SettleInit, against: usize, pool: &rayon::ThreadPool) -> Result<()> {
    if against == 0 || a.slice == 0 {
        bail!("--against and --slice must be at least 1");
    }
    let second = generate_init(against, a.seed);
    let (worlds, walls) = pool.install(|| -> Result<_> {
        let mut worlds = [
            settle_world(&init, a.gravity, a.dt, a.skin)?,
            settle_world(&second, a.gravity, a.dt, a.skin)?,
        ];
        for w in &mut worlds {
            set_kernel(w, a.kernel)?;
        }
        let mut walls = [0.0f64; 2];
        let mut done = 0;
        while done < a.steps {
            let n = a.slice.min(a.steps - done);
            for (w, wall) in worlds.iter_mut().zip(&mut walls) {
                let t = Instant::now();
                w.run(n)?;
                *wall += t.elapsed().as_secs_f64();
            }
            done += n;
        }
        Ok((worlds, walls))
    })?;
    let reports: Vec<_> = worlds
        .iter()
        .zip(walls)
        .map(|(w, wall)| dem_report(w, a, wall, None))
        .collect();
    let rate = |r: &serde_json::Value| r["particle_steps_per_s"].as_f64().unwrap_or(f64::NAN);
    let ratio = rate(&reports[1]) / rate(&reports[0]);
    if a.json {
        let out = serde_json::json!({ "slice": a.slice, "worlds": reports, "ratio": ratio });
        println!("{out}");
    } else {
        for r in &reports {
            print_dem(r);
        }
        println!(
            "rate of {} particles / rate of {}: {ratio:.3} (turns of {} steps)",
            worlds[1].particles.len(),
            worlds[0].particles.len(),
            a.slice
        );
    }
    Ok(())
}

/// Runs `world` on `kernel` when one is asked for, or says that this CPU lacks it.
fn set_kernel(world: &mut levee::physics::world::World, kernel: Option<Kernel>) -> Result<()> {
    if let Some(k) = kernel {
        let got = world.set_kernel(k);
        if got != k {
            bail!(
                "--kernel {}: this CPU lacks its instructions (the widest it runs is {})",
                k.name(),
                got.name()
            );
        }
    }
    Ok(())
}

/// The JSON report of one benchmark world after `a.steps` steps in `wall_s` seconds.
fn dem_report(
    world: &levee::physics::world::World,
    a: &DemArgs,
    wall_s: f64,
    rss: Option<u64>,
) -> serde_json::Value {
    let n = world.particles.len();
    let c = &world.counters;
    let pps = n as f64 * a.steps as f64 / wall_s;
    let ke = world.particles.kinetic_energy_translational();
    let ke_rot = world.particles.kinetic_energy_rotational();
    let cpp = 2.0 * world.touching_pairs() as f64 / n as f64;
    serde_json::json!({
        "particles": n,
        "steps": a.steps,
        "threads": a.threads,
        "gravity_m_s2": a.gravity,
        "dt_s": world.dt(),
        "kernel": world.kernel().name(),
        "wall_s": wall_s,
        "particle_steps_per_s": pps,
        "state_hash": format!("{:016x}", world.state_hash()),
        "kinetic_energy_j": ke,
        "rotational_energy_j": ke_rot,
        "contacts_per_particle": cpp,
        "neighbor_rebuilds": c.neighbor_rebuilds,
        "listed_pairs": world.listed_pairs(),
        "neighbor_s": c.neighbor_time.as_secs_f64(),
        "contact_s": c.contact_time.as_secs_f64(),
        "integrate_s": c.integrate_time.as_secs_f64(),
        "peak_rss_bytes": rss,
        "peak_rss_bytes_per_particle": rss.map(|r| r as f64 / n as f64),
    })
}

/// The table of one benchmark world, from its [`dem_report`].
fn print_dem(r: &serde_json::Value) {
    let f = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
    println!(
        "DEM settle benchmark: {} particles, {} steps, {} thread(s), g = {} m/s², dt = {:.3e} s, {} kernel",
        r["particles"],
        r["steps"],
        r["threads"],
        f("gravity_m_s2"),
        f("dt_s"),
        r["kernel"].as_str().unwrap_or("?")
    );
    println!(
        "  particle-steps/s      {:.4e}   ({:.3} s)",
        f("particle_steps_per_s"),
        f("wall_s")
    );
    println!(
        "  neighbour / contact / integrate   {:.3} / {:.3} / {:.3} s",
        f("neighbor_s"),
        f("contact_s"),
        f("integrate_s")
    );
    println!(
        "  kinetic energy        {:.4e} J (rotational {:.4e} J)",
        f("kinetic_energy_j"),
        f("rotational_energy_j")
    );
    println!("  contacts per particle {:.4}", f("contacts_per_particle"));
    println!("  neighbour rebuilds    {}", r["neighbor_rebuilds"]);
    println!(
        "  state hash            {}",
        r["state_hash"].as_str().unwrap_or("?")
    );
    if let (Some(b), Some(per)) = (
        r["peak_rss_bytes"].as_f64(),
        r["peak_rss_bytes_per_particle"].as_f64(),
    ) {
        println!(
            "  peak memory           {:.1} MB ({per:.0} B/particle)",
            b / 1e6
        );
    }
}

fn read_init(path: &Option<PathBuf>) -> Result<SettleInit> {
    match path {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            parse_init_csv(&text).with_context(|| format!("parsing {}", p.display()))
        }
        None => Ok(generate_init(SETTLE_PARTICLES, 20_240_611)),
    }
}

fn grid_dims(v: &[usize]) -> Result<[usize; 3]> {
    match v {
        [a, b, c] if *a > 0 && *b > 0 && *c > 0 => Ok([*a, *b, *c]),
        _ => bail!("--grid needs three positive cell counts, e.g. 44,3,8"),
    }
}

fn coupled(a: CoupledArgs) -> Result<()> {
    if a.threads == 0 {
        bail!("--threads must be at least 1");
    }
    let dims = grid_dims(&a.grid)?;
    let init = read_init(&a.init)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads)
        .build()
        .context("starting the thread pool")?;
    let (w, wall_s, handover_s, handover_bytes, adapter) = pool.install(|| -> Result<_> {
        let mut w = coupled_world(&init, a.gravity, a.dt, 1e-3, dims, a.substeps, a.viscosity)?;
        let mut gpu = match a.backend {
            Backend::Cpu => None,
            Backend::Gpu => Some(levee::gpu::GpuWorld::new(&w.dem).context("--backend gpu")?),
        };
        let mut handover = 0.0;
        let t = Instant::now();
        for _ in 0..a.fluid_steps {
            match gpu.as_mut() {
                Some(g) => {
                    let t = match a.exchange {
                        Exchange::Motion => g.coupled_step(&mut w)?,
                        Exchange::Cells => g.coupled_step_cells(&mut w)?,
                    };
                    handover += t.handover.as_secs_f64();
                }
                None => {
                    w.step()?;
                }
            }
        }
        let handover_bytes = gpu.as_ref().map(|g| match a.exchange {
            Exchange::Motion => g.handover_bytes(),
            Exchange::Cells => {
                g.cells_handover_bytes(w.fluid.grid().cells(), w.fluid.patches().len())
            }
        });
        if let Some(g) = &gpu {
            // the grains as the device has them, for the hash and the energy below
            let t = Instant::now();
            g.sync_motion(&mut w.dem)?;
            handover += t.elapsed().as_secs_f64();
        }
        let adapter = gpu.map(|g| g.adapter().clone());
        Ok((
            w,
            t.elapsed().as_secs_f64(),
            handover,
            handover_bytes,
            adapter,
        ))
    })?;
    let c = &w.counters;
    let n = w.dem.particles.len();
    let dem_s = c.dem_time.as_secs_f64();
    let fluid_s = c.fluid_time.as_secs_f64();
    let coupling_s = c.coupling_time.as_secs_f64();
    let share = (fluid_s + coupling_s) / wall_s;
    let mean_it = c.solver_iterations as f64 / c.fluid_steps.max(1) as f64;
    let out = serde_json::json!({
        "particles": n,
        "fluid_cells": dims[0] * dims[1] * dims[2],
        "grid": dims,
        "fluid_steps": c.fluid_steps,
        "dem_steps": w.dem.steps(),
        "substeps": a.substeps,
        "threads": a.threads,
        "gravity_m_s2": a.gravity,
        "viscosity_pa_s": a.viscosity,
        "dem_dt_s": w.dem.dt(),
        "wall_s": wall_s,
        "dem_s": dem_s,
        "fluid_s": fluid_s,
        "coupling_s": coupling_s,
        "fluid_and_coupling_share": share,
        "mean_solver_iterations": mean_it,
        "max_solver_iterations": c.max_solver_iterations,
        "state_hash": format!("{:016x}", w.dem.state_hash()),
        "kinetic_energy_j": w.dem.kinetic_energy(),
        "last_courant": w.last_report().courant,
        "backend": a.backend,
        "handover_s": handover_s,
        "exchange": (a.backend == Backend::Gpu).then_some(a.exchange),
        "handover_bytes_per_fluid_step": handover_bytes,
        "adapter": adapter,
    });
    if a.json {
        println!("{out}");
    } else {
        println!(
            "Coupled benchmark: {n} particles, {}x{}x{} cells, {} fluid steps x {} DEM steps, {} thread(s), g = {} m/s²",
            dims[0], dims[1], dims[2], c.fluid_steps, a.substeps, a.threads, a.gravity
        );
        println!("  wall                  {wall_s:.3} s");
        println!("  DEM / fluid / coupling {dem_s:.3} / {fluid_s:.3} / {coupling_s:.3} s");
        if let Some(ad) = &adapter {
            println!(
                "  on the GPU            {} ({}), {} exchange; hand-over {handover_s:.3} s",
                ad.name, ad.driver, a.exchange
            );
        }
        println!(
            "  fluid + coupling      {:.1} % of the coupled step",
            100.0 * share
        );
        println!(
            "  pressure solve        {mean_it:.1} iterations per step (max {})",
            c.max_solver_iterations
        );
        println!("  state hash            {:016x}", w.dem.state_hash());
    }
    Ok(())
}

fn fluid(a: FluidArgs) -> Result<()> {
    let dims = grid_dims(&a.grid)?;
    let mut f = fluid_scene(dims, a.gravity, a.viscosity)?;
    let base: Vec<f64> = f.porosity.clone();
    let mut iters = Vec::new();
    let mut times = Vec::new();
    for s in 0..a.steps {
        // a small moving perturbation of the bed's porosity: ∂n/∂t ≠ 0 in every step
        for (c, n) in f.porosity.iter_mut().enumerate() {
            if base[c] < 1.0 {
                *n = base[c] + 1e-4 * ((c as f64) * 0.37 + s as f64).sin();
            }
        }
        let t = Instant::now();
        let r = f.step(a.dt)?;
        times.push(t.elapsed().as_secs_f64());
        iters.push(r.solve.iterations);
    }
    let total: f64 = times.iter().sum();
    let per_step = total / a.steps.max(1) as f64;
    let mean_it = iters.iter().map(|&i| i as f64).sum::<f64>() / iters.len().max(1) as f64;
    let max_it = iters.iter().copied().max().unwrap_or(0);
    let out = serde_json::json!({
        "grid": dims,
        "fluid_cells": dims[0] * dims[1] * dims[2],
        "steps": a.steps,
        "dt_s": a.dt,
        "wall_s": total,
        "seconds_per_step": per_step,
        "first_step_s": times.first(),
        "mean_solver_iterations": mean_it,
        "max_solver_iterations": max_it,
    });
    if a.json {
        println!("{out}");
    } else {
        println!(
            "Fluid step benchmark: {}x{}x{} cells, {} steps of {:.1e} s",
            dims[0], dims[1], dims[2], a.steps, a.dt
        );
        println!("  per step              {:.4e} s", per_step);
        println!("  pressure solve        {mean_it:.1} iterations per step (max {max_it})");
    }
    Ok(())
}

/// Peak resident set size of this process (Linux `VmHWM`), if known.
fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}
