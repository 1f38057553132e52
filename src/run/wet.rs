//! The wet stages: seepage and the rise. Each fluid step sets the levels, and every probe
//! interval the runner samples the probes, watches for the first settlement, failure and
//! the ground nearing the grid's top, and hands the samples, the structure's pose and (at the
//! particle interval) the grains and the fluid to the outputs.

use std::sync::Arc;
use std::time::Instant;

use super::control::{Flow, Progress};
use super::device::OnDevice;
use super::error::{OutputError, RunError};
use super::measure::{Sampling, probe};
use super::sink::{FluidSection, Particles, Record, StructurePose};
use super::stage::Stage;
use super::state::{Phase, RunState};
use super::summary::{self, Event};
use super::{LATEST, Runner};
use crate::scenario::schedule::Level;

impl Runner<'_> {
    /// Runs the seepage or rise stage of a wet run until its end or a stop request, saving
    /// `latest.ckpt` at the wall-time interval.
    pub(super) fn wet_stage(
        &mut self,
        st: &mut RunState,
        stage: Stage,
        progress: &mut dyn FnMut(&Progress),
    ) -> Result<Flow, RunError> {
        let Phase::Wet(cw) = &st.phase else {
            return Err(RunError::Setup(format!(
                "the {stage} stage needs the water"
            )));
        };
        let mut device = self.coupled_device(stage, cw, st.time_offset)?;
        let flow = self.wet_loop(st, stage, progress, device.as_mut())?;
        if let (Some(d), Phase::Wet(cw)) = (device.as_mut(), &mut st.phase) {
            d.hand_back(cw)?;
            self.log_device(stage, d, cw, st.time_offset)?;
        }
        Ok(flow)
    }

    /// The wet stage's steps, samples and checkpoints (the grains on `device` when given).
    fn wet_loop(
        &mut self,
        st: &mut RunState,
        stage: Stage,
        progress: &mut dyn FnMut(&Progress),
        mut device: Option<&mut OnDevice>,
    ) -> Result<Flow, RunError> {
        let s = self.s;
        let m = &s.model;
        let seepage_end = st.seepage_end.unwrap_or(0.0);
        loop {
            let Phase::Wet(cw) = &mut st.phase else {
                return Err(RunError::Setup(format!(
                    "the {stage} stage needs the water"
                )));
            };
            let now = cw.time();
            if stage == Stage::Seepage && now >= seepage_end {
                st.rise_start = Some(now);
                st.summary.initial_critical_gradient_toe =
                    st.samples.last().map(|p| p.critical_gradient_toe);
                return Ok(Flow::Done);
            }
            let t_rise = st.rise_start.map_or(0.0, |t0| now - t0);
            let (levels, all_max) = levels_at(s, stage, t_rise);
            for (k, h) in levels.iter().enumerate() {
                if k < cw.fluid.levels().len() {
                    cw.fluid.set_level(k, h.model_m);
                }
            }
            if now >= st.next_probe - 1e-12 {
                st.next_probe += m.probe_interval_s;
                if let (Some(d), Phase::Wet(cw)) = (device.as_mut(), &mut st.phase) {
                    d.sync(cw)?;
                }
                self.sample(st, stage, &levels, t_rise, progress)?;
                if st.failed || (stage == Stage::Rise && all_max) {
                    return Ok(Flow::Done);
                }
                let interval = self.opts.checkpoint_interval_s;
                if interval > 0.0
                    && !self.opts.stop.abandons()
                    && self.last_checkpoint.elapsed().as_secs_f64() >= interval
                {
                    self.last_checkpoint = Instant::now();
                    if let (Some(d), Phase::Wet(cw)) = (device.as_mut(), &mut st.phase) {
                        d.hand_back(cw)?;
                    }
                    self.save(st, LATEST)?;
                }
            }
            if self.opts.stop.requested() {
                return Ok(Flow::Stopped);
            }
            let Phase::Wet(cw) = &mut st.phase else {
                unreachable!()
            };
            match device.as_mut() {
                Some(d) => d.step(cw)?,
                None => {
                    cw.step()?;
                }
            }
        }
    }

    /// One probe sample at the world's time: measured, watched for the rise's events and the
    /// ground nearing the grid's top, handed to the outputs with the structure's pose (and, at
    /// the particle interval, the grains and the fluid), reported as progress and kept.
    fn sample(
        &mut self,
        st: &mut RunState,
        stage: Stage,
        levels: &[Level],
        t_rise: f64,
        progress: &mut dyn FnMut(&Progress),
    ) -> Result<(), RunError> {
        let s = self.s;
        let m = &s.model;
        let Phase::Wet(cw) = &st.phase else {
            unreachable!("sampled in a wet stage")
        };
        let now = cw.time();
        let up = m.upstream.map(|k| levels[k].prototype_m);
        let t_sample = Instant::now();
        let p = probe(
            cw,
            &Sampling {
                s,
                stage,
                time_s: s.scaling.time_to_prototype(now + st.time_offset),
                up,
                down: m.downstream.map(|k| levels[k].prototype_m),
                ground: st.ground,
                pose0: st.pose0,
                built: st.built,
            },
        );
        st.summary.sampling_s += t_sample.elapsed().as_secs_f64();
        // what the outputs need of the world, taken before the state changes
        let t_out = Instant::now();
        let n = s.scaling.n;
        let pose = StructurePose::of(p.time_s, cw, n);
        let frame = (now >= st.next_frame - 1e-12).then(|| {
            (
                Arc::new(Particles::of(p.time_s, &cw.dem, n)),
                Arc::new(FluidSection::of(p.time_s, cw, n)),
            )
        });
        let g = cw.fluid.grid();
        let grid_top = (g.hi()[2], g.cell[2]);
        self.output_time += t_out.elapsed();
        if stage == Stage::Rise {
            watch_rise(s, st, &p);
        }
        self.watch_ground(st, grid_top, &p)?;
        // the files are open, so a deleted folder would not show in their writes
        if !self.dir.is_dir() {
            return Err(OutputError::FolderGone {
                path: self.dir.to_path_buf(),
            }
            .into());
        }
        // the sample's events first, as a resume's replay orders them
        self.emit_events(st)?;
        self.emit(|| Record::Probe(p.clone()))?;
        self.emit(|| pose.map(Record::Structure))?;
        if let Some((grains, fluid)) = frame {
            st.next_frame += m.particles_interval_s;
            self.emit(|| Record::Particles(grains))?;
            self.emit(|| Record::Fluid(fluid))?;
        }
        let rise_total = m.rise_duration_s;
        progress(&Progress {
            stage,
            model_time_s: now + st.time_offset,
            upstream_level_m: up,
            rise_fraction: if rise_total > 0.0 && stage == Stage::Rise {
                (s.scaling.time_to_prototype(t_rise) / rise_total).min(1.0)
            } else {
                0.0
            },
            stage_fraction: 0.0,
            mean_speed_m_s: None,
        });
        st.samples.push(p);
        Ok(())
    }

    /// The ground within a cell of the grid's top: grains heaved further leave the grid (and
    /// the coupling; see `physics::coupling`). Logged once, with an event.
    /// `grid_top`: the fluid grid's top and its cells' height (model m).
    fn watch_ground(
        &mut self,
        st: &mut RunState,
        (top, dz): (f64, f64),
        p: &super::probes::ProbeSample,
    ) -> Result<(), RunError> {
        let s = self.s;
        let to_proto = |x: f64| s.scaling.length_to_prototype(x);
        let near_top = to_proto(top - dz);
        let seen = st
            .summary
            .events
            .iter()
            .any(|e| e.kind == summary::GROUND_NEAR_GRID_TOP);
        if p.highest_ground_m > near_top && !seen {
            st.summary.events.push(Event {
                kind: summary::GROUND_NEAR_GRID_TOP.into(),
                time_s: p.time_s,
                head_m: (!s.spec.structures.is_empty()).then_some(p.head_m),
            });
            self.log(
                p.time_s,
                format!(
                    "stage {}: warning: the ground beside the structure stands at {:.3} m, \
                     within a cell ({:.3} m) of the fluid grid's top at {:.3} m; grains above \
                     the top feel buoyancy only",
                    p.stage,
                    p.highest_ground_m,
                    to_proto(dz),
                    to_proto(top)
                ),
            )?;
        }
        Ok(())
    }
}

