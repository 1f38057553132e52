//! The DEM world: particles, walls, clumps and the step that advances them.
//!
//! One [`World::step`] is velocity Verlet in the order LIGGGHTS uses (its `initial_integrate`,
//! neighbour check, force clear, pair forces, fix forces, `final_integrate`):
//!
//! 1. half kick and drift of every free particle (`v += ½dt F/m`, `x += dt v`), same for each
//!    clump, whose members are then placed from the pose;
//! 2. neighbour rebuild when a particle has moved more than half the skin;
//! 3. particle–particle forces (the chunked two-pass kernel of `dem::pairs`), then the wall
//!    contacts of the particles listed near each wall and the contacts of the grains listed
//!    near each box body ([`crate::physics::clump::cuboid`]);
//! 4. per particle: gravity, local damping and the second half kick; members' loads (and a
//!    box body's contacts) are reduced to their clumps, which get their half kick.
//!
//! [`World::run`] does the same steps but fuses each step's second half kick with the next
//! step's first half kick and drift into one pass (bitwise the same result).
//!
//! Every parallel loop runs over the fixed chunks of
//! [`crate::physics::dem::neighbor_grid::chunk_rows`] particles and every float reduction adds
//! per-chunk partial sums in chunk order, so a world steps bitwise identically on any number of
//! threads. Run it inside the rayon pool that should do the work (`pool.install(|| world.step())`).
//! Non-finite state is caught at two points per step: the displacement check after the drift
//! and the force pass before the kick.

use std::time::Instant;

use nalgebra::Vector3;
use rayon::prelude::*;

use crate::physics::clump::cuboid::{
    BodyList, body_elastic_energy, body_pass, box_distance, in_body_frame, sphere_box,
};
use crate::physics::clump::{Clump, ClumpId, Member, MemberSphere};
use crate::physics::counters::{Counters, lap};
use crate::physics::dem::contact::{
    ContactProps, NormalLaw, PairParams, contact_force, elastic_energy,
};
use crate::physics::dem::kernel::Kernel;
use crate::physics::dem::neighbor_grid::{MAX_PARTICLES, NeighborList, chunk_rows};
use crate::physics::dem::pairs::pair_forces;
use crate::physics::dem::particles::{
    Load, MaterialId, Motion, NO_CLUMP, ParticleId, ParticleSet, Shape,
};
use crate::physics::dem::walls::{Wall, WallList, wall_pass};
use crate::physics::error::PhysicsError;
use crate::physics::math::{V3, ZERO, add, axpy, dot, from_na, norm2, scale, sub, to_na};
use crate::physics::params::{AUTO_DT_SAFETY, ContactTable, DemParams};

/// A sphere to add to a world.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SphereSpec {
    /// Centre (m).
    pub pos: V3,
    /// Radius (m).
    pub radius: f64,
    /// Density (kg/m³).
    pub density: f64,
    /// Material.
    pub material: MaterialId,
    /// Initial velocity (m/s).
    pub vel: V3,
    /// Initial angular velocity (rad/s).
    pub angvel: V3,
    /// Frozen in place (a fixed bed): never moves, still touches others.
    pub frozen: bool,
    /// May translate but not rotate.
    pub rotation_locked: bool,
}

impl SphereSpec {
    /// A free sphere of material 0 at rest.
    pub fn new(pos: V3, radius: f64, density: f64) -> Self {
        SphereSpec {
            pos,
            radius,
            density,
            material: MaterialId(0),
            vel: ZERO,
            angvel: ZERO,
            frozen: false,
            rotation_locked: false,
        }
    }
}

/// A clump to add to a world.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ClumpSpec {
    /// Member spheres, world frame.
    pub spheres: Vec<MemberSphere>,
    /// Density of the member spheres (kg/m³).
    pub density: f64,
    /// Material of the members.
    pub material: MaterialId,
    /// Initial velocity of the centre (m/s).
    pub vel: V3,
    /// Initial angular velocity (rad/s, world frame).
    pub angvel: V3,
    /// Hold the clump to plane motion: the world axis normal to the plane (it then moves
    /// only across that axis and turns only about it). The axis must be a principal axis.
    #[serde(default)]
    pub planar: Option<usize>,
}

/// A box body to add to a world (see [`crate::physics::clump::cuboid`]).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BoxSpec {
    /// Centre (m).
    pub centre: V3,
    /// Half edge lengths along the body axes (m).
    pub half_extents: V3,
    /// The turn from the world axes to the body axes: axis times angle (rad).
    pub rotation: V3,
    /// Density (kg/m³).
    pub density: f64,
    /// Its contact with grains (the structure–soil interface); the normal law must be the
    /// contact table's.
    pub contact: ContactProps,
    /// Initial velocity of the centre (m/s).
    pub vel: V3,
    /// Initial angular velocity (rad/s, world frame).
    pub angvel: V3,
    /// Hold the body to plane motion about this world axis (a body axis must lie along it).
    pub planar: Option<usize>,
}

impl BoxSpec {
    /// A box of `half_extents` (m) centred at `centre`, along the world axes, at rest.
    pub fn new(centre: V3, half_extents: V3, density: f64, contact: ContactProps) -> Self {
        BoxSpec {
            centre,
            half_extents,
            rotation: ZERO,
            density,
            contact,
            vel: ZERO,
            angvel: ZERO,
            planar: None,
        }
    }
}

/// A rigid body to add: a clump of spheres or a box.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
enum BodySpec {
    Spheres(ClumpSpec),
    Box(BoxSpec),
}

/// Collects the parts of a world and checks them.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct WorldBuilder {
    params: DemParams,
    contacts: ContactTable,
    spheres: Vec<SphereSpec>,
    walls: Vec<Wall>,
    clumps: Vec<BodySpec>,
    /// The automatic step's fraction of the stability limit.
    step_fraction: f64,
    /// Inertia floor (kg): free spheres lighter than it integrate with this mass (see
    /// [`WorldBuilder::set_inertia_floor`]); 0 for none.
    inertia_floor: f64,
}

impl WorldBuilder {
    /// A builder with the global parameters and the contact table.
    pub fn new(params: DemParams, contacts: ContactTable) -> Self {
        WorldBuilder {
            params,
            contacts,
            spheres: Vec::new(),
            walls: Vec::new(),
            clumps: Vec::new(),
            step_fraction: AUTO_DT_SAFETY,
            inertia_floor: 0.0,
        }
    }

    /// Scales the inertia of the lightest spheres for integration only (the partial density
    /// scaling of Itasca's codes): a free sphere lighter than `mass` (kg) moves with that mass
    /// and its own moment of inertia times the same factor (its density scaled, so that its
    /// rotation keeps the translation's stability margin), while its weight is still its own
    /// mass times gravity, and the kinetic and potential energies use its own mass. The
    /// stability limit then follows the floor. Forces the world is given (drag, buoyancy) are
    /// forces and need no change; a grain's acceleration under them is `F / max(m, floor)`.
    /// 0 (the default) scales nothing.
    pub fn set_inertia_floor(&mut self, mass: f64) {
        self.inertia_floor = mass;
    }

    /// The automatic step's fraction of the stability limit ([`AUTO_DT_SAFETY`] unless set;
    /// a given `dt` ignores it).
    pub fn set_step_fraction(&mut self, fraction: f64) {
        self.step_fraction = fraction;
    }

    /// Adds a sphere; its id is the number of spheres added before it.
    pub fn add_sphere(&mut self, s: SphereSpec) -> ParticleId {
        self.spheres.push(s);
        ParticleId(self.spheres.len() as u32 - 1)
    }

    /// Adds a wall.
    pub fn add_wall(&mut self, w: Wall) -> usize {
        self.walls.push(w);
        self.walls.len() - 1
    }

    /// Adds a clump. Its members' particle ids follow all the free spheres.
    pub fn add_clump(&mut self, c: ClumpSpec) -> ClumpId {
        self.clumps.push(BodySpec::Spheres(c));
        ClumpId(self.clumps.len() as u32 - 1)
    }

    /// Adds a box body: a rigid body among the clumps, without members.
    pub fn add_box(&mut self, b: BoxSpec) -> ClumpId {
        self.clumps.push(BodySpec::Box(b));
        ClumpId(self.clumps.len() as u32 - 1)
    }

