//! The coupled stages with the grains on a GPU, the fluid on the CPU: at every fluid step
//! either the particles' forces down and their motion up ([`Exchange::Motion`],
//! [`GpuWorld::coupled_step`]) or the cells' sums up and their fields down, the averaging and
//! the forces on the device ([`Exchange::Cells`], [`GpuWorld::coupled_step_cells`]; the motion
//! comes up when the probes read it). The contacts' springs stay on the device until a
//! checkpoint or the stage's end hands everything back ([`GpuWorld::download`]).

use std::time::{Duration, Instant};

use super::error::RunError;
use crate::gpu::{Exchange, GpuError, GpuWorld};
use crate::physics::coupling::CoupledWorld;

/// A coupled world's grains on a device, with what the hand-over cost.
pub(crate) struct OnDevice {
    gpu: GpuWorld,
    exchange: Exchange,
    /// Whether `cw.dem`'s grains lag the device's (the cells' exchange leaves them there).
    behind: bool,
    /// Wall time writing the forces and reading the motion back.
    pub handover: Duration,
    /// Wall time of the substeps on the device.
    pub device: Duration,
    /// Fluid steps taken.
    pub fluid_steps: u64,
    /// The neighbours found where a grain's list overflowed (the device world was made again
    /// with room for them each time).
    pub overflows: Vec<u32>,
}

impl OnDevice {
    /// Uploads `cw`'s grains; `Unsupported` when the device does not run them (more than one
    /// dispatch reaches).
    pub(crate) fn new(cw: &CoupledWorld, exchange: Exchange) -> Result<OnDevice, GpuError> {
        Ok(OnDevice {
            gpu: GpuWorld::new(&cw.dem)?,
            exchange,
            behind: false,
            handover: Duration::ZERO,
            device: Duration::ZERO,
            fluid_steps: 0,
            overflows: Vec::new(),
        })
    }

    /// The device's world.
    pub(crate) fn gpu(&self) -> &GpuWorld {
        &self.gpu
    }

    /// How the coupled steps exchange.
    pub(crate) fn exchange(&self) -> Exchange {
        self.exchange
    }

    /// One coupled step: the fluid's half on the CPU, the substeps on the device, the motion
    /// back into `cw.dem` (with [`Exchange::Cells`] only the clumps' and the clock, the grains
    /// at the next [`OnDevice::sync`]). A grain that found more neighbours than its list holds makes the
    /// device world again, from the state it reached, with room for them (the step that
    /// overflowed missed those contacts for at most its substeps; counted in `overflows`).
    pub(crate) fn step(&mut self, cw: &mut CoupledWorld) -> Result<(), RunError> {
        self.fluid_steps += 1;
        let stepped = match self.exchange {
            Exchange::Motion => self.gpu.coupled_step(cw),
            Exchange::Cells => {
                self.behind = true;
                self.gpu.coupled_step_cells(cw)
            }
        };
        match stepped {
            Ok(t) => {
                self.handover += t.handover;
                self.device += t.device;
                Ok(())
            }
            Err(GpuError::ListOverflow { found, .. }) => {
                self.gpu.download(&mut cw.dem)?;
                self.behind = false;
                self.gpu = GpuWorld::with_capacity(&cw.dem, found + found / 4 + 1)?;
                self.overflows.push(found);
                Ok(())
            }
            Err(e) => Err(e.into()),
        }
    }

    /// Hands everything back to `cw.dem` (the springs included): before a checkpoint and at
    /// the stage's end.
    pub(crate) fn hand_back(&mut self, cw: &mut CoupledWorld) -> Result<(), RunError> {
        let t = Instant::now();
        self.gpu.download(&mut cw.dem)?;
        self.behind = false;
        self.handover += t.elapsed();
        Ok(())
    }

    /// Brings `cw.dem`'s grains up to the device's motion where the exchange left them
    /// behind: before anything reads them (a probe sample, a settling check).
    pub(crate) fn sync(&mut self, cw: &mut CoupledWorld) -> Result<(), RunError> {
        if self.behind {
            let t = Instant::now();
            self.gpu.sync_motion(&mut cw.dem)?;
            self.behind = false;
            self.handover += t.elapsed();
        }
        Ok(())
    }
}
