//! Sphere storage: structure of arrays, with each particle's hot data packed in cache-sized
//! records.
//!
//! The contact kernel reads, per neighbour, the partner's position and radius (one 32-byte
//! [`Shape`]) and, for touching pairs only, its velocities and inverse mass (one 64-byte
//! [`Motion`]); it writes the force and torque (one 64-byte [`Load`]). Keeping these three
//! records in separate arrays is the structure-of-arrays layout of DESIGN §2.1 at record
//! granularity: a field group the kernel needs together sits in one cache line. Everything is
//! permuted together by [`ParticleSet::permute`] when the neighbour grid re-sorts the particles.

use crate::physics::math::V3;

/// Persistent particle id: the index the particle had when it was added. Stable across spatial
/// re-sorts (the storage index is not).
#[repr(transparent)]
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize,
)]
pub struct ParticleId(pub u32);

/// Index of a material in the contact table.
#[repr(transparent)]
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    serde::Serialize,
    serde::Deserialize,
)]
pub struct MaterialId(pub u16);

/// Marker in [`ParticleSet::clump`] for a particle that is not a clump member.
pub const NO_CLUMP: u32 = u32::MAX;

/// Position and radius.
#[repr(C, align(32))]
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Shape {
    /// Centre (m).
    pub pos: V3,
    /// Radius (m).
    pub radius: f64,
}

/// Velocities and inverse mass properties.
#[repr(C, align(64))]
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Motion {
    /// Linear velocity (m/s).
    pub vel: V3,
    /// 1 / mass (1/kg); 0 for a frozen particle. For a clump member, 1 / (clump mass), so that
    /// contact damping sees the body's inertia.
    pub inv_mass: f64,
    /// Angular velocity (rad/s).
    pub angvel: V3,
    /// 1 / moment of inertia (1/(kg·m²)); 0 for a particle that may not rotate.
    pub inv_inertia: f64,
}

/// Force and torque.
#[repr(C, align(64))]
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Load {
    /// Force (N).
    pub force: V3,
    _pad0: f64,
    /// Torque about the centre (N·m).
    pub torque: V3,
    _pad1: f64,
}

impl Load {
    /// A load with the given force and torque.
    pub fn new(force: V3, torque: V3) -> Self {
        Load {
            force,
            _pad0: 0.0,
            torque,
            _pad1: 0.0,
        }
    }
}

/// All spheres of a world.
///
/// `load` holds, between steps, the force and torque of the last force evaluation (contacts,
/// walls, external loads, local damping; gravity is added in the kick as an acceleration), which
/// the first half-kick of the next velocity-Verlet step uses.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct ParticleSet {
    /// Position and radius.
    pub shape: Vec<Shape>,
    /// Velocities and inverse mass properties.
    pub motion: Vec<Motion>,
    /// Force and torque of the last force evaluation.
    pub load: Vec<Load>,
    /// Material of each particle.
    pub material: Vec<MaterialId>,
    /// Clump each particle belongs to, or [`NO_CLUMP`].
    pub clump: Vec<u32>,
    /// Persistent id of the particle stored at each index.
    pub id: Vec<ParticleId>,
    /// Storage index of each persistent id (the inverse of `id`).
    pub index_of: Vec<u32>,
}

impl ParticleSet {
    /// Number of particles.
    pub fn len(&self) -> usize {
        self.shape.len()
    }

    /// Whether there are no particles.
    pub fn is_empty(&self) -> bool {
        self.shape.is_empty()
    }

    /// Appends a particle and returns its persistent id.
    pub(crate) fn push(
        &mut self,
        shape: Shape,
        motion: Motion,
        material: MaterialId,
        clump: u32,
    ) -> ParticleId {
        let id = ParticleId(self.shape.len() as u32);
        self.shape.push(shape);
        self.motion.push(motion);
        self.load.push(Load::default());
        self.material.push(material);
        self.clump.push(clump);
        self.id.push(id);
        self.index_of.push(id.0);
        id
    }