    /// Checks everything, chooses the time step and the skin, builds the first neighbour list
    /// and evaluates the initial forces.
    pub fn build(mut self) -> Result<World, PhysicsError> {
        let bad = |m: String| Err(PhysicsError::InvalidParameter(m));
        let p = &self.params;
        let nmat = self.contacts.materials();
        for (k, props) in self.contacts.all().iter().enumerate() {
            props
                .validate(&format!(
                    "contact of materials {} and {}",
                    k / nmat,
                    k % nmat
                ))
                .map_err(PhysicsError::InvalidParameter)?;
        }
        let hertz = matches!(self.contacts.all()[0].law, NormalLaw::HertzMindlin { .. });
        if self
            .contacts
            .all()
            .iter()
            .any(|c| matches!(c.law, NormalLaw::HertzMindlin { .. }) != hertz)
        {
            return bad(
                "every material pair must use the same normal law (linear or Hertz–Mindlin)".into(),
            );
        }
        if !p.gravity.iter().all(|g| g.is_finite()) {
            return bad(format!("gravity must be finite, got {:?}", p.gravity));
        }
        if !(0.0..1.0).contains(&p.local_damping) {
            return bad(format!(
                "local damping must be in [0, 1), got {}",
                p.local_damping
            ));
        }
        let len = p.domain.len();
        if !len.iter().all(|l| l.is_finite() && *l > 0.0) {
            return bad(format!(
                "domain must have hi > lo on every axis, got {:?} to {:?}",
                p.domain.lo, p.domain.hi
            ));
        }
        let total = self.spheres.len()
            + self
                .clumps
                .iter()
                .map(|c| match c {
                    BodySpec::Spheres(c) => c.spheres.len(),
                    BodySpec::Box(_) => 0,
                })
                .sum::<usize>();
        if total == 0 {
            return bad("a world needs at least one particle".into());
        }
        if total > MAX_PARTICLES {
            return bad(format!(
                "{total} particles exceed the maximum of {MAX_PARTICLES}"
            ));
        }
        let check_mat = |m: MaterialId, what: &str| {
            if (m.0 as usize) < nmat {
                Ok(())
            } else {
                Err(PhysicsError::InvalidParameter(format!(
                    "{what} uses material {} but the contact table has {nmat}",
                    m.0
                )))
            }
        };
        for (k, s) in self.spheres.iter().enumerate() {
            if !(s.radius.is_finite() && s.radius > 0.0 && s.density.is_finite() && s.density > 0.0)
            {
                return bad(format!(
                    "sphere {k}: radius and density must be positive, got {} m and {} kg/m³",
                    s.radius, s.density
                ));
            }
            if !s
                .pos
                .iter()
                .chain(&s.vel)
                .chain(&s.angvel)
                .all(|v| v.is_finite())
            {
                return bad(format!(
                    "sphere {k}: position and velocities must be finite"
                ));
            }
            check_mat(s.material, &format!("sphere {k}"))?;
        }
        for (k, w) in self.walls.iter().enumerate() {
            if !(w.normal.iter().all(|v| v.is_finite()) && (norm2(w.normal) - 1.0).abs() < 1e-9) {
                return bad(format!(
                    "wall {k}: the normal must be a finite non-zero vector"
                ));
            }
            check_mat(w.material, &format!("wall {k}"))?;
        }

        let floor = self.inertia_floor;
        if !(floor.is_finite() && floor >= 0.0) {
            return bad(format!(
                "the inertia floor must be a mass of at least 0 kg, got {floor}"
            ));
        }
        let mut ps = ParticleSet::default();
        let mut min_mass = f64::INFINITY;
        let mut mobile = 0usize;
        let mut shortfall = Vec::new();
        for (k, s) in self.spheres.iter().enumerate() {
            let m_true = s.density * 4.0 / 3.0 * std::f64::consts::PI * s.radius.powi(3);
            let (m, inertia) = if !s.frozen && m_true < floor {
                if shortfall.is_empty() {
                    shortfall = vec![0.0; self.spheres.len()];
                }
                shortfall[k] = m_true - floor;
                (floor, 0.4 * floor * s.radius * s.radius)
            } else {
                (m_true, 0.4 * m_true * s.radius * s.radius)
            };
            let (inv_m, inv_i) = if s.frozen {
                (0.0, 0.0)
            } else {
                mobile += 1;
                min_mass = min_mass.min(m);
                (
                    1.0 / m,
                    if s.rotation_locked {
                        0.0
                    } else {
                        1.0 / inertia
                    },
                )
            };
            ps.push(
                Shape {
                    pos: s.pos,
                    radius: s.radius,
                },
                Motion {
                    vel: if s.frozen { ZERO } else { s.vel },
                    inv_mass: inv_m,
                    angvel: if s.frozen || s.rotation_locked {
                        ZERO
                    } else {
                        s.angvel
                    },
                    inv_inertia: inv_i,
                },
                s.material,
                NO_CLUMP,
            );
        }
        let mut clumps = Vec::with_capacity(self.clumps.len());
        let mut box_pairs = Vec::new();
        for (c, spec) in self.clumps.iter().enumerate() {
            let spec = match spec {
                BodySpec::Spheres(spec) => spec,
                BodySpec::Box(b) => {
                    let body = box_body(c, b, hertz, &self.params.domain)?;
                    if let Some(cub) = &body.cuboid {
                        box_pairs.push(cub.contact);
                    }
                    min_mass = min_mass.min(body.mass);
                    mobile += 1;
                    clumps.push(body);
                    continue;
                }
            };
            if spec.spheres.is_empty() || spec.density.is_nan() || spec.density <= 0.0 {
                return bad(format!(
                    "clump {c}: needs at least one member and a positive density"
                ));
            }
            check_mat(spec.material, &format!("clump {c}"))?;
            let mut body = Clump::from_spheres(&spec.spheres, spec.density);
            if let Some(a) = spec.planar {
                let principal = a < 3
                    && (0..3).any(|k| {
                        let e = body.orientation.transform_vector(&Vector3::ith_axis(k));
                        (e[a].abs() - 1.0).abs() < 1e-9
                    });
                if !principal {
                    return bad(format!(
                        "clump {c}: plane motion about axis {a} needs a principal axis along it \
                         (axes 0–2; a body symmetric about that plane)"
                    ));
                }
            }
            body.planar = spec.planar;
            body.vel = to_na(spec.vel);
            body.set_angular_velocity(to_na(spec.angvel));
            min_mass = min_mass.min(body.mass);
            mobile += 1;
            let w = body.angular_velocity();
            for (m, s) in body.members.iter_mut().zip(&spec.spheres) {
                let r = s.pos - body.pos;
                m.id = ps.push(
                    Shape {
                        pos: from_na(&s.pos),
                        radius: s.radius,
                    },
                    Motion {
                        vel: from_na(&(body.vel + w.cross(&r))),
                        inv_mass: 1.0 / body.mass,
                        angvel: from_na(&w),
                        inv_inertia: 0.0,
                    },
                    spec.material,
                    c as u32,
                );
            }
            clumps.push(body);
        }
        if !shortfall.is_empty() {
            shortfall.resize(ps.len(), 0.0);
        }
        if mobile == 0 {
            min_mass = 1.0; // nothing moves; any step is stable
        }
        // The specifications are in the particle set now; free them before the first
        // neighbour build, which is the memory peak.
        self.spheres = Vec::new();
        self.clumps = Vec::new();

        let min_radius = ps
            .shape
            .iter()
            .map(|s| s.radius)
            .fold(f64::INFINITY, f64::min);
        let max_radius = ps.shape.iter().map(|s| s.radius).fold(0.0, f64::max);
        let skin = p.skin.unwrap_or(0.2 * min_radius);
        if !(skin.is_finite() && skin > 0.0) {
            return bad(format!("neighbour skin must be positive, got {skin}"));
        }
        let cutoff = 2.0 * max_radius + skin;
        for a in 0..3 {
            if p.domain.periodic[a] && len[a] <= 2.0 * cutoff {
                return Err(PhysicsError::PeriodicBoxTooSmall {
                    axis: ['x', 'y', 'z'][a],
                    len: len[a],
                    cutoff,
                });
            }
        }

        let pair = self.contacts.compile();
        let (mut limit, mut detail) =
            stability_limit(&pair, hertz, min_mass, min_radius, mobile > 1);
        // a grain on a box body: the body is the partner of infinite radius and (near) infinite mass
        let (box_limit, box_detail) =
            stability_limit(&box_pairs, hertz, min_mass, min_radius, false);
        if box_limit < limit {
            (limit, detail) = (box_limit, format!("{box_detail} (a grain on a box body)"));
        }
        let dt = match p.dt {
            Some(dt) => checked_dt(dt, limit, || detail)?,
            None => self.step_fraction * limit,
        };
        let ratio = pair.iter().chain(&box_pairs).any(|q| q.uses_ratio());
        let roll = pair.iter().chain(&box_pairs).any(|q| q.mu_roll > 0.0);
        let nwalls = self.walls.len();
        let mut world = World {
            params: self.params,
            dt,
            skin,
            max_radius,
            stability_limit: limit,
            law: (hertz, ratio, roll),
            particles: ps,
            contacts: self.contacts,
            pair,
            walls: self.walls,
            wall_reaction: vec![ZERO; nwalls],
            clumps,
            list: NeighborList::default(),
            wall_list: WallList::default(),
            body_list: BodyList::default(),
            body_load: Vec::new(),
            touching: 0,
            pre_drifted: None,
            counters: Counters::default(),
            ext_force: Vec::new(),
            weight_shortfall: shortfall,
            ext_row: Vec::new(),
            ext_row_fresh: false,
            time: 0.0,
            steps: 0,
            kernel: Kernel::detect(),
        };
        world.rebuild();
        world.evaluate_and_kick(0.0, false)?;
        world.counters.reset();
        Ok(world)
    }
}

