//! The dry preparation of a run: settling a deposit (`settle`), placing the structures on
//! its surface ([`place_structures`]) and seating them ([`seat`]), and bringing the water in
//! (`wet_in`).

use std::time::Instant;

use nalgebra::Vector3;

use super::control::{Flow, Progress, STOP_CHECK_STEPS, Stop};
use super::error::RunError;
use super::placement;
use super::stage::Stage;
use crate::gpu::{GpuError, GpuWorld};
use crate::physics::PhysicsError;
use crate::physics::coupling::CoupledWorld;
use crate::physics::dem::particles::{NO_CLUMP, ParticleId};
use crate::physics::world::{SphereSpec, World};
use crate::scenario::{Scenario, build};

/// Mean speed of the free grains (m/s).
pub(crate) fn mean_speed(w: &World) -> f64 {
    let ps = &w.particles;
    let mut s = 0.0;
    let mut n = 0usize;
    for k in 0..ps.len() {
        if ps.clump[k] == NO_CLUMP && ps.motion[k].inv_mass > 0.0 {
            let v = ps.motion[k].vel;
            s += (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            n += 1;
        }
    }
    if n == 0 { 0.0 } else { s / n as f64 }
}

/// How a settling stage runs: until the mean grain speed (or, with `force_ratio`, the
/// mean unbalanced force over the mean contact force) and every structure's speed is under
/// `v` (model m/s) or for `t_max` model seconds, checking every `check` model seconds and
/// reporting each check as `stage` at model time `offset` plus the world's.
pub(crate) struct Settling<'a> {
    pub v: f64,
    pub force_ratio: Option<f64>,
    pub t_max: f64,
    pub check: f64,
    pub stage: Stage,
    pub offset: f64,
    pub stop: &'a Stop,
}

/// Runs a DEM world until settled or until `t_max` after the stage's start `t0` (see
/// [`Settling`]). With `pause` (a checkpoint interval in wall seconds, and the instant of the
/// last checkpoint) it returns [`Flow::Paused`] at the end of the first check after the
/// interval has passed; called again with the same `t0`, it goes on bitwise as if it had not
/// returned (the checks are whole numbers of steps from `t0`). With `device` (made from `w`)
/// the steps run there and its state comes back to `w` at every check and before any return.
pub(crate) fn settle(
    w: &mut World,
    how: &Settling,
    t0: f64,
    progress: &mut dyn FnMut(&Progress),
    pause: Option<(f64, Instant)>,
    mut device: Option<&mut GpuWorld>,
) -> Result<Flow, RunError> {
    let Settling {
        v,
        force_ratio,
        t_max,
        check,
        stage,
        offset,
        stop,
    } = *how;
    let steps = ((check / w.dt()).ceil() as u64).max(1);
    let t_end = t0 + t_max;
    while w.time() < t_end {
        // in pieces, so that a stop request is seen within a few hundred steps
        let mut left = steps;
        while left > 0 {
            if stop.requested() {
                if let Some(d) = device.as_deref() {
                    d.download(w)?;
                }
                return Ok(Flow::Stopped);
            }
            let k = left.min(STOP_CHECK_STEPS);
            match device.as_deref_mut() {
                Some(d) => match d.run(k) {
                    Err(GpuError::ListOverflow { found, .. }) => {
                        // more neighbours than the list holds: the device starts again from
                        // the last state read back (the last check's), with room for them
                        *d = GpuWorld::with_capacity(w, found + found / 4)?;
                        left = steps;
                        continue;
                    }
                    r => r?,
                },
                None => w.run(k)?,
            }
            left -= k;
        }
        // the checks read the world: a device's state comes back to it first
        if let Some(d) = device.as_deref() {
            d.download(w)?;
        }
        let clump_v = w.clumps.iter().map(|c| c.vel.norm()).fold(0.0, f64::max);
        let speed = mean_speed(w);
        progress(&Progress {
            stage,
            model_time_s: offset + w.time(),
            upstream_level_m: None,
            rise_fraction: 0.0,
            stage_fraction: ((w.time() - t0) / t_max).min(1.0),
            mean_speed_m_s: Some(speed),
        });
        let grains_settled = match force_ratio {
            Some(r) => w.contact_census().unbalanced_ratio() < r,
            None => speed < v,
        };
        if grains_settled && clump_v < v {
            break;
        }
        if let Some((interval, last)) = pause
            && interval > 0.0
            && last.elapsed().as_secs_f64() >= interval
            && w.time() < t_end
        {
            return Ok(Flow::Paused);
        }
    }
    Ok(Flow::Done)
}

