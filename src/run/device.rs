//! The coupled stages with the grains on a GPU ([`GpuWorld::coupled_step`]: the fluid on the
//! CPU, the particles' forces down and their motion up at every fluid step). The contacts'
//! springs stay on the device until a checkpoint or the stage's end hands everything back
//! ([`GpuWorld::download`]).

use std::time::{Duration, Instant};

use super::error::RunError;
use crate::gpu::{GpuError, GpuWorld};
use crate::physics::coupling::CoupledWorld;

/// A coupled world's grains on a device, with what the hand-over cost.
pub(crate) struct OnDevice {
    gpu: GpuWorld,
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
    pub(crate) fn new(cw: &CoupledWorld) -> Result<OnDevice, GpuError> {
        Ok(OnDevice {
            gpu: GpuWorld::new(&cw.dem)?,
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

    /// One coupled step: the fluid's half on the CPU, the substeps on the device, the motion
    /// back into `cw.dem`. A grain that found more neighbours than its list holds makes the
    /// device world again, from the state it reached, with room for them (the step that
    /// overflowed missed those contacts for at most its substeps; counted in `overflows`).
    pub(crate) fn step(&mut self, cw: &mut CoupledWorld) -> Result<(), RunError> {
        self.fluid_steps += 1;
        match self.gpu.coupled_step(cw) {
            Ok(t) => {
                self.handover += t.handover;
                self.device += t.device;
                Ok(())
            }
            Err(GpuError::ListOverflow { found, .. }) => {
                self.gpu.download(&mut cw.dem)?;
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
        self.handover += t.elapsed();
        Ok(())
    }
}
