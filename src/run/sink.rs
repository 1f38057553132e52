//! Where a run's output goes. The runner hands every output as a [`Record`] to one
//! `&mut dyn` [`FrameSink`] and knows no format: the probe table (`output::csv`), the
//! trajectory (`output::mcap`, behind the writer thread of `output::writer`), the live feed
//! ([`LiveSink`]) and, in tests, a [`Recording`] are sinks, and [`FanOut`] hands a record to
//! several.
//!
//! Records carry prototype units, taken from the world when the runner makes them
//! ([`Particles::of`], [`StructurePose::of`], [`FluidSection::of`]), so a sink never sees the
//! world itself and a record can cross to another thread.

use std::sync::Arc;

use nalgebra::Vector3;

use super::error::OutputError;
use super::frame::{Frame, ParticlesFrame};
use super::probes::ProbeSample;
use super::summary::Event;
use crate::physics::coupling::CoupledWorld;
use crate::physics::dem::particles::NO_CLUMP;
use crate::physics::world::World;

/// The spheres of a world at one time, prototype lengths.
#[derive(Clone, Debug, PartialEq)]
pub struct Particles {
    /// Prototype time (s).
    pub time_s: f64,
    /// Centre per sphere (prototype m).
    pub pos: Vec<[f64; 3]>,
    /// Radius per sphere (prototype m).
    pub radius: Vec<f64>,
    /// Speed per sphere (model m/s: velocities are not scaled).
    pub speed: Vec<f64>,
    /// Whether each sphere is a member of a structure.
    pub structure: Vec<bool>,
}

impl Particles {
    /// The spheres of `w` at prototype time `time_s`, lengths times the scale factor `n`, in
    /// storage order.
    pub fn of(time_s: f64, w: &World, n: f64) -> Self {
        let ps = &w.particles;
        let len = ps.len();
        let mut out = Particles {
            time_s,
            pos: Vec::with_capacity(len),
            radius: Vec::with_capacity(len),
            speed: Vec::with_capacity(len),
            structure: Vec::with_capacity(len),
        };
        for k in 0..len {
            let (s, v) = (ps.shape[k], ps.motion[k].vel);
            out.pos.push([s.pos[0] * n, s.pos[1] * n, s.pos[2] * n]);
            out.radius.push(s.radius * n);
            out.speed
                .push((v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt());
            out.structure.push(ps.clump[k] != NO_CLUMP);
        }
        out
    }
}

/// The first structure's pose and box, prototype lengths (also the live stream's `structure`
/// frame).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StructurePose {
    /// Prototype time (s).
    pub time_s: f64,
    /// Position of its reference point (prototype m).
    pub translation: Vector3<f64>,
    /// Orientation as a unit quaternion `[i, j, k, w]`.
    pub rotation: [f64; 4],
    /// Centre of its box in its own frame (prototype m).
    pub box_centre: Vector3<f64>,
    /// Size of its box (prototype m).
    pub box_size: Vector3<f64>,
}

impl StructurePose {
    /// The first structure of `cw` at prototype time `time_s`, `None` without one.
    pub fn of(time_s: f64, cw: &CoupledWorld, n: f64) -> Option<Self> {
        let c = cw.dem.clumps.first()?;
        let q = c.orientation.quaternion();
        let b = cw.body_boxes()[0];
        Some(StructurePose {
            time_s,
            translation: c.pos * n,
            rotation: [q.i, q.j, q.k, q.w],
            box_centre: (b.lo + b.hi) * 0.5 * n,
            box_size: (b.hi - b.lo) * n,
        })
    }
}

/// A vertical section (x–z) of the fluid through the middle of the width: per cell pore
/// pressure (kPa), hydraulic head (prototype m above the floor), porosity and superficial
/// velocity magnitude (m/s); NaN in cells under a structure (null in the live stream's `fluid`
/// frame).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FluidSection {
    /// Prototype time (s).
    pub time_s: f64,
    /// The section's lower corner (prototype m): the grid's `x` and `z` origin, `y` the
    /// middle of the row of cells it cuts.
    pub origin: [f64; 3],
    /// Cell size along x and z (prototype m).
    pub cell: [f64; 2],
    /// Cells along x (a row); the rows go up in z.
    pub columns: usize,
    /// `[pore pressure, head, porosity, speed]` per cell, row by row from the floor.
    #[serde(with = "cells_nan_as_null")]
    pub values: Vec<[f32; 4]>,
}

/// Cell values whose NaNs travel as JSON null.
mod cells_nan_as_null {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &[[f32; 4]], s: S) -> Result<S::Ok, S::Error> {
        let cells: Vec<[Option<f32>; 4]> = v
            .iter()
            .map(|c| c.map(|x| x.is_finite().then_some(x)))
            .collect();
        cells.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<[f32; 4]>, D::Error> {
        let cells = Vec::<[Option<f32>; 4]>::deserialize(d)?;
        Ok(cells
            .into_iter()
            .map(|c| c.map(|x| x.unwrap_or(f32::NAN)))
            .collect())
    }
}

