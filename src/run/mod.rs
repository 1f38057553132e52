//! The runner: drives a checked scenario through its stages (DESIGN §2.5), samples the
//! probes, and hands every output to its sinks, which write the files of DESIGN §3.1
//! (`summary.json`, `probes.csv`, `trajectory.mcap`) and feed the live stream.
//!
//! The stages ([`Stage`]), each named in the outputs with its wall time:
//! 1. `settle_1g`: the generated grains fall from their loose lattice at 1 g and settle (dry,
//!    with PFC local damping 0.3, a preparation device) until their mean speed is below the
//!    scenario's threshold or the stage's time limit ([`settle`]);
//! 2. `settle_ng`: the same at N g;
//! 3. `place_structure`: each structure is placed on the deposit surface, its base where a
//!    vertical drop first touches a grain ([`placement`]), its weight is ramped in ([`seat`])
//!    and the whole settles again (the world is rebuilt with the clumps: the grains keep
//!    their positions and velocities, the contact history restarts);
//! 4. `seepage`: pore water on: its load on the grains and structures is ramped in with the
//!    local damping still on and the whole settles submerged; then, undamped from
//!    here on, the levels stay at their initial heights for the scenario's seepage time;
//! 5. `rise`: the rising levels go up at their rate (prototype Pa/s at the floor) until
//!    complete failure or every level at its maximum (`wet.rs`).
//!
//! A frozen bed skips the settling stages; a dry scenario stops after stage 3.
//!
//! Probes ([`probes`], measured in `measure.rs`) are sampled every `probes.interval_s` of
//! prototype time in stages 4 and 5, all in prototype units. The structure's *head* is the
//! upstream level above the ground: the surface grains' tops under the first structure's
//! footprint before it is placed ([`placement`]), `ground_level_m` in `summary.json`.
//!
//! The runner knows no file format: it hands [`sink::Record`]s to a [`sink::FrameSink`]
//! ([`output`] for the files, [`sink::LiveSink`] for a live observer). Its state between
//! steps is `state.rs`, saved as checkpoints ([`checkpoint`]) that resume bitwise. It must
//! never import the service.

pub mod checkpoint;
pub mod control;
pub mod deposit;
mod device;
pub mod ensemble;
pub mod error;
pub mod frame;
pub(crate) mod measure;
pub mod output;
pub mod packing;
pub mod placement;
pub mod probes;
pub mod settle;
pub mod sink;
pub mod stage;
pub(crate) mod state;
pub mod summary;
mod wet;

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

pub use control::{Flow, Progress, Stop};
pub use deposit::{DepositUse, Deposits};
pub use error::{OutputError, RunError, Stopped};
pub use measure::exit_gradient;
pub use output::mcap::{frame_quantum, log_time, point_cloud};
pub use probes::{PROFILE_POINTS, ProbeSample};
pub use settle::{SEAT_RAMP_STEPS, place_structures, seat};
pub use sink::{FrameSink, LiveTap};
pub use stage::Stage;
pub use state::checkpoint_model_time;
pub use summary::{Event, StageTime, Summary};

use crate::physics::coupling::CoupledWorld;
use crate::scenario::{Scenario, build};
use settle::{Settling, WET_IN_CHECKS, seat_on, settle, wet_in};
use sink::{FanOut, FluidSection, LiveSink, Particles, Record};
use state::{Phase, RunState};

/// The checkpoint a run keeps up to date (`checkpoints/latest.ckpt`).
const LATEST: &str = "latest";

/// How to run.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Stop after this stage (its checkpoint written), e.g. to reuse a settled deposit.
    pub stop_after: Option<Stage>,
    /// Start from this checkpoint (of this run, to resume it, or of an earlier run with the
    /// same grains, to start from its saved stage).
    pub from: Option<std::path::PathBuf>,
    /// Wall seconds between checkpoints within a stage (0: at stage ends only).
    pub checkpoint_interval_s: f64,
    /// The scenario document as submitted (kept in the trajectory's metadata); the parsed
    /// document re-serialised when absent.
    pub submitted: Option<Vec<u8>>,
    /// Worker threads (recorded in the metadata).
    pub threads: usize,
    /// A stop request to watch.
    pub stop: Stop,
    /// A live observer of the probes, events and particle frames.
    pub live: Option<LiveTap>,
    /// A pause of the writer thread before each record: a slow disk, for tests of the
    /// writer's isolation (zero in use).
    pub writer_delay: Duration,
    /// Prepared deposits to start from and to store ([`deposit`]); none by default.
    pub deposits: Option<Deposits>,
    /// Where the DEM steps: the CPU engine, or a GPU for every stage whose world it runs (the
    /// settling, a structure's seating, the coupled stages with their fluid on the CPU; a
    /// world the device cannot hold stays on the CPU, and the log says why).
    pub backend: crate::gpu::Backend,
    /// What a coupled step on the GPU exchanges with the fluid on the CPU: the grains' motion
    /// and forces, or the cells' sums and fields.
    pub exchange: crate::gpu::Exchange,
}

