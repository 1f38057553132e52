//! The coupling's exchange with the cells' fields on the device (`exchange.wgsl`).
//!
//! With [`Exchange::Cells`] a coupled step moves per fluid cell what the fluid reads of the
//! grains (their volume, momentum and diameter sums: the averaging of
//! [`CoupledWorld`]'s step 1, done on the device) up, and per cell what the grains' forces
//! read of the fluid (the drag coefficient, the fluid velocity, the pressure gradient, whether
//! the cell is active) down; the device computes each grain's force as the CPU would (step 3).
//! Only the clumps' states cross besides. The grains' motion comes up when something reads it
//! ([`GpuWorld::sync_motion`]: the probes, a checkpoint, the stage's end).

use std::time::Instant;

use super::{CLUMP_WORDS, CoupledTimes, GpuError, GpuWorld, WG};
use crate::physics::coupling::{CellSums, CoupledWorld, ForceFields};
use crate::physics::world::AdoptedClump;

/// How a coupled step with the grains on a device hands the fluid its inputs and the grains
/// their forces.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Exchange {
    /// Every grain's motion up and its force down at each fluid step; the averaging and the
    /// forces on the CPU ([`GpuWorld::coupled_step`]).
    #[default]
    Motion,
    /// The cells' sums up and the cells' fields down; the averaging and the grains' forces on
    /// the device ([`GpuWorld::coupled_step_cells`]).
    Cells,
}

impl std::str::FromStr for Exchange {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "motion" => Ok(Exchange::Motion),
            "cells" => Ok(Exchange::Cells),
            _ => Err(format!("unknown exchange {s:?}: expected motion or cells")),
        }
    }
}

impl std::fmt::Display for Exchange {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Exchange::Motion => "motion",
            Exchange::Cells => "cells",
        })
    }
}

// exchange.wgsl's layout of F: the header, the top-face patches, the cells, the rows.
const F_HEADER: usize = 16;
const PATCH_WORDS: usize = 5;
const CELL_WORDS: usize = 8;
const SUM_WORDS: usize = 8;

/// The exchange's buffers and kernels on a device world.
pub(super) struct Cells {
    sums_kernel: wgpu::ComputePipeline,
    forces_kernel: wgpu::ComputePipeline,
    group: wgpu::BindGroup,
    f: wgpu::Buffer,
    sums: wgpu::Buffer,
    cells: usize,
    /// The top-face patches as the fluid lists them (their level indices).
    patches: Vec<usize>,
}