/// The body of box `c`, checked; a body axis along a periodic world axis whose whole period
/// the box spans is its `through` axis.
fn box_body(
    c: usize,
    b: &BoxSpec,
    hertz: bool,
    domain: &crate::physics::domain::Domain,
) -> Result<Clump, PhysicsError> {
    let bad = |m: String| Err(PhysicsError::InvalidParameter(format!("box {c}: {m}")));
    if !b.half_extents.iter().all(|h| h.is_finite() && *h > 0.0) {
        return bad(format!(
            "half edges must be positive, got {:?} m",
            b.half_extents
        ));
    }
    if !(b.density.is_finite() && b.density > 0.0) {
        return bad(format!("density must be positive, got {} kg/m³", b.density));
    }
    if !b
        .centre
        .iter()
        .chain(&b.rotation)
        .chain(&b.vel)
        .chain(&b.angvel)
        .all(|v| v.is_finite())
    {
        return bad("position, rotation and velocities must be finite".into());
    }
    b.contact
        .validate(&format!("box {c}'s contact"))
        .map_err(PhysicsError::InvalidParameter)?;
    if matches!(b.contact.law, NormalLaw::HertzMindlin { .. }) != hertz {
        return bad("its contact must use the contact table's normal law".into());
    }
    let orientation = nalgebra::UnitQuaternion::from_scaled_axis(to_na(b.rotation));
    let mut body = Clump::cuboid(
        to_na(b.half_extents),
        b.density,
        to_na(b.centre),
        orientation,
        PairParams::from_props(&b.contact),
    );
    if let Some(a) = b.planar {
        let along = a < 3
            && (0..3).any(|k| {
                let e = orientation.transform_vector(&Vector3::ith_axis(k));
                (e[a].abs() - 1.0).abs() < 1e-9
            });
        if !along {
            return bad(format!(
                "plane motion about axis {a} needs a body axis along it (axes 0–2)"
            ));
        }
    }
    body.planar = b.planar;
    body.vel = to_na(b.vel);
    body.set_angular_velocity(to_na(b.angvel));
    let len = domain.len();
    if let Some(cub) = &mut body.cuboid {
        cub.through = (0..3).find(|&k| {
            let e = orientation.transform_vector(&Vector3::ith_axis(k));
            (0..3).any(|a| {
                domain.periodic[a]
                    && (e[a].abs() - 1.0).abs() < 1e-9
                    && 2.0 * cub.half[k] >= len[a] * (1.0 - 1e-9)
            })
        });
    }
    Ok(body)
}

/// A requested time step, if it is positive and at most `limit` (`detail`: which contact sets
/// the limit, for the message).
fn checked_dt(dt: f64, limit: f64, detail: impl FnOnce() -> String) -> Result<f64, PhysicsError> {
    if !(dt.is_finite() && dt > 0.0) {
        return Err(PhysicsError::InvalidParameter(format!(
            "time step must be positive, got {dt}"
        )));
    }
    if dt > limit {
        return Err(PhysicsError::TimeStepTooLarge {
            dt,
            limit,
            detail: detail(),
        });
    }
    Ok(dt)
}

/// The stability limit of the lightest contact (s) and a sentence saying which it is.
///
/// Central-difference (leapfrog) integration of a damped linear oscillator is stable for
/// `dt < (2/ω₀)(√(1+ζ²) − ζ)` with `ω₀ = √(k/m*)` (Belytschko et al., *Nonlinear Finite Elements*,
/// §6.2). The lightest pair has `m* = m_min / 2`. For Hertz–Mindlin the stiffness grows with the
/// overlap; it is taken at an overlap of 1 % of the smallest radius, larger than this engine's
/// scenes reach at their g-levels.
pub fn stability_limit(
    pair: &[PairParams],
    hertz: bool,
    min_mass: f64,
    min_radius: f64,
    pairs_of_mobile: bool,
) -> (f64, String) {
    let m_eff = if pairs_of_mobile {
        0.5 * min_mass
    } else {
        min_mass
    };
    let r_eff = if pairs_of_mobile {
        0.5 * min_radius
    } else {
        min_radius
    };
    let mut best = (f64::INFINITY, String::new());
    for q in pair {
        let k = if hertz {
            q.kn * (r_eff * 0.01 * min_radius).sqrt()
        } else {
            q.kn
        };
        let c = q.cn_abs + q.cn_ratio * (m_eff * k).sqrt();
        let zeta = c / (2.0 * (m_eff * k).sqrt());
        let limit = 2.0 * (m_eff / k).sqrt() * ((1.0 + zeta * zeta).sqrt() - zeta);
        if limit < best.0 {
            best = (
                limit,
                format!(
                    "2·√(m*/k)·(√(1+ζ²)−ζ) with m* = {m_eff:.4e} kg for the lightest pair, \
                     k = {k:.4e} N/m, ζ = {zeta:.4}"
                ),
            );
        }
    }
    best
}

/// The contacts of a world's free grains (not clump members, not frozen) at the last force
/// evaluation: see [`World::contact_census`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ContactCensus {
    /// Free grains.
    pub grains: usize,
    /// The free grains' contacts, summed over the grains (a contact between two of them
    /// counts twice).
    pub contacts_of_grains: usize,
    /// Free grains with fewer than two contacts.
    pub rattlers: usize,
    /// Contacts between two free grains.
    pub grain_contacts: usize,
    /// Contacts between a free grain and a wall.
    pub wall_contacts: usize,
    /// Contacts between a free grain and a box body.
    pub body_contacts: usize,
    /// The fabric tensor: the mean of `n ⊗ n` over the grain–grain contact normals.
    pub fabric: [[f64; 3]; 3],
    /// Mean elastic normal force of the contacts of free grains (N).
    pub mean_normal_force: f64,
    /// Mean magnitude of the unbalanced force on a free grain (N).
    pub mean_unbalanced_force: f64,
}

impl ContactCensus {
    /// Mean contacts of a free grain.
    pub fn coordination(&self) -> f64 {
        self.contacts_of_grains as f64 / self.grains.max(1) as f64
    }

    /// Mean unbalanced force over mean normal force (PFC's ratio); infinite with no contact.
    pub fn unbalanced_ratio(&self) -> f64 {
        if self.mean_normal_force > 0.0 {
            self.mean_unbalanced_force / self.mean_normal_force
        } else {
            f64::INFINITY
        }
    }

    /// The fabric's anisotropy: `√(3/2 F′:F′)` of its deviator `F′` (0 for isotropic
    /// normals, 1 for normals all along one axis).
    pub fn fabric_deviator(&self) -> f64 {
        let f = &self.fabric;
        let m = (f[0][0] + f[1][1] + f[2][2]) / 3.0;
        let mut s = 0.0;
        for (a, row) in f.iter().enumerate() {
            for (b, &x) in row.iter().enumerate() {
                let d = if a == b { x - m } else { x };
                s += d * d;
            }
        }
        (1.5 * s).sqrt()
    }
}

/// A state computed elsewhere for [`World::adopt_state`], each vector in the order of `ids`.
pub(crate) struct AdoptedState {
    /// Persistent id of each row.
    pub ids: Vec<u32>,
    pub pos: Vec<V3>,
    pub vel: Vec<V3>,
    pub angvel: Vec<V3>,
    pub force: Vec<V3>,
    pub torque: Vec<V3>,
    pub time: f64,
    pub steps: u64,
    /// Tangential history by (id, partner id), from the first one's side.
    pub pairs: std::collections::HashMap<(u32, u32), V3>,
    /// Tangential history by (id, wall).
    pub walls: Vec<(u32, u32, V3)>,
    /// Tangential history of grain–box-body contacts by (id, clump).
    pub bodies: Vec<(u32, u32, V3)>,
    pub touching_pairs: usize,
    pub wall_contacts: usize,
    /// Each clump's state, in the world's order.
    pub clumps: Vec<AdoptedClump>,
}

/// The motion computed elsewhere for [`World::adopt_motion`], each vector in the order of
/// `ids`: what the coupling reads between two fluid steps, without the contacts.
pub(crate) struct AdoptedMotion<'a> {
    /// Persistent id of each row.
    pub ids: &'a [u32],
    pub pos: Vec<V3>,
    pub vel: Vec<V3>,
    pub angvel: Vec<V3>,
    pub time: f64,
    pub steps: u64,
    pub touching_pairs: usize,
    pub wall_contacts: usize,
    /// Each clump's state, in the world's order.
    pub clumps: Vec<AdoptedClump>,
}