/// The water levels `t_rise` model seconds into the rise (their initial heights before it,
/// and for the levels that do not vary), and whether every varying level is at its end.
fn levels_at(s: &crate::scenario::Scenario, stage: Stage, t_rise: f64) -> (Vec<Level>, bool) {
    let mut all_max = true;
    let levels = s
        .model
        .levels
        .iter()
        .map(|w| {
            if w.varies() && stage == Stage::Rise {
                let l = w.during_rise(t_rise);
                all_max &= l.at_end;
                l
            } else {
                w.initial()
            }
        })
        .collect();
    (levels, all_max)
}

/// The rise's figures from one sample: the smallest safety factor, the first significant
/// settlement and complete failure (each once, with its event).
fn watch_rise(s: &crate::scenario::Scenario, st: &mut RunState, p: &super::probes::ProbeSample) {
    let failure = &s.spec.failure;
    let structure = !s.spec.structures.is_empty();
    if let Some(fs) = p.safety_factor
        && st.min_fs.is_none_or(|(m, _, _)| fs < m)
    {
        st.min_fs = Some((fs, p.head_m, p.head_difference_m));
    }
    if structure && !st.first_settlement && p.settlement_m >= failure.first_settlement_m {
        st.first_settlement = true;
        st.summary.first_settlement_head_m = Some(p.head_m);
        st.summary.first_settlement_head_difference_m = Some(p.head_difference_m);
        st.summary.safety_factor_at_first_settlement = p.safety_factor;
        st.summary.events.push(Event {
            kind: summary::FIRST_SETTLEMENT.into(),
            time_s: p.time_s,
            head_m: Some(p.head_m),
        });
    }
    if structure
        && (p.settlement_m >= failure.failure_settlement_m
            || p.tilt_deg >= failure.failure_tilt_deg)
    {
        st.failed = true;
        st.summary.failure_head_m = Some(p.head_m);
        st.summary.failure_head_difference_m = Some(p.head_difference_m);
        st.summary.events.push(Event {
            kind: summary::FAILURE.into(),
            time_s: p.time_s,
            head_m: Some(p.head_m),
        });
    }
}