impl Cells {
    fn new(g: &GpuWorld, cw: &CoupledWorld) -> Result<Cells, GpuError> {
        let grid = *cw.fluid.grid();
        let cells = grid.cells();
        if cells > 65_535 {
            return Err(GpuError::Unsupported(format!(
                "{cells} fluid cells: the device's averaging takes a workgroup a cell, and one \
                 dispatch reaches 65,535"
            )));
        }
        let fields = cw.force_fields();
        let patches: Vec<usize> = fields.patches.iter().map(|p| p.level).collect();
        let patch_base = F_HEADER;
        let cell_base = patch_base + PATCH_WORDS * patches.len();
        let row_base = cell_base + CELL_WORDS * cells;
        let mut f = vec![0.0f64; row_base + 3 * g.n];
        f[0..3].copy_from_slice(&grid.lo);
        f[3..6].copy_from_slice(&grid.cell);
        // the DEM's cells, and how far a grain may have moved since they were sorted (half
        // the skin; the whole skin for margin)
        let (dem_lo, dem_cell, dem_nc) = g.dem_cells;
        f[9..12].copy_from_slice(&dem_lo);
        f[12..15].copy_from_slice(&dem_cell);
        f[15] = g.skin;
        // inertia scaling's weight correction, as `external_rows` adds it
        for (k, &s) in g.shortfall.iter().enumerate() {
            for a in 0..3 {
                f[row_base + 3 * k + a] = s * g.gravity[a];
            }
        }
        let x: Vec<u32> = vec![
            g.n as u32,
            cells as u32,
            grid.dims[0] as u32,
            grid.dims[1] as u32,
            grid.dims[2] as u32,
            patches.len() as u32,
            patch_base as u32,
            cell_base as u32,
            row_base as u32,
            dem_nc[0],
            dem_nc[1],
            dem_nc[2],
        ];
        use wgpu::util::DeviceExt;
        let device = &g.device;
        let rw = wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_SRC
            | wgpu::BufferUsages::COPY_DST;
        let xb = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("exchange X"),
            contents: bytemuck::cast_slice(&x),
            usage: rw,
        });
        let fb = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("exchange F"),
            contents: bytemuck::cast_slice(&f),
            usage: rw,
        });
        let sums = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("exchange sums"),
            size: (8 * SUM_WORDS * cells) as u64,
            usage: rw,
            mapped_at_creation: false,
        });
        let b = &g.buffers;
        let bound = [
            &xb,
            &fb,
            &b.pos,
            &b.vel,
            &b.member_of,
            &sums,
            &b.ext,
            &b.cell_start,
            &b.sorted,
        ];
        let read_only = [true, true, true, true, true, false, false, true, true];
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("exchange"),
            entries: &read_only
                .iter()
                .enumerate()
                .map(|(k, &ro)| wgpu::BindGroupLayoutEntry {
                    binding: k as u32,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Storage { read_only: ro },
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                })
                .collect::<Vec<_>>(),
        });
        let group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("exchange"),
            layout: &layout,
            entries: &bound
                .iter()
                .enumerate()
                .map(|(k, buf)| wgpu::BindGroupEntry {
                    binding: k as u32,
                    resource: buf.as_entire_binding(),
                })
                .collect::<Vec<_>>(),
        });
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("exchange.wgsl"),
            source: wgpu::ShaderSource::Wgsl(include_str!("exchange.wgsl").into()),
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("exchange"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let kernel = |entry: &str| {
            device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(entry),
                layout: Some(&pl),
                module: &module,
                entry_point: Some(entry),
                compilation_options: Default::default(),
                cache: None,
            })
        };
        Ok(Cells {
            sums_kernel: kernel("cell_sums"),
            forces_kernel: kernel("fluid_forces"),
            group,
            f: fb,
            sums,
            cells,
            patches,
        })
    }

    /// The words of F that change from step to step: the water's density, gravity and the
    /// load's share, the patches, the cells.
    fn write_fields(&self, queue: &wgpu::Queue, fields: &ForceFields, levels: &[f64]) {
        let head = [fields.density, fields.gravity, fields.load_scale];
        queue.write_buffer(&self.f, 8 * 6, bytemuck::cast_slice(&head));
        let patches: Vec<f64> = fields
            .patches
            .iter()
            .flat_map(|p| [p.lo[0], p.hi[0], p.lo[1], p.hi[1], levels[p.level]])
            .collect();
        if !patches.is_empty() {
            queue.write_buffer(&self.f, 8 * F_HEADER as u64, bytemuck::cast_slice(&patches));
        }
        let cells: Vec<f64> = fields
            .cells
            .iter()
            .flat_map(|c| {
                [
                    c.beta,
                    c.velocity[0],
                    c.velocity[1],
                    c.velocity[2],
                    c.gradient[0],
                    c.gradient[1],
                    c.gradient[2],
                    if c.active { 1.0 } else { 0.0 },
                ]
            })
            .collect();
        let at = F_HEADER + PATCH_WORDS * self.patches.len();
        queue.write_buffer(&self.f, (8 * at) as u64, bytemuck::cast_slice(&cells));
    }
}

impl GpuWorld {
    /// The device's sums of the grains per fluid cell of `cw`'s grid (what
    /// [`CoupledWorld::cell_sums`] gives on the CPU), from the grains as they are on the
    /// device.
    pub fn cell_sums(&mut self, cw: &CoupledWorld) -> Result<CellSums, GpuError> {
        self.ensure_cells(cw)?;
        let (sums, _) = self.sums_and_clumps(false)?;
        Ok(sums)
    }