/// A clump's state for [`World::adopt_state`].
pub(crate) struct AdoptedClump {
    pub pos: V3,
    pub vel: V3,
    /// Body to world, quaternion x, y, z, w.
    pub orientation: [f64; 4],
    pub ang_mom_body: V3,
    pub force: V3,
    pub torque: V3,
    /// A box body's contacts with grains at the last evaluation: their force and torque
    /// about its centre, and how many touch (zero for a clump of spheres).
    pub contact_force: V3,
    pub contact_torque: V3,
    pub contacts: usize,
}

/// A DEM world.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct World {
    params: DemParams,
    dt: f64,
    skin: f64,
    max_radius: f64,
    stability_limit: f64,
    /// (Hertz, ratio damping, rolling resistance): picks the kernel.
    law: (bool, bool, bool),
    /// The spheres (free particles, frozen ones, clump members).
    pub particles: ParticleSet,
    contacts: ContactTable,
    pair: Vec<PairParams>,
    walls: Vec<Wall>,
    wall_reaction: Vec<V3>,
    /// The rigid clumps.
    pub clumps: Vec<Clump>,
    list: NeighborList,
    wall_list: WallList,
    /// The grains near each box body, with their contacts' history.
    body_list: BodyList,
    /// Each clump's load from its box contacts at the last evaluation: force (N), torque
    /// about its centre (N·m); empty without box bodies.
    body_load: Vec<(Vector3<f64>, Vector3<f64>)>,
    touching: usize,
    /// Set when the free particles already had the next step's first half (see
    /// [`World::run`]): their largest squared displacement since the last build.
    pre_drifted: Option<f64>,
    /// Per-stage timers and counts.
    pub counters: Counters,
    /// External force on each particle by persistent id (N), held until changed (the fluid's
    /// drag and pressure force); empty when there is none.
    ext_force: Vec<V3>,
    /// Per persistent id, a sphere's own mass minus the mass it integrates with (kg, ≤ 0; see
    /// [`WorldBuilder::set_inertia_floor`]); empty when no sphere is scaled. Gravity enters the
    /// kick as an acceleration, which gives a scaled sphere the weight of its integration
    /// mass; this much times gravity is added to its external force to leave it its own.
    #[serde(default)]
    weight_shortfall: Vec<f64>,
    /// `ext_force` in storage order, plus the weight shortfall's force, which the kick reads
    /// row by row (a look-up by id in every step was a random access per particle, 8 % of
    /// el-shamy's rise). Gathered again before the next kick whenever the forces, gravity (with
    /// a shortfall) or the storage order change (a rebuild's re-sort); not part of the state, so a world read from a checkpoint gathers it first.
    #[serde(skip)]
    ext_row: Vec<V3>,
    #[serde(skip)]
    ext_row_fresh: bool,
    time: f64,
    steps: u64,
    /// The instruction set of the force pass, the kick and the list build: not part of the
    /// state (every kernel gives bitwise the same results), so a checkpoint leaves it out and a
    /// resumed world takes the widest its CPU has.
    #[serde(skip, default = "Kernel::detect")]
    kernel: Kernel,
}

macro_rules! dispatch {
    ($law:expr, $f:ident ( $($arg:expr),* )) => {
        match $law {
            (false, false, false) => $f::<false, false, false>($($arg),*),
            (false, false, true) => $f::<false, false, true>($($arg),*),
            (false, true, false) => $f::<false, true, false>($($arg),*),
            (false, true, true) => $f::<false, true, true>($($arg),*),
            (true, false, false) => $f::<true, false, false>($($arg),*),
            (true, false, true) => $f::<true, false, true>($($arg),*),
            (true, true, false) => $f::<true, true, false>($($arg),*),
            (true, true, true) => $f::<true, true, true>($($arg),*),
        }
    };
}

impl World {
    /// Advances the world by one time step.
    pub fn step(&mut self) -> Result<(), PhysicsError> {
        self.step_inner(false)
    }

    /// The instruction set the force pass, the kick and the list build run on.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Runs the force pass, the kick and the list build on `kernel`, or on the widest one this
    /// CPU has where it lacks `kernel`'s instructions; returns the one that will run. Results
    /// are bitwise the same with every kernel (see [`Kernel`]); this is for measuring them side
    /// by side.
    pub fn set_kernel(&mut self, kernel: Kernel) -> Kernel {
        self.kernel = kernel.min(Kernel::detect());
        self.kernel
    }

    /// Runs `n` steps. Bitwise the same as `n` calls of [`World::step`], but each step's second
    /// half kick and the next step's first half kick and drift share one pass over the
    /// particles.
    pub fn run(&mut self, n: u64) -> Result<(), PhysicsError> {
        for k in 0..n {
            self.step_inner(k + 1 < n)?;
        }
        Ok(())
    }

    /// One step; with `fuse_next`, free particles also get the first half of the next step
    /// (which must then follow without changes to the world in between).
    fn step_inner(&mut self, fuse_next: bool) -> Result<(), PhysicsError> {
        let dt = self.dt;
        let h = 0.5 * dt;
        let t = Instant::now();

        // 1. half kick + drift of free particles, with the displacement since the last build.
        let mut max_d2 = match self.pre_drifted.take() {
            Some(m) => m,
            None => self.first_half(),
        };
        for c in &mut self.clumps {
            c.kick(h);
            c.drift(dt);
        }
        max_d2 = max_d2.max(self.place_members());
        max_d2 = max_d2.max(self.body_list.moved2(&self.clumps));
        let t = lap(&mut self.counters.integrate_time, t);
        if max_d2.is_nan() || max_d2 == f64::INFINITY {
            return Err(PhysicsError::NonFinite {
                step: self.steps,
                time: self.time,
            });
        }

        // 2. neighbours
        if max_d2 > 0.25 * self.skin * self.skin {
            self.rebuild();
            lap(&mut self.counters.neighbor_time, t);
        }

        // 3-4. forces and the second half kick
        self.evaluate_and_kick(h, fuse_next)?;
        self.steps += 1;
        self.counters.steps += 1;
        self.time += dt;
        Ok(())
    }

    /// First half kick and drift of the free particles; returns their largest squared
    /// displacement since the last neighbour build (+∞ for a non-finite one).
    fn first_half(&mut self) -> f64 {
        let dt = self.dt;
        let h = 0.5 * dt;
        let g = self.params.gravity;
        let ps = &mut self.particles;
        let pos_at_build = &self.list.pos_at_build;
        let chunk = chunk_rows(ps.len());
        ps.shape
            .par_chunks_mut(chunk)
            .zip(ps.motion.par_chunks_mut(chunk))
            .zip(ps.load.par_chunks(chunk))
            .zip(ps.clump.par_chunks(chunk))
            .zip(pos_at_build.par_chunks(chunk))
            .map(|((((shape, motion), load), clump), built)| {
                let mut m = 0.0f64;
                for k in 0..shape.len() {
                    let mo = &mut motion[k];
                    if clump[k] == NO_CLUMP && mo.inv_mass > 0.0 {
                        kick_drift(mo, &load[k], &mut shape[k], built[k], g, h, dt, &mut m);
                    }
                }
                m
            })
            .reduce(|| 0.0, f64::max)
    }

    fn rebuild(&mut self) {
        // A clump that drifted more than one and a half periods out of the box along a
        // periodic axis comes back by whole periods (physically the same place): the list
        // encodes a pair's periodic shift in ±2 periods, which its members' unwrapped
        // positions must stay near. Not sooner: a clump centred on a face (a structure that
        // spans a periodic width) would jump to and fro, and each jump rounds its position
        // differently.
        let dom = &self.params.domain;
        let len = dom.len();
        let mut moved = false;
        for c in &mut self.clumps {
            for a in 0..3 {
                let slack = 1.5 * len[a];
                if dom.periodic[a]
                    && (c.pos[a] < dom.lo[a] - slack || c.pos[a] >= dom.hi[a] + slack)
                {
                    let k = ((c.pos[a] - dom.lo[a]) / len[a]).floor();
                    if k.is_finite() {
                        c.pos[a] -= k * len[a];
                        moved = true;
                    }
                }
            }
        }
        if moved {
            self.place_members();
        }
        let old_walls = self.wall_list.history_by_id(&self.particles.id);
        let old_bodies = self.body_list.history_by_id(&self.particles.id);
        self.rebuild_pair_list();
        self.rebuild_wall_list(&old_walls);
        let ps = &self.particles;
        self.body_list.rebuild(
            &ps.shape,
            &ps.clump,
            &ps.id,
            &self.clumps,
            &self.params.domain,
            self.skin,
            &old_bodies,
        );
        // The re-sort moved the rows.
        self.ext_row_fresh = false;
        self.counters.neighbor_rebuilds += 1;
    }