impl FluidSection {
    /// The section of `cw`'s fluid at prototype time `time_s`.
    pub fn of(time_s: f64, cw: &CoupledWorld, n: f64) -> Self {
        let f = &cw.fluid;
        let g = *f.grid();
        let rho_g = f.params().density * f.gravity();
        let j = g.dims[1] / 2;
        let u = f.cell_velocity();
        let mut values = Vec::with_capacity(g.dims[0] * g.dims[2]);
        for k in 0..g.dims[2] {
            for i in 0..g.dims[0] {
                let c = g.index([i, j, k]);
                let z = g.centre([i, j, k])[2];
                let v = if f.active()[c] {
                    let q: f64 = (0..3).map(|a| (u[c][a] * f.porosity[c]).powi(2)).sum();
                    [
                        (f.pressure[c] - rho_g * z) / 1000.0,
                        f.pressure[c] / rho_g * n,
                        f.porosity[c],
                        q.sqrt(),
                    ]
                } else {
                    [f64::NAN; 4]
                };
                values.push(v.map(|x| x as f32));
            }
        }
        FluidSection {
            time_s,
            origin: [
                g.lo[0] * n,
                (g.lo[1] + (j as f64 + 0.5) * g.cell[1]) * n,
                g.lo[2] * n,
            ],
            cell: [g.cell[0] * n, g.cell[2] * n],
            columns: g.dims[0],
            values,
        }
    }
}

/// One output of a run.
#[derive(Clone, Debug, PartialEq)]
pub enum Record {
    /// A probe sample.
    Probe(ProbeSample),
    /// An event.
    Event(Event),
    /// A log line at a prototype time (s).
    Log {
        /// Prototype time (s).
        time_s: f64,
        /// The line.
        text: String,
    },
    /// The spheres.
    Particles(Arc<Particles>),
    /// The first structure's pose.
    Structure(StructurePose),
    /// A section of the fluid.
    Fluid(Arc<FluidSection>),
    /// A point to make what came before durable (a stage end).
    Flush,
}

/// A destination of a run's records.
pub trait FrameSink: Send {
    /// Takes one record.
    fn write(&mut self, r: &Record) -> Result<(), OutputError>;

    /// Completes the output (after the last record).
    fn finish(&mut self) -> Result<(), OutputError> {
        Ok(())
    }

    /// Lets go of the output without writing what is pending (another worker may own the
    /// run's folder by now); nothing is written after it.
    fn abandon(&mut self) {}
}

/// Hands each record to several sinks in turn; the first error stops the record there.
#[derive(Default)]
pub struct FanOut(pub Vec<Box<dyn FrameSink>>);

impl FrameSink for FanOut {
    fn write(&mut self, r: &Record) -> Result<(), OutputError> {
        self.0.iter_mut().try_for_each(|s| s.write(r))
    }

    fn finish(&mut self) -> Result<(), OutputError> {
        self.0.iter_mut().try_for_each(|s| s.finish())
    }

    fn abandon(&mut self) {
        self.0.iter_mut().for_each(|s| s.abandon());
    }
}

/// Keeps every record (for tests).
#[derive(Clone, Debug, Default)]
pub struct Recording {
    /// The records, in order.
    pub records: Arc<std::sync::Mutex<Vec<Record>>>,
}

impl FrameSink for Recording {
    fn write(&mut self, r: &Record) -> Result<(), OutputError> {
        self.records
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(r.clone());
        Ok(())
    }
}

/// A live observer of a run's frames (a service's stream). It is called on the simulation
/// thread and must not block.
#[derive(Clone)]
pub struct LiveTap(pub Arc<dyn Fn(&Frame) + Send + Sync>);

impl std::fmt::Debug for LiveTap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("LiveTap")
    }
}

/// Sends probes, events and particle frames to a [`LiveTap`] as [`Frame`]s.
pub struct LiveSink(pub LiveTap);

impl FrameSink for LiveSink {
    fn write(&mut self, r: &Record) -> Result<(), OutputError> {
        let frame = match r {
            Record::Probe(p) => Frame::Probe(p.clone()),
            Record::Event(e) => Frame::Event(e.clone()),
            Record::Particles(p) => Frame::Particles(ParticlesFrame::of(p)),
            Record::Structure(s) => Frame::Structure(*s),
            Record::Fluid(f) => Frame::Fluid((**f).clone()),
            _ => return Ok(()),
        };
        (self.0.0)(&frame);
        Ok(())
    }
}