    /// Reorders every field so that the particle at old index `order[k]` moves to index `k`, and
    /// updates `index_of`.
    pub fn permute(&mut self, order: &[u32]) {
        debug_assert_eq!(order.len(), self.len());
        // In place, cycle by cycle, so that a re-sort needs no second copy of any field (the
        // order of a re-sort is close to the identity: its cycles are few and short).
        let leaders = cycle_leaders(order);
        let leaders = &leaders[..];
        let ParticleSet {
            shape,
            motion,
            load,
            material,
            clump,
            id,
            index_of,
        } = self;
        rayon::join(
            || apply_cycles(motion, order, leaders),
            || {
                rayon::join(
                    || apply_cycles(load, order, leaders),
                    || {
                        apply_cycles(shape, order, leaders);
                        apply_cycles(material, order, leaders);
                        apply_cycles(clump, order, leaders);
                        apply_cycles(id, order, leaders);
                    },
                )
            },
        );
        for (k, id) in id.iter().enumerate() {
            index_of[id.0 as usize] = k as u32;
        }
    }

    /// Translational kinetic energy of the free (non-clump) particles (J), summed in persistent
    /// id order so that it does not depend on the storage order.
    pub fn kinetic_energy_translational(&self) -> f64 {
        self.sum_by_id(|m, _| {
            let v = m.vel;
            if m.inv_mass > 0.0 {
                0.5 * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) / m.inv_mass
            } else {
                0.0
            }
        })
    }

    /// Rotational kinetic energy of the free (non-clump) particles (J).
    pub fn kinetic_energy_rotational(&self) -> f64 {
        self.sum_by_id(|m, _| {
            let w = m.angvel;
            if m.inv_inertia > 0.0 {
                0.5 * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]) / m.inv_inertia
            } else {
                0.0
            }
        })
    }

    fn sum_by_id(&self, f: impl Fn(&Motion, usize) -> f64) -> f64 {
        let mut s = 0.0;
        for &k in &self.index_of {
            let k = k as usize;
            if self.clump[k] == NO_CLUMP {
                s += f(&self.motion[k], k);
            }
        }
        s
    }

    /// Position of a particle by persistent id (m).
    pub fn position(&self, id: ParticleId) -> V3 {
        self.shape[self.index_of[id.0 as usize] as usize].pos
    }

    /// Velocity of a particle by persistent id (m/s).
    pub fn velocity(&self, id: ParticleId) -> V3 {
        self.motion[self.index_of[id.0 as usize] as usize].vel
    }

    /// Angular velocity of a particle by persistent id (rad/s).
    pub fn angular_velocity(&self, id: ParticleId) -> V3 {
        self.motion[self.index_of[id.0 as usize] as usize].angvel
    }

    /// Sets the velocity of a free particle by persistent id (m/s).
    pub fn set_velocity(&mut self, id: ParticleId, v: V3) {
        let k = self.index_of[id.0 as usize] as usize;
        self.motion[k].vel = v;
    }

    /// Sets the angular velocity of a free particle by persistent id (rad/s).
    pub fn set_angular_velocity(&mut self, id: ParticleId, w: V3) {
        let k = self.index_of[id.0 as usize] as usize;
        self.motion[k].angvel = w;
    }
}

/// One index of every cycle of length > 1 of the permutation `order`, in ascending order.
fn cycle_leaders(order: &[u32]) -> Vec<u32> {
    let mut seen = vec![0u64; order.len().div_ceil(64)];
    let mut leaders = Vec::new();
    for s in 0..order.len() {
        if seen[s / 64] >> (s % 64) & 1 == 1 || order[s] as usize == s {
            continue;
        }
        leaders.push(s as u32);
        let mut k = s;
        loop {
            seen[k / 64] |= 1 << (k % 64);
            k = order[k] as usize;
            if k == s {
                break;
            }
        }
    }
    leaders
}

/// `v[k] = old v[order[k]]` for every `k`, following the cycles that start at `leaders`.
fn apply_cycles<T: Copy>(v: &mut [T], order: &[u32], leaders: &[u32]) {
    for &s in leaders {
        let s = s as usize;
        let first = v[s];
        let mut k = s;
        loop {
            let src = order[k] as usize;
            if src == s {
                v[k] = first;
                break;
            }
            // `src` is read here before the cycle reaches it and overwrites it
            v[k] = v[src];
            k = src;
        }
    }
}