    /// Re-sorts the particles and rebuilds the pair list, carrying the history over.
    fn rebuild_pair_list(&mut self) {
        self.list.rebuild(
            &mut self.particles,
            &self.params.domain,
            self.skin,
            self.max_radius,
            self.kernel,
        );
    }

    /// Lists the particles near each wall, with the history of `old` (by persistent id, wall).
    fn rebuild_wall_list(&mut self, old: &[(u32, u32, V3)]) {
        let ps = &self.particles;
        self.wall_list
            .rebuild(&ps.shape, &ps.motion, &ps.id, &self.walls, self.skin, old);
    }

    /// Places clump members from their bodies' poses; returns their largest squared displacement
    /// since the last neighbour build.
    fn place_members(&mut self) -> f64 {
        let mut m = 0.0f64;
        let ps = &mut self.particles;
        for c in &self.clumps {
            let w = c.angular_velocity();
            for mem in &c.members {
                let k = ps.index_of[mem.id.0 as usize] as usize;
                let r = c.orientation.transform_vector(&mem.offset);
                ps.shape[k].pos = from_na(&(c.pos + r));
                ps.motion[k].vel = from_na(&(c.vel + w.cross(&r)));
                ps.motion[k].angvel = from_na(&w);
                if let Some(b) = self.list.pos_at_build.get(k) {
                    let d2 = norm2(sub(ps.shape[k].pos, *b));
                    m = if d2.is_nan() {
                        f64::INFINITY
                    } else {
                        m.max(d2)
                    };
                }
            }
        }
        m
    }

    /// Contact forces, wall forces, gravity and local damping into every load, reduction of
    /// members' loads to their clumps, then the half kick `h` (0 to evaluate only).
    fn evaluate_and_kick(&mut self, h: f64, fuse_next: bool) -> Result<(), PhysicsError> {
        let t = Instant::now();
        let nmat = self.contacts.materials();
        let law = self.law;
        let dt = self.dt;
        self.touching = dispatch!(
            law,
            pair_forces(
                &mut self.list,
                &mut self.particles,
                &self.pair,
                nmat,
                dt,
                self.kernel
            )
        );
        self.wall_reaction = dispatch!(
            law,
            wall_pass(
                &mut self.wall_list,
                &self.walls,
                &self.pair,
                nmat,
                &mut self.particles,
                dt
            )
        );
        if !self.body_list.entries.is_empty() || !self.body_load.is_empty() {
            dispatch!(
                law,
                body_pass(
                    &mut self.body_list,
                    &self.clumps,
                    &mut self.particles,
                    &self.params.domain,
                    dt,
                    &mut self.body_load
                )
            );
        }
        let t = lap(&mut self.counters.contact_time, t);
        if !self.ext_row_fresh {
            let (row, by_id) = (&mut self.ext_row, &self.ext_force);
            row.clear();
            let (short, g) = (&self.weight_shortfall, self.params.gravity);
            if !short.is_empty() {
                row.extend(self.particles.id.iter().map(|id| {
                    let f = by_id.get(id.0 as usize).copied().unwrap_or(ZERO);
                    axpy(f, g, short[id.0 as usize])
                }));
            } else if !by_id.is_empty() {
                row.extend(self.particles.id.iter().map(|id| by_id[id.0 as usize]));
            }
            self.ext_row_fresh = true;
        }
        let (ok, max_d2) = kick(
            &mut self.particles,
            &self.ext_row,
            &self.list.pos_at_build,
            self.params.gravity,
            self.params.local_damping,
            h,
            if fuse_next { self.dt } else { 0.0 },
            self.kernel,
        );
        if fuse_next {
            self.pre_drifted = Some(max_d2);
        }
        self.reduce_clumps(h);
        lap(&mut self.counters.integrate_time, t);
        if ok {
            Ok(())
        } else {
            Err(PhysicsError::NonFinite {
                step: self.steps,
                time: self.time,
            })
        }
    }

    fn reduce_clumps(&mut self, h: f64) {
        let g = to_na(self.params.gravity);
        let alpha = self.params.local_damping;
        let ps = &self.particles;
        for (k, c) in self.clumps.iter_mut().enumerate() {
            let (mut f, mut t) = self
                .body_load
                .get(k)
                .copied()
                .unwrap_or((Vector3::zeros(), Vector3::zeros()));
            for mem in &c.members {
                let k = ps.index_of[mem.id.0 as usize] as usize;
                let l = &ps.load[k];
                let r = to_na(ps.shape[k].pos) - c.pos;
                let fm = to_na(l.force);
                f += fm;
                t += r.cross(&fm) + to_na(l.torque);
            }
            f += g * c.mass + c.ext_force;
            t += c.ext_torque;
            if alpha > 0.0 {
                let w = c.angular_velocity();
                for k in 0..3 {
                    f[k] -= alpha * f[k].abs() * c.vel[k].signum() * (c.vel[k] != 0.0) as u8 as f64;
                    t[k] -= alpha * t[k].abs() * w[k].signum() * (w[k] != 0.0) as u8 as f64;
                }
            }
            c.force = f;
            c.torque = t;
            c.kick(h);
        }
        if h != 0.0 && !self.clumps.is_empty() {
            // Members move with their body at the end of the step too (for outputs and energy).
            let ps = &mut self.particles;
            for c in &self.clumps {
                let w = c.angular_velocity();
                for mem in &c.members {
                    let k = ps.index_of[mem.id.0 as usize] as usize;
                    let r = to_na(ps.shape[k].pos) - c.pos;
                    ps.motion[k].vel = from_na(&(c.vel + w.cross(&r)));
                    ps.motion[k].angvel = from_na(&w);
                }
            }
        }
    }

    // ---- inspection -------------------------------------------------------------------------

    /// Sets the external force on every particle, by persistent id (N); held over the
    /// following steps until changed. An empty vector removes them. Clump members and frozen
    /// particles ignore theirs (a clump takes [`Clump::ext_force`]).
    pub fn set_particle_forces(&mut self, f: Vec<V3>) -> Result<(), PhysicsError> {
        if !f.is_empty() && f.len() != self.particles.len() {
            return Err(PhysicsError::InvalidParameter(format!(
                "{} particle forces given for {} particles",
                f.len(),
                self.particles.len()
            )));
        }
        self.ext_force = f;
        self.ext_row_fresh = false;
        Ok(())
    }

    /// The external force on each particle by persistent id (N); empty when there is none.
    pub fn particle_forces(&self) -> &[V3] {
        &self.ext_force
    }

    /// Time step (s).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// Stability limit the step was checked against (s).
    pub fn stability_limit(&self) -> f64 {
        self.stability_limit
    }

    /// Changes the time step from the next step on (s), for a study of the step from one saved
    /// state. Refused above the stability limit the world was built with.
    pub fn set_dt(&mut self, dt: f64) -> Result<(), PhysicsError> {
        self.dt = checked_dt(dt, self.stability_limit, || {
            "the limit of this world's lightest, stiffest contact".to_string()
        })?;
        Ok(())
    }

    /// Verlet skin (m).
    pub fn skin(&self) -> f64 {
        self.skin
    }

    /// Simulated time (s).
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Global parameters.
    pub fn params(&self) -> &DemParams {
        &self.params
    }

    /// Changes gravity (m/s²), e.g. to spin the centrifuge up to N g.
    pub fn set_gravity(&mut self, g: V3) {
        let change = sub(g, self.params.gravity);
        self.params.gravity = g;
        if !self.weight_shortfall.is_empty() {
            // a scaled sphere's weight correction follows gravity: in the forces to come, and
            // in the stored load the next first half kick uses
            self.ext_row_fresh = false;
            let ps = &mut self.particles;
            for (k, id) in ps.id.iter().enumerate() {
                let short = self.weight_shortfall[id.0 as usize];
                if short != 0.0 {
                    ps.load[k].force = axpy(ps.load[k].force, change, short);
                }
            }
        }
    }

    /// Changes the local damping coefficient (preparation stages on, production off).
    pub fn set_local_damping(&mut self, alpha: f64) {
        self.params.local_damping = alpha.clamp(0.0, 0.99);
    }

    /// The walls.
    pub fn walls(&self) -> &[Wall] {
        &self.walls
    }

    /// Force the particles exerted on each wall at the last evaluation (N).
    pub fn wall_reactions(&self) -> &[V3] {
        &self.wall_reaction
    }

    /// Touching particle–particle pairs at the last evaluation.
    pub fn touching_pairs(&self) -> usize {
        self.touching
    }

    /// Touching particle–wall contacts at the last evaluation.
    pub fn wall_contacts(&self) -> usize {
        self.wall_list.touching
    }

    /// Grain–box-body contacts touching at the last evaluation.
    pub fn body_contacts(&self) -> usize {
        self.body_list.touching
    }