/// Steps between updates of the structures' weight while [`seat`] ramps it in.
pub const SEAT_RAMP_STEPS: u64 = 20;

/// Seats the structures of a world just placed on its grains ([`place_structures`]: each
/// touching one grain, none overlapping): their weight ramps from 0 to 1 over `ramp` model
/// seconds (an upward force `−(1 − s) m g` on each, updated every [`SEAT_RAMP_STEPS`]
/// steps), so that they come to bear on the surface as under a crane, with no fall onto it;
/// the grains keep the preparation's local damping. Ends with the full weight on.
pub fn seat(w: &mut World, ramp: f64, stop: &Stop) -> Result<Flow, PhysicsError> {
    let g = Vector3::from(w.params().gravity);
    let steps = (ramp / w.dt()).ceil() as u64;
    let mut done = 0;
    while done < steps {
        if stop.requested() {
            return Ok(Flow::Stopped);
        }
        let s = done as f64 / steps as f64;
        for c in w.clumps.iter_mut() {
            c.ext_force = -g * (c.mass * (1.0 - s));
        }
        let k = (steps - done).min(SEAT_RAMP_STEPS);
        w.run(k)?;
        done += k;
    }
    for c in w.clumps.iter_mut() {
        c.ext_force = Vector3::zeros();
    }
    Ok(Flow::Done)
}

/// [`seat`] with the steps on `device` (made from `w`): the ramp's forces go to both, and the
/// device's state comes back to `w` at the end (or where the seating is stopped).
pub(crate) fn seat_on(
    w: &mut World,
    device: &mut GpuWorld,
    ramp: f64,
    stop: &Stop,
) -> Result<Flow, RunError> {
    let g = Vector3::from(w.params().gravity);
    let steps = (ramp / w.dt()).ceil() as u64;
    let mut done = 0;
    while done < steps {
        if stop.requested() {
            device.download(w)?;
            return Ok(Flow::Stopped);
        }
        let s = done as f64 / steps as f64;
        for (k, c) in w.clumps.iter_mut().enumerate() {
            c.ext_force = -g * (c.mass * (1.0 - s));
            device.set_clump_force(k, c.ext_force.into());
        }
        let k = (steps - done).min(SEAT_RAMP_STEPS);
        device.run(k)?;
        done += k;
    }
    for (k, c) in w.clumps.iter_mut().enumerate() {
        c.ext_force = Vector3::zeros();
        device.set_clump_force(k, [0.0; 3]);
    }
    device.download(w)?;
    Ok(Flow::Done)
}

/// Checks of the settling speed over which the water's load is ramped in.
pub(crate) const WET_IN_CHECKS: f64 = 5.0;

/// Brings the water into a deposit that settled dry (the paper lets its deposit come to a
/// submerged equilibrium before the flow starts): the fluid's load on the grains and the
/// structures ramps from 0 to 1 over five settling checks, with the settling stages' local
/// damping still on, and the whole settles again until the mean grain speed (and every
/// structure's) is under the threshold, or the stage's time limit.
pub(crate) fn wet_in(
    cw: &mut CoupledWorld,
    how: &Settling,
    progress: &mut dyn FnMut(&Progress),
    mut device: Option<&mut super::device::OnDevice>,
) -> Result<Flow, RunError> {
    let Settling {
        v,
        t_max,
        check,
        stage,
        offset,
        stop,
        ..
    } = *how;
    let ramp = (WET_IN_CHECKS * check).min(0.5 * t_max);
    let t0 = cw.time();
    let steps = ((check / cw.fluid_dt()).ceil() as u64).max(1);
    loop {
        for _ in 0..steps {
            if stop.requested() {
                return Ok(Flow::Stopped);
            }
            cw.set_load_scale((cw.time() - t0) / ramp);
            match device.as_mut() {
                Some(d) => d.step(cw)?,
                None => {
                    cw.step()?;
                }
            }
        }
        if let Some(d) = device.as_mut() {
            d.sync(cw)?;
        }
        let t = cw.time() - t0;
        let clump_v = cw
            .dem
            .clumps
            .iter()
            .map(|c| c.vel.norm())
            .fold(0.0, f64::max);
        let speed = mean_speed(&cw.dem);
        progress(&Progress {
            stage,
            model_time_s: offset + cw.time(),
            upstream_level_m: None,
            rise_fraction: 0.0,
            stage_fraction: (t / t_max).min(1.0),
            mean_speed_m_s: Some(speed),
        });
        if (t >= ramp && speed < v && clump_v < v) || t >= t_max {
            return Ok(Flow::Done);
        }
    }
}

