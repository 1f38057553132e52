//! `levee bench dem`: the DEM settle benchmark (DESIGN §4).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use levee::bench::{SETTLE_PARTICLES, generate_init, parse_init_csv, settle_world};

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// The DEM settle benchmark: spheres released from a lattice into a box, timed over a fixed
    /// number of steps (the same work as shared/peers/liggghts/in.settle).
    Dem(DemArgs),
}

#[derive(Args, Debug)]
pub struct DemArgs {
    /// Initial state `id,x,y,z,d` (SI) from shared/peers/common/gen_settle_init.py; without it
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
    /// Print one JSON line instead of a table.
    #[arg(long)]
    json: bool,
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Dem(a) => dem(a),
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
    let (world, wall_s) = pool.install(|| -> Result<_> {
        let mut world = settle_world(&init, a.gravity, a.dt, a.skin)?;
        drop(init);
        let t = Instant::now();
        world.run(a.steps)?;
        Ok((world, t.elapsed().as_secs_f64()))
    })?;
    let n = world.particles.len();
    let c = &world.counters;
    let pps = n as f64 * a.steps as f64 / wall_s;
    let ke = world.particles.kinetic_energy_translational();
    let ke_rot = world.particles.kinetic_energy_rotational();
    let cpp = 2.0 * world.touching_pairs() as f64 / n as f64;
    let rss = peak_rss_bytes();
    let out = serde_json::json!({
        "particles": n,
        "steps": a.steps,
        "threads": a.threads,
        "gravity_m_s2": a.gravity,
        "dt_s": world.dt(),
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
    });
    if a.json {
        println!("{out}");
    } else {
        println!(
            "DEM settle benchmark: {n} particles, {} steps, {} thread(s), g = {} m/s², dt = {:.3e} s",
            a.steps,
            a.threads,
            a.gravity,
            world.dt()
        );
        println!("  particle-steps/s      {pps:.4e}   ({wall_s:.3} s)");
        println!(
            "  neighbour / contact / integrate   {:.3} / {:.3} / {:.3} s",
            c.neighbor_time.as_secs_f64(),
            c.contact_time.as_secs_f64(),
            c.integrate_time.as_secs_f64()
        );
        println!("  kinetic energy        {ke:.4e} J (rotational {ke_rot:.4e} J)");
        println!("  contacts per particle {cpp:.4}");
        println!("  neighbour rebuilds    {}", c.neighbor_rebuilds);
        println!("  state hash            {:016x}", world.state_hash());
        if let Some(r) = rss {
            println!(
                "  peak memory           {:.1} MB ({:.0} B/particle)",
                r as f64 / 1e6,
                r as f64 / n as f64
            );
        }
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