    /// The load of a body's box contacts at the last evaluation: the force (N) and the torque
    /// about its centre (N·m) the grains exert on it (zero for a clump of spheres).
    pub fn body_contact_load(&self, id: ClumpId) -> (Vector3<f64>, Vector3<f64>) {
        self.body_load
            .get(id.0 as usize)
            .copied()
            .unwrap_or((Vector3::zeros(), Vector3::zeros()))
    }

    /// The grains (spheres that are not clump members, frozen ones included) whose centre is
    /// inside a box body: none in a sound simulation, since a grain that reached the inside
    /// would have passed through the body.
    pub fn grains_inside_bodies(&self) -> usize {
        let ps = &self.particles;
        (0..ps.len())
            .filter(|&k| ps.clump[k] == NO_CLUMP)
            .filter(|&k| {
                self.clumps.iter().any(|c| {
                    c.cuboid.as_ref().is_some_and(|cub| {
                        let p = in_body_frame(c, ps.shape[k].pos, &self.params.domain);
                        box_distance(&p, &cub.half) < 0.0
                    })
                })
            })
            .count()
    }

    /// Listed neighbour pairs.
    pub fn listed_pairs(&self) -> usize {
        self.list.entries()
    }

    /// The listed neighbour pairs of the last build, by persistent id: each pair once, with the
    /// periodic shift (m) added to the second particle's position to bring it next to the
    /// first. For checking the list against a search of every pair.
    pub fn listed_pairs_by_id(&self) -> Vec<(ParticleId, ParticleId, V3)> {
        let ids = &self.particles.id;
        (0..self.particles.len())
            .flat_map(|i| {
                let row = self.list.row_start[i] as usize..self.list.row_start[i + 1] as usize;
                row.map(move |k| {
                    let (j, shift) = self.list.partner_of(k);
                    (ids[i], ids[j], shift)
                })
            })
            .collect()
    }

    /// Every listed particle pair by storage index, with the tangential history of the
    /// contact from the first one's side (zero for a pair not touching at the last
    /// evaluation): what a device backend needs to carry the contacts over.
    pub(crate) fn listed_pairs_with_history(&self) -> Vec<(usize, usize, V3)> {
        (0..self.particles.len())
            .flat_map(|i| {
                let row = self.list.row_start[i] as usize..self.list.row_start[i + 1] as usize;
                row.map(move |k| (i, self.list.partner_of(k).0, self.list.history(i, k)))
            })
            .collect()
    }

    /// Takes over a state computed elsewhere (a device run of this world): for each particle
    /// by persistent id its position, velocity, angular velocity and load (as the last kick
    /// used it), the time and the step count, and the contacts' tangential history, pairs by
    /// (id, partner id) from the first one's side and walls by (id, wall). Rebuilds the
    /// neighbour and wall lists with that history, so that the next step goes on as the
    /// device's would have.
    pub(crate) fn adopt_state(&mut self, s: AdoptedState) -> Result<(), PhysicsError> {
        let loads: Vec<(V3, V3)> = s.clumps.iter().map(|a| (a.force, a.torque)).collect();
        self.adopt_motion(AdoptedMotion {
            ids: &s.ids,
            pos: s.pos,
            vel: s.vel,
            angvel: s.angvel,
            time: s.time,
            steps: s.steps,
            touching_pairs: s.touching_pairs,
            wall_contacts: s.wall_contacts,
            clumps: s.clumps,
        })?;
        for (c, (f, t)) in self.clumps.iter_mut().zip(loads) {
            c.force = Vector3::from(f);
            c.torque = Vector3::from(t);
        }
        let ps = &mut self.particles;
        for (r, &id) in s.ids.iter().enumerate() {
            let k = ps.index_of[id as usize] as usize;
            ps.load[k].force = s.force[r];
            ps.load[k].torque = s.torque[r];
        }
        let mut walls = s.walls;
        walls.sort_by_key(|a| (a.0, a.1));
        let mut bodies = s.bodies;
        bodies.sort_by_key(|a| (a.0, a.1));
        let body_contacts = self.body_list.touching;
        self.rebuild_pair_list();
        self.list.install_history(&self.particles.id, &s.pairs);
        self.rebuild_wall_list(&walls);
        let ps = &self.particles;
        self.body_list.rebuild(
            &ps.shape,
            &ps.clump,
            &ps.id,
            &self.clumps,
            &self.params.domain,
            self.skin,
            &bodies,
        );
        self.body_list.touching = body_contacts;
        self.wall_list.touching = s.wall_contacts;
        self.touching = s.touching_pairs;
        self.ext_row_fresh = false;
        self.counters.neighbor_rebuilds += 1;
        Ok(())
    }

    /// Takes over the motion of a device run of this world between two hand-overs: each
    /// particle's position, velocity and angular velocity by persistent id, each clump's
    /// pose, velocity and angular momentum, the time, the step count and the contact counts.
    /// The lists and springs are left as they were: the world is read (by the coupling, the
    /// probes, the outputs), not stepped, until [`World::adopt_state`] hands it everything.
    pub(crate) fn adopt_motion(&mut self, m: AdoptedMotion<'_>) -> Result<(), PhysicsError> {
        let n = self.particles.len();
        if m.ids.len() != n || m.clumps.len() != self.clumps.len() {
            return Err(PhysicsError::InvalidParameter(format!(
                "a device state of {} particles and {} clumps for a world of {n} and {}",
                m.ids.len(),
                m.clumps.len(),
                self.clumps.len()
            )));
        }
        self.adopt_clumps(&m.clumps);
        let ps = &mut self.particles;
        for (r, &id) in m.ids.iter().enumerate() {
            let k = ps.index_of[id as usize] as usize;
            ps.shape[k].pos = m.pos[r];
            ps.motion[k].vel = m.vel[r];
            ps.motion[k].angvel = m.angvel[r];
        }
        self.time = m.time;
        self.steps = m.steps;
        self.pre_drifted = None;
        self.touching = m.touching_pairs;
        self.wall_list.touching = m.wall_contacts;
        Ok(())
    }

    /// Takes a device's clumps (pose, velocity, angular momentum, a box body's contacts) and
    /// not its particles: a coupled step that needs the bodies' poses while the grains stay
    /// on the device. The clumps' members and every other particle keep their last adopted
    /// state until the next [`World::adopt_motion`].
    pub(crate) fn adopt_bodies(&mut self, clumps: &[AdoptedClump]) -> Result<(), PhysicsError> {
        if clumps.len() != self.clumps.len() {
            return Err(PhysicsError::InvalidParameter(format!(
                "a device state of {} clumps for a world of {}",
                clumps.len(),
                self.clumps.len()
            )));
        }
        self.adopt_clumps(clumps);
        self.pre_drifted = None;
        Ok(())
    }

    /// Takes a device's time and step count (the steps it ran on this world's behalf).
    pub(crate) fn adopt_clock(&mut self, time: f64, steps: u64) {
        self.time = time;
        self.steps = steps;
        self.pre_drifted = None;
    }