impl RunOptions {
    /// The device the dry settling runs on, as a deposit's key names it: `None` for the CPU
    /// engine; an error when the GPU was asked for and no adapter can run it.
    fn device_identity(&self) -> Result<Option<String>, RunError> {
        Ok(match self.backend {
            crate::gpu::Backend::Cpu => None,
            crate::gpu::Backend::Gpu => {
                let a = crate::gpu::preferred_adapter()?;
                Some(format!("gpu {} {}", a.name, a.driver))
            }
        })
    }
}

/// What the stages of one run share: the scenario, the options, the folder and the outputs.
struct Runner<'a> {
    s: &'a Scenario,
    opts: &'a RunOptions,
    dir: &'a Path,
    out: &'a mut dyn FrameSink,
    /// Simulation-thread time spent making and handing over records.
    output_time: Duration,
    last_checkpoint: Instant,
    wall: Instant,
    /// Wall time of the run's earlier parts (a resume).
    wall_before: f64,
    /// The summary's events already handed to the outputs.
    events_written: usize,
    /// The key under which the preparation's end is stored, when it is to be.
    store_deposit: Option<String>,
}

/// Runs the scenario, writing its outputs into `dir` (checkpoints in `dir/checkpoints`:
/// one per finished stage, `<stage>.ckpt`, and `latest.ckpt`); `progress` is called every
/// probe interval and at stage changes.
pub fn run(
    s: &Scenario,
    dir: &Path,
    opts: &RunOptions,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Summary, RunError> {
    let ck = dir.join("checkpoints");
    std::fs::create_dir_all(&ck).map_err(OutputError::io(&ck))?;
    let wall = Instant::now();
    let start = start_state(s, opts, dir)?;
    let st = &start.st;
    // On a resume (or a start from another run's saved stage) the earlier particle frames and
    // poses come from that run's trajectory, finished or partial, read before it is replaced.
    let earlier = match &opts.from {
        Some(ck) => {
            let cutoff = log_time(s.scaling.time_to_prototype(st.model_time()));
            output::mcap::earlier_frames(ck, cutoff)
        }
        None => Vec::new(),
    };
    let submitted = match &opts.submitted {
        Some(b) => b.clone(),
        None => serde_json::to_vec_pretty(&s.spec).expect("a scenario always serialises"),
    };
    let build = output::mcap::BuildInfo {
        threads: opts.threads.max(1),
    };
    let files = output::open(dir, s, &submitted, &build, earlier, opts.writer_delay)?;
    let mut sinks: Vec<Box<dyn FrameSink>> = vec![Box::new(files)];
    if let Some(tap) = &opts.live {
        sinks.push(Box::new(LiveSink(tap.clone())));
    }
    let mut out = FanOut(sinks);
    run_state(s, dir, opts, start, &mut out, wall, progress)
}

/// Runs the scenario as [`run`] does, handing every output to `out` instead of the files and
/// the live tap (the checkpoints and `summary.json` still go into `dir`).
pub fn run_into(
    s: &Scenario,
    dir: &Path,
    opts: &RunOptions,
    out: &mut dyn FrameSink,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Summary, RunError> {
    let ck = dir.join("checkpoints");
    std::fs::create_dir_all(&ck).map_err(OutputError::io(&ck))?;
    let wall = Instant::now();
    let start = start_state(s, opts, dir)?;
    run_state(s, dir, opts, start, out, wall, progress)
}

fn run_state(
    s: &Scenario,
    dir: &Path,
    opts: &RunOptions,
    start: Start,
    out: &mut dyn FrameSink,
    wall: Instant,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Summary, RunError> {
    let Start {
        mut st,
        notes,
        store_deposit,
    } = start;
    let mut runner = Runner {
        s,
        opts,
        dir,
        out,
        output_time: Duration::ZERO,
        last_checkpoint: Instant::now(),
        wall,
        wall_before: st.summary.wall_time_s,
        events_written: 0,
        store_deposit,
    };
    let at = s.scaling.time_to_prototype(st.model_time());
    for n in notes {
        runner.log(at, n)?;
    }
    if opts.from.is_none()
        && st.summary.deposit.as_ref().is_some_and(|d| d.reused)
        && let Phase::Dry(w) = &st.phase
    {
        // the prepared deposit, as the preparation's last frame showed it, and its stage's
        // checkpoint, as a run that prepared it has (for `--from`)
        runner.emit(|| Record::Particles(Arc::new(Particles::of(at, w, s.scaling.n))))?;
        runner.save(&mut st, Stage::PlaceStructure.name())?;
    }
    runner.run(st, progress)
}

/// The state a run starts from, the log lines that say where it came from, and the key under
/// which its preparation's end is to be stored (none when it starts from another run's state
/// or from a stored deposit, or when no deposits are kept).
struct Start {
    st: RunState,
    notes: Vec<String>,
    store_deposit: Option<String>,
}

/// A fresh state, or the stored deposit of its preparation when there is one to reuse.
fn fresh_state(s: &Scenario, opts: &RunOptions) -> Result<Start, RunError> {
    let specs = build::grains(s);
    let mut notes = Vec::new();
    let device = opts.device_identity()?;
    let key = opts
        .deposits
        .as_ref()
        .and_then(|_| deposit::key_on(s, device.as_deref()));
    if let (Some(d), Some(key)) = (&opts.deposits, &key) {
        // a run asked to stop inside the preparation prepares
        if d.reuse && opts.stop_after.is_none_or(|t| t > Stage::PlaceStructure) {
            match deposit::load(&d.dir, key, specs.len()) {
                Ok(Some(mut st)) => {
                    let prepared = st.summary.wall_time_s;
                    st.summary.scenario = s.spec.name.clone();
                    st.summary.failure_criteria = Some(s.spec.failure.clone());
                    st.summary.wall_time_s = 0.0;
                    st.summary.deposit = Some(DepositUse {
                        key: key.clone(),
                        reused: true,
                        preparation_wall_s: prepared,
                    });
                    notes.push(format!(
                        "stages settle_1g to place_structure: started from the prepared \
                         deposit {key} ({}), whose preparation took {prepared:.1} s",
                        deposit::path(&d.dir, key).display()
                    ));
                    return Ok(Start {
                        st,
                        notes,
                        store_deposit: None,
                    });
                }
                Ok(None) => {}
                Err(e) => notes.push(format!(
                    "stage settle_1g: the prepared deposit {} is not used ({}): preparing it \
                     again",
                    deposit::path(&d.dir, key).display(),
                    e.describe()
                )),
            }
        }
    } else if opts.deposits.is_some() {
        notes.push(
            "stage settle_1g: this build's identity is unknown (its executable cannot be \
             read): deposits are neither reused nor stored"
                .into(),
        );
    }
    let g = crate::constants::STANDARD_GRAVITY;
    let mut world = build::builder(s, &specs, g, s.spec.stages.settle_damping)?.build()?;
    if let Some(dt) = preparation_dt(s, &world) {
        world.set_dt(dt)?;
    }
    Ok(Start {
        st: RunState::start(s, specs, world),
        notes,
        store_deposit: key,
    })
}

/// The DEM step of the dry settling stages of `s` in world `w` (s), when the scenario gives
/// them their own fraction of the stability limit.
fn preparation_dt(s: &Scenario, w: &crate::physics::world::World) -> Option<f64> {
    s.spec
        .stages
        .settle_step_fraction
        .map(|f| f * w.stability_limit())
}

/// The state a run starts from: a checkpoint's (with the scenario's steps) or a fresh one. A
/// checkpoint in this run's own folder is a resume and must be of this scenario (its header's
/// identity); one from elsewhere (`--from`) may be of another scenario with the same grains.
fn start_state(s: &Scenario, opts: &RunOptions, dir: &Path) -> Result<Start, RunError> {
    match &opts.from {
        Some(p) => {
            let own = match (
                p.parent().map(std::fs::canonicalize),
                std::fs::canonicalize(dir.join("checkpoints")),
            ) {
                (Some(Ok(a)), Ok(b)) => a == b,
                _ => false,
            };
            let label = checkpoint::label(p)?;
            if own && label != s.identity() {
                return Err(RunError::Setup(format!(
                    "{} was saved by a run of another scenario (identity {label:016x}, this \
                     scenario's {:016x}): a resume continues the same scenario; to start this \
                     scenario from that run's state, copy the checkpoint out of the folder and \
                     give it with --from",
                    p.display(),
                    s.identity()
                )));
            }
            let mut st: RunState = checkpoint::load(p)?;
            let n = build::grains(s).len();
            if st.specs.len() != n {
                return Err(RunError::Setup(format!(
                    "{} holds {} grains, the scenario makes {n}: not a checkpoint of this scenario",
                    p.display(),
                    st.specs.len(),
                )));
            }
            st.apply_steps(s)
                .map_err(|e| RunError::Setup(format!("starting from {}: {e}", p.display())))?;
            // a resume of a run that prepares its own deposit still stores it
            let device = opts.device_identity()?;
            let store_deposit = match &opts.deposits {
                Some(_) if own && st.summary.deposit.is_none() => {
                    deposit::key_on(s, device.as_deref())
                }
                _ => None,
            };
            Ok(Start {
                st,
                notes: Vec::new(),
                store_deposit,
            })
        }
        None => fresh_state(s, opts),
    }
}

impl Runner<'_> {
    /// Hands the record `make` makes (if any) to the outputs, timing both.
    fn emit<R: Into<Option<Record>>>(&mut self, make: impl FnOnce() -> R) -> Result<(), RunError> {
        let t = Instant::now();
        let r = match make().into() {
            Some(r) => self.out.write(&r),
            None => Ok(()),
        };
        self.output_time += t.elapsed();
        Ok(r?)
    }

    /// A log line at prototype time `time_s`.
    fn log(&mut self, time_s: f64, text: String) -> Result<(), RunError> {
        self.emit(|| Record::Log { time_s, text })
    }

    /// Saves `checkpoints/<name>.ckpt`, with the wall time so far.
    fn save(&self, st: &mut RunState, name: &str) -> Result<(), RunError> {
        st.summary.wall_time_s = self.wall_before + self.wall.elapsed().as_secs_f64();
        if !self.dir.is_dir() {
            return Err(OutputError::FolderGone {
                path: self.dir.to_path_buf(),
            }
            .into());
        }
        let path = self.dir.join("checkpoints").join(format!("{name}.ckpt"));
        Ok(checkpoint::save_labelled(&path, st, self.s.identity())?)
    }

    /// Closes the outputs of a run stopped on request (abandoning them when the stop says
    /// so) and returns the stop.
    fn stopped(&mut self, stage: Stage, model_time_s: f64) -> RunError {
        if self.opts.stop.abandons() {
            self.out.abandon();
        } else if let Err(e) = self.out.finish() {
            return e.into();
        }
        Stopped {
            stage,
            model_time_s,
        }
        .into()
    }

    /// The settling parameters of `stage`.
    fn settling(&self, stage: Stage, offset: f64) -> Settling<'_> {
        let m = &self.s.model;
        Settling {
            v: self.s.spec.stages.settle_velocity_m_s,
            force_ratio: match stage {
                Stage::Seepage | Stage::Rise => None,
                _ => self.s.spec.stages.settle_force_ratio,
            },
            t_max: m.settle_max_time_s,
            check: self.check(),
            stage,
            offset,
            stop: &self.opts.stop,
        }
    }

    /// Model seconds between two settling checks: the probe interval, at least 100 steps.
    fn check(&self) -> f64 {
        self.s.model.probe_interval_s.max(100.0 * self.s.dem_dt_s)
    }

    fn run(
        &mut self,
        mut st: RunState,
        progress: &mut dyn FnMut(&Progress),
    ) -> Result<Summary, RunError> {
        self.replay(&st)?;
        self.events_written = st.summary.events.len();
        let mut stage_start = Instant::now();
        while let Some(stage) = st.stage {
            progress(&Progress {
                stage,
                model_time_s: st.model_time(),
                upstream_level_m: None,
                rise_fraction: 0.0,
                stage_fraction: 0.0,
                mean_speed_m_s: None,
            });
            let flow = match stage {
                Stage::Settle1g | Stage::SettleNg => self.settle_stage(&mut st, stage, progress)?,
                Stage::PlaceStructure => self.place_stage(&mut st, progress)?,
                Stage::Seepage | Stage::Rise => {
                    if let Phase::Dry(_) = &st.phase {
                        match self.water_in(&mut st, stage, progress)? {
                            // a dry scenario ends here
                            None => {
                                st.stage = None;
                                break;
                            }
                            Some(Flow::Stopped) => {
                                // nothing to save mid-way: a resume starts from the last
                                // stage end
                                return Err(self.stopped(stage, st.model_time()));
                            }
                            Some(_) => {}
                        }
                    }
                    let flow = self.wet_stage(&mut st, stage, progress)?;
                    if flow == Flow::Stopped && !self.opts.stop.abandons() {
                        // the wet stages resume exactly from here; a settling stage resumes
                        // from its last checkpoint (a stage end's, or one saved inside
                        // settle_1g or settle_ng)
                        self.save(&mut st, LATEST)?;
                    }
                    flow
                }
            };
            if flow == Flow::Stopped {
                let t = st.model_time();
                if !self.opts.stop.abandons() {
                    let at = self.s.scaling.time_to_prototype(t);
                    self.log(at, format!("stopped on request in stage {stage}"))?;
                }
                return Err(self.stopped(stage, t));
            }
            self.end_stage(&mut st, stage, &mut stage_start)?;
            if self.opts.stop_after == Some(stage) {
                break;
            }
        }
        self.finish(st)
    }

    /// On a resume the files are rewritten from the kept samples and events (the trajectory
    /// copies the earlier frames itself).
    fn replay(&mut self, st: &RunState) -> Result<(), RunError> {
        let mut events = st.summary.events.iter().peekable();
        for p in &st.samples {
            while let Some(e) = events.next_if(|e| e.time_s <= p.time_s) {
                self.emit(|| Record::Event(e.clone()))?;
            }
            self.emit(|| Record::Probe(p.clone()))?;
        }
        for e in events {
            self.emit(|| Record::Event(e.clone()))?;
        }
        Ok(())
    }

    /// A dry settling stage, from its start or from where a checkpoint inside it was saved.
    fn settle_stage(
        &mut self,
        st: &mut RunState,
        stage: Stage,
        progress: &mut dyn FnMut(&Progress),
    ) -> Result<Flow, RunError> {
        let Phase::Dry(w) = &mut st.phase else {
            return Err(self.cannot_follow(stage));
        };
        if stage == Stage::SettleNg {
            w.set_gravity([0.0, 0.0, -self.s.model.gravity]);
        }
        if self.s.spec.soil.frozen {
            return Ok(Flow::Done);
        }
        let t0 = *st.settle_from.get_or_insert(w.time());
        let mut device = match self.opts.backend {
            crate::gpu::Backend::Cpu => None,
            crate::gpu::Backend::Gpu => Some(crate::gpu::GpuWorld::new(w)?),
        };
        if let Some(d) = &device {
            let a = d.adapter();
            let at = self.s.scaling.time_to_prototype(st.time_offset + w.time());
            let text = format!(
                "stage {stage}: on the GPU, {} ({}, {}, {}), {} list slots a grain",
                a.name,
                a.backend,
                a.device_type,
                a.driver,
                d.capacity()
            );
            self.log(at, text)?;
        }
        loop {
            let Phase::Dry(w) = &mut st.phase else {
                unreachable!()
            };
            let how = self.settling(stage, st.time_offset);
            let pause = Some((self.opts.checkpoint_interval_s, self.last_checkpoint));
            let flow = settle(w, &how, t0, progress, pause, device.as_mut())?;
            if flow != Flow::Paused {
                if flow == Flow::Done {
                    st.settle_from = None;
                }
                return Ok(flow);
            }
            if !self.opts.stop.abandons() {
                self.save(st, LATEST)?;
            }
            self.last_checkpoint = Instant::now();
        }
    }

    fn cannot_follow(&self, stage: Stage) -> RunError {
        RunError::Setup(format!("stage {stage} cannot follow the saved state"))
    }

    /// Places the structures on the deposit, seats them and lets the whole settle.
    fn place_stage(
        &mut self,
        st: &mut RunState,
        progress: &mut dyn FnMut(&Progress),
    ) -> Result<Flow, RunError> {
        let s = self.s;
        let Phase::Dry(w) = &mut st.phase else {
            return Err(self.cannot_follow(Stage::PlaceStructure));
        };
        if s.spec.structures.is_empty() {
            // the run's own step from here on
            w.set_dt(s.dem_dt_s)?;
            return Ok(Flow::Done);
        }
        st.time_offset += w.time();
        st.steps_offset += w.steps();
        let (mut nw, mut placed) = place_structures(s, w, &st.specs)?;
        if let Some(dt) = preparation_dt(s, &nw) {
            nw.set_dt(dt)?;
        }
        st.ground = s.scaling.length_to_model(placed[0].ground_level_m);
        let z_placed: Vec<f64> = nw.clumps.iter().map(|c| c.pos[2]).collect();
        if let Some(c) = nw.clumps.first() {
            st.built = c.orientation;
        }
        // no checkpoint inside: a resume places the structure again
        let ramp = (WET_IN_CHECKS * self.check()).min(0.5 * s.model.settle_max_time_s);
        let mut device = match self.opts.backend {
            crate::gpu::Backend::Cpu => None,
            crate::gpu::Backend::Gpu => match crate::gpu::GpuWorld::new(&nw) {
                Ok(d) => Some(d),
                // a world the device does not run (more grains than a dispatch reaches) is
                // seated on the CPU
                Err(crate::gpu::GpuError::Unsupported(why)) => {
                    let at = s.scaling.time_to_prototype(st.time_offset + nw.time());
                    self.log(at, format!("stage place_structure: on the CPU ({why})"))?;
                    None
                }
                Err(e) => return Err(e.into()),
            },
        };
        if let Some(d) = &device {
            let at = s.scaling.time_to_prototype(st.time_offset + nw.time());
            let a = d.adapter();
            let text = format!(
                "stage place_structure: on the GPU, {} ({})",
                a.name, a.driver
            );
            self.log(at, text)?;
        }
        let mut flow = match device.as_mut() {
            Some(d) => seat_on(&mut nw, d, ramp, &self.opts.stop)?,
            None => seat(&mut nw, ramp, &self.opts.stop)?,
        };
        if flow != Flow::Stopped {
            let t0 = nw.time();
            let how = self.settling(Stage::PlaceStructure, st.time_offset);
            flow = settle(&mut nw, &how, t0, progress, None, device.as_mut())?;
        }
        nw.set_dt(s.dem_dt_s)?;
        st.summary.packing = Some(packing::measure(s, &nw, st.ground));
        if let Some(c) = nw.clumps.first() {
            st.pose0 = (c.pos, c.orientation);
        }
        for ((p, c), z0) in placed.iter_mut().zip(&nw.clumps).zip(z_placed) {
            p.base_seated_m += s.scaling.length_to_prototype(c.pos[2] - z0);
        }
        let at = s.scaling.time_to_prototype(st.time_offset + nw.time());
        for (i, p) in placed.iter().enumerate() {
            self.log(
                at,
                format!(
                    "stage place_structure: structure {i}: ground {:.3} m, base placed at \
                     {:.3} m, seated at {:.3} m; {} grains overlapped it at placement (largest \
                     {:.2} % of a radius)",
                    p.ground_level_m,
                    p.base_placed_m,
                    p.base_seated_m,
                    p.overlapping_grains,
                    100.0 * p.largest_overlap_of_radius
                ),
            )?;
        }
        st.summary.ground_level_m = placed.first().map(|p| p.ground_level_m);
        st.summary.placement = placed;
        st.phase = Phase::Dry(Box::new(nw));
        Ok(flow)
    }

    /// The device a coupled stage's grains step on ([`device`]): none on the CPU backend, or
    /// where the device does not run the world (more grains than a dispatch reaches; logged
    /// with the reason); the adapter is logged. `offset`: the model time before this world's.
    fn coupled_device(
        &mut self,
        stage: Stage,
        cw: &CoupledWorld,
        offset: f64,
    ) -> Result<Option<device::OnDevice>, RunError> {
        if self.opts.backend == crate::gpu::Backend::Cpu {
            return Ok(None);
        }
        let at = self.s.scaling.time_to_prototype(offset + cw.time());
        match device::OnDevice::new(cw, self.opts.exchange) {
            Ok(d) => {
                let a = d.gpu().adapter();
                let what = match d.exchange() {
                    crate::gpu::Exchange::Motion => {
                        "the fluid's forces down and the grains' motion back"
                    }
                    crate::gpu::Exchange::Cells => {
                        "the cells' sums back and their fields down, the averaging and the \
                         grains' forces on the device"
                    }
                };
                let text = format!(
                    "stage {stage}: on the GPU, {} ({}), the fluid on the CPU: {what} at every \
                     fluid step",
                    a.name, a.driver
                );
                self.log(at, text)?;
                Ok(Some(d))
            }
            Err(crate::gpu::GpuError::Unsupported(why)) => {
                self.log(at, format!("stage {stage}: on the CPU ({why})"))?;
                Ok(None)
            }
            Err(e) => Err(e.into()),
        }
    }

    /// A coupled stage's device figures at its end: its fluid steps, the substeps' and the
    /// hand-over's wall time, the bytes a fluid step moves, and any list overflow.
    fn log_device(
        &mut self,
        stage: Stage,
        d: &device::OnDevice,
        cw: &CoupledWorld,
        offset: f64,
    ) -> Result<(), RunError> {
        let at = self.s.scaling.time_to_prototype(offset + cw.time());
        let bytes = match d.exchange() {
            crate::gpu::Exchange::Motion => d.gpu().handover_bytes(),
            crate::gpu::Exchange::Cells => d
                .gpu()
                .cells_handover_bytes(cw.fluid.grid().cells(), cw.fluid.patches().len()),
        };
        let mut text = format!(
            "stage {stage}: {} fluid steps with the grains on the GPU: substeps {:.2} s, \
             hand-over {:.2} s ({:.2} MB a fluid step)",
            d.fluid_steps,
            d.device.as_secs_f64(),
            d.handover.as_secs_f64(),
            bytes as f64 / 1e6
        );
        if let Some(most) = d.overflows.iter().max() {
            text += &format!(
                "; a neighbour list overflowed {} time(s) (at most {most} neighbours): the \
                 device world was made again with room, the overflowing step missing those \
                 contacts",
                d.overflows.len()
            );
        }
        self.log(at, text)
    }

    /// Brings the pore water into the dry world: the coupled world is made, the water's load
    /// ramped in and the whole settled submerged; the structure's reference pose becomes
    /// the submerged equilibrium. `None` for a dry scenario.
    fn water_in(
        &mut self,
        st: &mut RunState,
        stage: Stage,
        progress: &mut dyn FnMut(&Progress),
    ) -> Result<Option<Flow>, RunError> {
        let s = self.s;
        let Some(fluid) = build::fluid(s, s.model.gravity)? else {
            return Ok(None);
        };
        let Phase::Dry(w) = std::mem::replace(&mut st.phase, Phase::Moving) else {
            unreachable!("called on a dry world")
        };
        let mut cw = CoupledWorld::new(*w, fluid, s.spec.dem.fluid_substeps)?;
        if !s.spec.soil.frozen {
            let mut device = self.coupled_device(stage, &cw, st.time_offset)?;
            let how = self.settling(stage, st.time_offset);
            let flow = wet_in(&mut cw, &how, progress, device.as_mut())?;
            if let Some(d) = device.as_mut() {
                d.hand_back(&mut cw)?;
                self.log_device(stage, d, &cw, st.time_offset)?;
            }
            if flow == Flow::Stopped {
                st.phase = Phase::Wet(Box::new(cw));
                return Ok(Some(Flow::Stopped));
            }
        }
        // settlements are measured from the submerged equilibrium, as the paper's (its
        // deposit settles submerged before the flow starts): what the water's arrival moved
        // the structure is reported on its own
        if let Some(c) = cw.dem.clumps.first() {
            st.summary.wetting_settlement_m =
                Some(s.scaling.length_to_prototype(st.pose0.0.z - c.pos.z));
            st.summary.wetting_tilt_deg =
                Some((c.orientation * st.pose0.1.inverse()).angle().to_degrees());
            st.pose0 = (c.pos, c.orientation);
        }
        cw.dem.set_local_damping(0.0);
        cw.set_load_scale(1.0);
        st.seepage_end = Some(cw.time() + s.model.seepage_time_s);
        // the first sample after the first fluid step (before it the pressure field is unset)
        st.next_probe = cw.time() + 0.5 * cw.fluid_dt();
        st.next_frame = st.next_probe;
        st.phase = Phase::Wet(Box::new(cw));
        Ok(Some(Flow::Done))
    }

    /// A stage's end: its wall time and event, a particle frame (and fluid section), the
    /// pending events, a log line, the stage's checkpoint and the next stage.
    fn end_stage(
        &mut self,
        st: &mut RunState,
        stage: Stage,
        stage_start: &mut Instant,
    ) -> Result<(), RunError> {
        let s = self.s;
        let t_end = st.model_time();
        let at = s.scaling.time_to_prototype(t_end);
        let n = s.scaling.n;
        st.summary.stages.push(StageTime {
            stage,
            wall_s: stage_start.elapsed().as_secs_f64(),
            model_time_end_s: t_end,
        });
        st.summary.events.push(Event {
            kind: summary::stage_end(stage),
            time_s: at,
            head_m: None,
        });
        *stage_start = Instant::now();
        match &st.phase {
            Phase::Dry(w) => self.emit(|| Record::Particles(Arc::new(Particles::of(at, w, n))))?,
            Phase::Wet(c) => {
                self.emit(|| Record::Particles(Arc::new(Particles::of(at, &c.dem, n))))?;
                self.emit(|| Record::Fluid(Arc::new(FluidSection::of(at, c, n))))?;
            }
            Phase::Moving => {}
        }
        self.emit_events(st)?;
        let wall_s = st.summary.stages.last().map_or(0.0, |x| x.wall_s);
        self.log(
            at,
            format!("stage {stage} ended at {at:.3} s prototype after {wall_s:.1} s of wall time"),
        )?;
        self.emit(|| Record::Flush)?;
        st.stage = if st.failed { None } else { stage.next() };
        st.summary.wall_time_s = self.wall_before + self.wall.elapsed().as_secs_f64();
        if stage == Stage::PlaceStructure
            && let (Some(key), Some(d)) = (self.store_deposit.take(), &self.opts.deposits)
        {
            st.summary.deposit = Some(DepositUse {
                key: key.clone(),
                reused: false,
                preparation_wall_s: st.summary.wall_time_s,
            });
            match deposit::store(&d.dir, &key, st) {
                Ok(p) => self.log(
                    at,
                    format!(
                        "stage place_structure: stored the prepared deposit {}",
                        p.display()
                    ),
                )?,
                Err(e) => self.log(
                    at,
                    format!("stage place_structure: the prepared deposit was not stored: {e}"),
                )?,
            }
        }
        if !self.opts.stop.abandons() {
            self.save(st, stage.name())?;
            self.save(st, LATEST)?;
            self.last_checkpoint = Instant::now();
        }
        Ok(())
    }

    /// Hands the events not yet handed to the outputs (as they happen: a live stream sees
    /// each before the next probe sample).
    pub(super) fn emit_events(&mut self, st: &RunState) -> Result<(), RunError> {
        for e in &st.summary.events[self.events_written..] {
            self.emit(|| Record::Event(e.clone()))?;
        }
        self.events_written = st.summary.events.len();
        Ok(())
    }

    /// The final figures, the outputs closed and `summary.json` written.
    fn finish(&mut self, st: RunState) -> Result<Summary, RunError> {
        let mut summary = st.summary.clone();
        if let Some((fs, h, dh)) = st.min_fs {
            summary.min_safety_factor = Some(fs);
            summary.min_safety_factor_head_m = Some(h);
            summary.min_safety_factor_head_difference_m = Some(dh);
        }
        if !self.s.spec.structures.is_empty()
            && let Some(last) = st.samples.last()
        {
            summary.final_settlement_m = Some(last.settlement_m);
            summary.final_tilt_deg = Some(last.tilt_deg);
            summary.final_absolute_tilt_deg = Some(last.absolute_tilt_deg);
        }
        let boxes = self
            .s
            .spec
            .structures
            .iter()
            .any(|s| s.representation == crate::scenario::spec::Representation::Box);
        if let Some(w) = st.phase.dem().filter(|_| boxes) {
            summary.grains_inside_structures = Some(w.grains_inside_bodies());
        }
        let (steps, time, fluid_steps, hash) = match &st.phase {
            Phase::Dry(w) => (w.steps(), w.time(), 0, w.state_hash()),
            Phase::Wet(c) => {
                summary.wet_split_s = summary::WetSplit {
                    dem_s: c.counters.dem_time.as_secs_f64(),
                    fluid_s: c.counters.fluid_time.as_secs_f64(),
                    coupling_s: c.counters.coupling_time.as_secs_f64(),
                };
                summary.max_fluid_courant =
                    (c.counters.fluid_steps > 0).then_some(c.counters.max_courant);
                (
                    c.dem.steps(),
                    c.time(),
                    c.counters.fluid_steps,
                    c.dem.state_hash(),
                )
            }
            Phase::Moving => unreachable!("the world is moved back at once"),
        };
        summary.dem_steps = st.steps_offset + steps;
        summary.fluid_steps = fluid_steps;
        summary.model_time_s = st.time_offset + time;
        summary.final_state_hash = format!("{hash:016x}");
        summary.completed = st.stage.is_none();
        summary.wall_time_s = self.wall_before + self.wall.elapsed().as_secs_f64();
        self.emit_events(&st)?;
        summary.output_s = self.output_time.as_secs_f64();
        self.out.finish()?;
        let path = self.dir.join("summary.json");
        let text = serde_json::to_vec_pretty(&summary).expect("a summary always serialises");
        std::fs::write(&path, text).map_err(OutputError::io(&path))?;
        Ok(summary)
    }
}