    /// One coupled step of `cw` with the cells' fields crossing ([`Exchange::Cells`]): the
    /// device sums the grains per cell; the clumps' states and the sums come up in one
    /// read-back; the CPU finishes the averaging, steps the fluid and loads the clumps
    /// ([`CoupledWorld::step_fluid_from`]); the cells' fields go down and the device computes
    /// each grain's force from them before the substeps. `cw.dem`'s time and step count
    /// follow the device, its clumps as they were at the step's start, its grains not until
    /// [`GpuWorld::sync_motion`].
    pub fn coupled_step_cells(&mut self, cw: &mut CoupledWorld) -> Result<CoupledTimes, GpuError> {
        let t = Instant::now();
        self.ensure_cells(cw)?;
        let (sums, clumps) = self.sums_and_clumps(true)?;
        cw.dem.adopt_bodies(&clumps).map_err(GpuError::Coupling)?;
        let mut times = CoupledTimes {
            handover: t.elapsed(),
            ..Default::default()
        };
        cw.step_fluid_from(&sums)?;
        let t = Instant::now();
        let fields = cw.force_fields();
        let cells = self.cells.as_ref().expect("set up above");
        cells.write_fields(&self.queue, &fields, cw.fluid.levels());
        let mut enc = self.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(&cells.forces_kernel);
            pass.set_bind_group(0, &cells.group, &[]);
            pass.dispatch_workgroups((self.n as u32).div_ceil(WG), 1, 1);
        }
        self.queue.submit([enc.finish()]);
        for (k, c) in cw.dem.clumps.iter().enumerate() {
            self.set_clump_load(k, c.ext_force.into(), c.ext_torque.into());
        }
        times.handover += t.elapsed();
        let t = Instant::now();
        let ran = self.run(cw.substeps() as u64);
        times.device = t.elapsed();
        cw.counters.dem_time += times.device;
        ran?;
        cw.dem.adopt_clock(self.time, self.steps);
        Ok(times)
    }

    /// The bytes a coupled step with the cells' fields moves: the sums (64 a cell) and each
    /// clump's state (the body's words) up; the water's density, gravity and the load's share
    /// (24), the patches (40 each), the fields (64 a cell) and each clump's load (48) down.
    pub fn cells_handover_bytes(&self, cells: usize, patches: usize) -> usize {
        cells * 2 * 64 + 8 * (3 + PATCH_WORDS * patches) + self.nclumps * (48 + 8 * CLUMP_WORDS)
    }

    /// Sets the exchange up on first use, and sorts the grains into the DEM's cells (the
    /// rebuild's binning, which the first step repeats), so that the sums find them before
    /// any step has run here.
    fn ensure_cells(&mut self, cw: &CoupledWorld) -> Result<(), GpuError> {
        if self.cells.is_some() {
            return Ok(());
        }
        self.cells = Some(Cells::new(self, cw)?);
        let grains = (self.n as u32).div_ceil(WG);
        let (_, _, nc) = self.dem_cells;
        let dem_cells = (nc[0] * nc[1] * nc[2]).div_ceil(WG);
        let mut enc = self.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_bind_group(0, &self.bind_group, &[]);
            // bin, scan (one workgroup), scatter, sort_cells
            for (k, size) in [(2, grains), (3, 1), (4, grains), (5, dem_cells)] {
                pass.set_pipeline(&self.pipelines[k]);
                pass.dispatch_workgroups(size, 1, 1);
            }
        }
        self.queue.submit([enc.finish()]);
        Ok(())
    }

    /// Runs the sums and reads them back, with the clumps' words when `clumps`.
    fn sums_and_clumps(&self, clumps: bool) -> Result<(CellSums, Vec<AdoptedClump>), GpuError> {
        let cells = self.cells.as_ref().expect("set up by ensure_cells");
        let mut enc = self.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_pipeline(&cells.sums_kernel);
            pass.set_bind_group(0, &cells.group, &[]);
            pass.dispatch_workgroups(cells.cells as u32, 1, 1);
        }
        self.queue.submit([enc.finish()]);
        let body_bytes = if clumps {
            (8 * CLUMP_WORDS * self.nclumps) as u64
        } else {
            0
        };
        let parts = self.read_many(&[
            (&cells.sums, (8 * SUM_WORDS * cells.cells) as u64),
            (&self.buffers.clump, body_bytes),
        ])?;
        let w = bytemuck::pod_collect_to_vec::<u8, f64>(&parts[0]);
        let mut sums = CellSums::zeros(cells.cells);
        for c in 0..cells.cells {
            let s = &w[c * SUM_WORDS..];
            sums.solid[c] = s[0];
            sums.momentum[c] = [s[1], s[2], s[3]];
            sums.d3[c] = s[4];
            sums.d2[c] = s[5];
        }
        let bodies = bytemuck::pod_collect_to_vec::<u8, f64>(&parts[1])
            .chunks_exact(CLUMP_WORDS)
            .map(super::clump_of)
            .collect();
        Ok((sums, bodies))
    }
}