    fn adopt_clumps(&mut self, clumps: &[AdoptedClump]) {
        for (c, a) in self.clumps.iter_mut().zip(clumps) {
            let q = a.orientation;
            c.pos = Vector3::from(a.pos);
            c.vel = Vector3::from(a.vel);
            c.orientation = nalgebra::UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(
                q[3], q[0], q[1], q[2],
            ));
            c.ang_mom_body = Vector3::from(a.ang_mom_body);
        }
        if self.clumps.iter().any(|c| c.cuboid.is_some()) {
            self.body_load = clumps
                .iter()
                .map(|a| {
                    (
                        Vector3::from(a.contact_force),
                        Vector3::from(a.contact_torque),
                    )
                })
                .collect();
            self.body_list.touching = clumps.iter().map(|a| a.contacts).sum();
        }
    }

    /// Every particle–wall entry by (storage index, wall) with its tangential history.
    pub(crate) fn wall_histories(&self) -> Vec<(usize, usize, V3)> {
        self.wall_list
            .entries
            .iter()
            .zip(&self.wall_list.hist)
            .map(|(&(i, w), &h)| (i as usize, w as usize, h))
            .collect()
    }

    /// The compiled contact table (materials × materials, row-major) and its law flags
    /// (Hertz, ratio damping, rolling resistance).
    pub(crate) fn pair_table(&self) -> (&[PairParams], usize, (bool, bool, bool)) {
        (&self.pair, self.contacts.materials(), self.law)
    }

    /// The largest particle radius (m).
    pub(crate) fn max_radius(&self) -> f64 {
        self.max_radius
    }

    /// The external force on each storage row (N), without inertia scaling's weight
    /// correction; empty when none is set.
    pub(crate) fn external_forces_by_row(&self) -> Vec<V3> {
        self.by_row(&self.ext_force)
    }

    /// Per storage row, a sphere's own mass minus the mass it integrates with (kg, ≤ 0: see
    /// [`WorldBuilder::set_inertia_floor`]); empty when no sphere is scaled.
    pub(crate) fn weight_shortfall_by_row(&self) -> Vec<f64> {
        self.by_row(&self.weight_shortfall)
    }

    /// A per-id field in storage order (empty stays empty).
    fn by_row<T: Copy>(&self, by_id: &[T]) -> Vec<T> {
        if by_id.is_empty() {
            return Vec::new();
        }
        self.particles
            .id
            .iter()
            .map(|id| by_id[id.0 as usize])
            .collect()
    }

    /// Each clump's load from its box contacts at the last evaluation (force, torque about its
    /// centre; empty without box bodies).
    pub(crate) fn body_loads(&self) -> &[(Vector3<f64>, Vector3<f64>)] {
        &self.body_load
    }

    /// Every grain–box-body entry by (storage index, clump) with its tangential history.
    pub(crate) fn body_histories(&self) -> Vec<(usize, usize, V3)> {
        self.body_list
            .entries
            .iter()
            .zip(&self.body_list.hist)
            .map(|(&(i, k), &h)| (i as usize, k as usize, h))
            .collect()
    }

    /// Kinetic energy of everything that moves, translation and rotation (J), with every
    /// sphere's own mass (not a scaled integration mass).
    pub fn kinetic_energy(&self) -> f64 {
        let spheres = if self.weight_shortfall.is_empty() {
            self.particles.kinetic_energy_translational()
                + self.particles.kinetic_energy_rotational()
        } else {
            let ps = &self.particles;
            let mut e = 0.0;
            for (id, &k) in ps.index_of.iter().enumerate() {
                let (k, mo) = (k as usize, &ps.motion[k as usize]);
                if ps.clump[k] != NO_CLUMP || mo.inv_mass == 0.0 {
                    continue;
                }
                // own mass over integration mass, for the mass and the moment of inertia
                let share = 1.0 + self.weight_shortfall[id] * mo.inv_mass;
                e += 0.5 * share * norm2(mo.vel) / mo.inv_mass;
                if mo.inv_inertia > 0.0 {
                    e += 0.5 * share * norm2(mo.angvel) / mo.inv_inertia;
                }
            }
            e
        };
        spheres + self.clumps.iter().map(Clump::kinetic_energy).sum::<f64>()
    }

    /// How many spheres integrate with a scaled mass, and the mass added to them (kg).
    pub fn inertia_scaled(&self) -> (usize, f64) {
        let n = self.weight_shortfall.iter().filter(|&&s| s < 0.0).count();
        (n, -self.weight_shortfall.iter().sum::<f64>())
    }

    /// Gravitational potential energy `−m g·x` of free particles and clumps (J).
    pub fn potential_energy(&self) -> f64 {
        let g = self.params.gravity;
        let ps = &self.particles;
        let mut e = 0.0;
        for (id, &k) in ps.index_of.iter().enumerate() {
            let k = k as usize;
            let im = ps.motion[k].inv_mass;
            if ps.clump[k] == NO_CLUMP && im > 0.0 {
                match self.weight_shortfall.get(id) {
                    Some(&own) if own != 0.0 => e -= dot(g, ps.shape[k].pos) * (1.0 / im + own),
                    _ => e -= dot(g, ps.shape[k].pos) / im,
                }
            }
        }
        e - self
            .clumps
            .iter()
            .map(|c| c.mass * dot(g, from_na(&c.pos)))
            .sum::<f64>()
    }

    /// Elastic energy stored in all contacts, particle pairs and walls (J).
    pub fn elastic_energy(&self) -> f64 {
        let ps = &self.particles;
        let nmat = self.contacts.materials();
        let hertz = self.law.0;
        let mut e = 0.0;
        for i in 0..ps.len() {
            for k in self.list.row_start[i] as usize..self.list.row_start[i + 1] as usize {
                let (j, d) = self.list.separation(ps, i, k);
                let (ri, rj) = (ps.shape[i].radius, ps.shape[j].radius);
                let delta = ri + rj - norm2(d).sqrt();
                if delta > 0.0 {
                    let p =
                        &self.pair[ps.material[i].0 as usize * nmat + ps.material[j].0 as usize];
                    e += elastic_energy(
                        p,
                        hertz,
                        delta,
                        ri * rj / (ri + rj),
                        self.list.history(i, k),
                    );
                }
            }
        }
        for (&(i, w), &hist) in self.wall_list.entries.iter().zip(&self.wall_list.hist) {
            let (i, wall) = (i as usize, &self.walls[w as usize]);
            let delta = ps.shape[i].radius - wall.distance(ps.shape[i].pos);
            if delta > 0.0 {
                let p = &self.pair[ps.material[i].0 as usize * nmat + wall.material.0 as usize];
                e += elastic_energy(p, hertz, delta, ps.shape[i].radius, hist);
            }
        }
        e + body_elastic_energy(
            &self.body_list,
            &self.clumps,
            ps,
            &self.params.domain,
            hertz,
        )
    }

    /// The contacts of the free grains at the last force evaluation, with the static
    /// (elastic) part of each contact's force: the count of each grain's contacts (grains,
    /// structure members and walls), the contact-normal fabric of the grain–grain contacts,
    /// the mean normal force of the contacts and the mean unbalanced force on a grain (the
    /// elastic contact forces, its own weight and its external force). The unbalanced over
    /// the normal force is PFC's equilibrium ratio.
    pub fn contact_census(&self) -> ContactCensus {
        if self.law.0 {
            self.census::<true>()
        } else {
            self.census::<false>()
        }
    }

    fn census<const HERTZ: bool>(&self) -> ContactCensus {
        let ps = &self.particles;
        let nmat = self.contacts.materials();
        let free = |k: usize| ps.clump[k] == NO_CLUMP && ps.motion[k].inv_mass > 0.0;
        let mut net = vec![ZERO; ps.len()];
        let mut count = vec![0u32; ps.len()];
        let mut c = ContactCensus::default();
        let mut normal_sum = 0.0;
        let mut contacts = 0usize;
        for i in 0..ps.len() {
            for k in self.list.row_start[i] as usize..self.list.row_start[i + 1] as usize {
                let (j, d) = self.list.separation(ps, i, k);
                if !free(i) && !free(j) {
                    continue;
                }
                let (ri, rj) = (ps.shape[i].radius, ps.shape[j].radius);
                let dist = norm2(d).sqrt();
                let delta = ri + rj - dist;
                if delta <= 0.0 || dist == 0.0 {
                    continue;
                }
                let n = scale(d, 1.0 / dist);
                let p = &self.pair[ps.material[i].0 as usize * nmat + ps.material[j].0 as usize];
                let out = contact_force::<HERTZ, false, false>(
                    p,
                    0.0,
                    n,
                    delta,
                    ZERO,
                    ri * rj / (ri + rj),
                    0.0,
                    ZERO,
                    self.list.history(i, k),
                );
                net[i] = add(net[i], out.force);
                net[j] = sub(net[j], out.force);
                count[i] += 1;
                count[j] += 1;
                normal_sum += -dot(out.force, n);
                contacts += 1;
                if free(i) && free(j) {
                    c.grain_contacts += 1;
                    for a in 0..3 {
                        for b in 0..3 {
                            c.fabric[a][b] += n[a] * n[b];
                        }
                    }
                }
            }
        }
        for (&(i, w), &hist) in self.wall_list.entries.iter().zip(&self.wall_list.hist) {
            let (i, wall) = (i as usize, &self.walls[w as usize]);
            let r = ps.shape[i].radius;
            let delta = r - wall.distance(ps.shape[i].pos);
            if delta <= 0.0 || !free(i) {
                continue;
            }
            let n = scale(wall.normal, -1.0);
            let p = &self.pair[ps.material[i].0 as usize * nmat + wall.material.0 as usize];
            let out =
                contact_force::<HERTZ, false, false>(p, 0.0, n, delta, ZERO, r, 0.0, ZERO, hist);
            net[i] = add(net[i], out.force);
            count[i] += 1;
            normal_sum += -dot(out.force, n);
            contacts += 1;
            c.wall_contacts += 1;
        }
        for (&(i, k), &hist) in self.body_list.entries.iter().zip(&self.body_list.hist) {
            let (i, body) = (i as usize, &self.clumps[k as usize]);
            let Some(cub) = &body.cuboid else { continue };
            let r = ps.shape[i].radius;
            let p = in_body_frame(body, ps.shape[i].pos, &self.params.domain);
            let Some(hit) = sphere_box(&p, &cub.half, r, cub.through) else {
                continue;
            };
            if !free(i) {
                continue;
            }
            let n = from_na(&body.orientation.transform_vector(&hit.normal));
            let out = contact_force::<HERTZ, false, false>(
                &cub.contact,
                0.0,
                n,
                hit.overlap,
                ZERO,
                r,
                0.0,
                ZERO,
                hist,
            );
            net[i] = add(net[i], out.force);
            count[i] += 1;
            normal_sum += -dot(out.force, n);
            contacts += 1;
            c.body_contacts += 1;
        }
        if c.grain_contacts > 0 {
            let inv = 1.0 / c.grain_contacts as f64;
            for row in &mut c.fabric {
                for x in row {
                    *x *= inv;
                }
            }
        }
        let g = self.params.gravity;
        let mut unbalanced = 0.0;
        for k in 0..ps.len() {
            if !free(k) {
                continue;
            }
            let id = ps.id[k].0 as usize;
            let own =
                1.0 / ps.motion[k].inv_mass + self.weight_shortfall.get(id).copied().unwrap_or(0.0);
            let mut f = axpy(net[k], g, own);
            if let Some(e) = self.ext_force.get(id) {
                f = add(f, *e);
            }
            unbalanced += norm2(f).sqrt();
            c.grains += 1;
            c.contacts_of_grains += count[k] as usize;
            if count[k] < 2 {
                c.rattlers += 1;
            }
        }
        if c.grains > 0 {
            c.mean_unbalanced_force = unbalanced / c.grains as f64;
        }
        if contacts > 0 {
            c.mean_normal_force = normal_sum / contacts as f64;
        }
        c
    }

    /// A hash of every particle's position and velocity (bit patterns, in persistent-id order)
    /// and every clump's pose and momenta: equal hashes mean bitwise-equal states.
    pub fn state_hash(&self) -> u64 {
        let ps = &self.particles;
        let mut h = xxhash_rust::xxh3::Xxh3::new();
        for &k in &ps.index_of {
            let k = k as usize;
            for v in ps.shape[k]
                .pos
                .iter()
                .chain(&ps.motion[k].vel)
                .chain(&ps.motion[k].angvel)
            {
                h.update(&v.to_bits().to_le_bytes());
            }
        }
        for c in &self.clumps {
            let q = c.orientation.coords;
            for v in c
                .pos
                .iter()
                .chain(c.vel.iter())
                .chain(c.ang_mom_body.iter())
                .chain(q.iter())
            {
                h.update(&v.to_bits().to_le_bytes());
            }
        }
        h.digest()
    }

    /// Mutable access to a clump (to set its external loads).
    pub fn clump_mut(&mut self, id: ClumpId) -> &mut Clump {
        &mut self.clumps[id.0 as usize]
    }

    /// A body's extent in its own frame: the corners (lowest, highest) of the box of a box
    /// body, or of the box bounding a clump's member spheres.
    pub fn body_extent(&self, id: ClumpId) -> (Vector3<f64>, Vector3<f64>) {
        let c = &self.clumps[id.0 as usize];
        if let Some(cub) = &c.cuboid {
            return (-cub.half, cub.half);
        }
        let ps = &self.particles;
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for m in &c.members {
            let r = ps.shape[ps.index_of[m.id.0 as usize] as usize].radius;
            lo = lo.inf(&m.offset.add_scalar(-r));
            hi = hi.sup(&m.offset.add_scalar(r));
        }
        (lo, hi)
    }

    /// The members of a clump.
    pub fn clump_members(&self, id: ClumpId) -> &[Member] {
        &self.clumps[id.0 as usize].members
    }
}