/// Rebuilds `w` with its grains where they are now and the scenario's structures placed on
/// the deposit surface ([`placement`]): each base where a vertical drop of the structure
/// first touches a grain. Returns the world and, per structure, how it was placed (prototype
/// units; `base_seated_m` still the placed base). An overlap at placement beyond
/// [`placement::OVERLAP_LIMIT`] of a grain's radius is an error of the set-up.
pub fn place_structures(
    s: &Scenario,
    w: &World,
    specs: &[SphereSpec],
) -> Result<(World, Vec<placement::PlacementReport>), RunError> {
    let ps = &w.particles;
    let grains: Vec<SphereSpec> = specs
        .iter()
        .enumerate()
        .map(|(k, sp)| {
            let id = ParticleId(k as u32);
            let mut g = *sp;
            g.pos = ps.position(id);
            g.vel = ps.velocity(id);
            g.angvel = ps.angular_velocity(id);
            g
        })
        .collect();
    let across = placement::Across {
        width: build::model_box(s)[1],
        periodic: s.spec.domain.periodic_width,
    };
    let to_proto = |z: f64| s.scaling.length_to_prototype(z);
    let mut reports = Vec::new();
    let mut b = build::builder(
        s,
        &grains,
        w.params().gravity[2].abs(),
        s.spec.stages.settle_damping,
    )?;
    for (i, st) in s.spec.structures.iter().enumerate() {
        let l = |x: f64| s.scaling.length_to_model(x);
        let (x0, x1) = (
            l(st.centre_x_m - 0.5 * st.length_m),
            l(st.centre_x_m + 0.5 * st.length_m),
        );
        let ground = placement::surface(&grains, x0, x1, across).unwrap_or(0.0);
        let boxed = st.representation == crate::scenario::spec::Representation::Box;
        let touch = if boxed {
            placement::box_contact_shift(x0, x1, &grains)
        } else {
            let at_zero = build::structure_clump(s, i, 0.0);
            placement::contact_shift(&at_zero.spheres, &grains, across)
        };
        let base = touch.unwrap_or(ground).max(0.0);
        let clump = (!boxed).then(|| build::structure_clump(s, i, base));
        let (overlapping, largest) = match &clump {
            Some(c) => placement::overlaps(&c.spheres, &grains, across),
            None => placement::box_overlaps((x0, x1), (base, base + l(st.height_m)), &grains),
        };
        if largest > placement::OVERLAP_LIMIT {
            return Err(RunError::Setup(format!(
                "structure {i} overlaps {overlapping} grains at placement, the deepest by {:.1} % \
                 of its radius (the limit is {:.0} %): the set-up is inconsistent",
                100.0 * largest,
                100.0 * placement::OVERLAP_LIMIT
            )));
        }
        reports.push(placement::PlacementReport {
            ground_level_m: to_proto(ground),
            base_placed_m: to_proto(base),
            base_seated_m: to_proto(base),
            overlapping_grains: overlapping,
            largest_overlap_of_radius: largest,
        });
        match clump {
            Some(c) => b.add_clump(c),
            None => b.add_box(build::structure_box(s, i, base)),
        };
    }
    Ok((b.build()?, reports))
}