/// Gravity, local damping and the second half kick `h` of every free particle (step 4), in the
/// fixed chunks; returns false when a velocity is not finite.
///
/// Gravity enters as an acceleration, `v += h (F/m + g)`, so the stored load holds the other
/// forces only. With local damping the damped total `F + m g` is what moves the particle; the
/// load then stores it minus `m g`, so that the next first half kick uses the same force.
///
/// With `drift_dt > 0` the same pass also applies the next step's first half kick and drift
/// (`v += h (F/m + g)`, `x += drift_dt v`, the same arithmetic as [`World::step`] does at the
/// start of a step) and returns the largest squared displacement since the last build.
///
/// `ext` is the external force on each row (storage order), or empty for none.
#[allow(clippy::too_many_arguments)]
fn kick(
    ps: &mut ParticleSet,
    ext: &[V3],
    pos_at_build: &[V3],
    g: V3,
    alpha: f64,
    h: f64,
    drift_dt: f64,
    kernel: Kernel,
) -> (bool, f64) {
    let chunk = chunk_rows(ps.len());
    let kernel = kernel.min(Kernel::detect());
    ps.motion
        .par_chunks_mut(chunk)
        .zip(ps.load.par_chunks_mut(chunk))
        .zip(ps.clump.par_chunks(chunk))
        .zip(ps.shape.par_chunks_mut(chunk))
        .zip(pos_at_build.par_chunks(chunk))
        .enumerate()
        .map(|(c, ((((motion, load), clump), shape), built))| {
            let lo = c * chunk;
            let ext = ext.get(lo..lo + motion.len()).unwrap_or_default();
            let rows = KickRows {
                motion,
                load,
                clump,
                shape,
                built,
                ext,
            };
            match kernel {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `kernel` is at most what `Kernel::detect` found this CPU to run.
                Kernel::Avx2 => unsafe { kick_rows_avx2(rows, g, alpha, h, drift_dt) },
                _ => kick_rows(rows, g, alpha, h, drift_dt),
            }
        })
        .reduce(|| (true, 0.0), |a, b| (a.0 && b.0, a.1.max(b.1)))
}

/// The records of one chunk's rows, as [`kick`] reads and writes them.
struct KickRows<'a> {
    motion: &'a mut [Motion],
    load: &'a mut [Load],
    clump: &'a [u32],
    shape: &'a mut [Shape],
    built: &'a [V3],
    /// The rows' external forces, or empty for none.
    ext: &'a [V3],
}

/// [`kick_rows`] compiled for AVX2 with FMA (bitwise the same: no multiply and add is fused
/// unless asked for).
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn kick_rows_avx2(
    rows: KickRows<'_>,
    g: V3,
    alpha: f64,
    h: f64,
    drift_dt: f64,
) -> (bool, f64) {
    kick_rows(rows, g, alpha, h, drift_dt)
}

/// [`kick`] over one chunk's rows.
#[inline(always)]
fn kick_rows(
    KickRows {
        motion,
        load,
        clump,
        shape,
        built,
        ext,
    }: KickRows<'_>,
    g: V3,
    alpha: f64,
    h: f64,
    drift_dt: f64,
) -> (bool, f64) {
    let mut finite = true;
    let mut m = 0.0f64;
    for k in 0..motion.len() {
        let mo = &mut motion[k];
        if clump[k] != NO_CLUMP || mo.inv_mass == 0.0 {
            continue;
        }
        let l = &mut load[k];
        if !ext.is_empty() {
            l.force = add(l.force, ext[k]);
        }
        if alpha > 0.0 {
            let m = 1.0 / mo.inv_mass;
            let f = local_damping(axpy(l.force, g, m), mo.vel, alpha);
            l.force = axpy(f, g, -m);
            l.torque = local_damping(l.torque, mo.angvel, alpha);
        }
        mo.vel = axpy(axpy(mo.vel, g, h), l.force, h * mo.inv_mass);
        mo.angvel = axpy(mo.angvel, l.torque, h * mo.inv_inertia);
        finite &= (mo.vel[0] + mo.vel[1] + mo.vel[2] + mo.angvel[0] + mo.angvel[1] + mo.angvel[2])
            .is_finite();
        if drift_dt > 0.0 {
            kick_drift(mo, l, &mut shape[k], built[k], g, h, drift_dt, &mut m);
        }
    }
    (finite, m)
}

/// The first half of a velocity-Verlet step for one free particle: half kick with its stored
/// load and gravity, drift, and the running maximum `max_d2` of the squared displacement since
/// the last build (NaN fails every comparison and `max` would drop it, so it becomes +∞).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn kick_drift(
    mo: &mut Motion,
    l: &Load,
    s: &mut Shape,
    built: V3,
    g: V3,
    h: f64,
    dt: f64,
    max_d2: &mut f64,
) {
    mo.vel = axpy(axpy(mo.vel, g, h), l.force, h * mo.inv_mass);
    mo.angvel = axpy(mo.angvel, l.torque, h * mo.inv_inertia);
    s.pos = axpy(s.pos, mo.vel, dt);
    let d2 = norm2(sub(s.pos, built));
    *max_d2 = if d2 <= *max_d2 {
        *max_d2
    } else if d2.is_nan() {
        f64::INFINITY
    } else {
        d2
    };
}

/// PFC's local damping: each component reduced by `α |F_k|` against the velocity component.
#[inline(always)]
fn local_damping(f: V3, v: V3, alpha: f64) -> V3 {
    let mut out = f;
    for k in 0..3 {
        let s = if v[k] > 0.0 {
            1.0
        } else if v[k] < 0.0 {
            -1.0
        } else {
            0.0
        };
        out[k] = f[k] - alpha * f[k].abs() * s;
    }
    out
}
