//! Planar walls (box sides, floor), with the same contact laws as particle pairs: the wall is a
//! partner of infinite mass and radius, so `R* = r_i` and `m* = m_i`.

use crate::physics::dem::contact::{PairParams, contact_force};
use crate::physics::dem::particles::{MaterialId, Motion, Shape};
use crate::physics::math::{V3, ZERO, add, axpy, cross, dot, norm, scale, sub};

/// An infinite plane `normal · x = offset`; particles live on the side the normal points to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Wall {
    /// Unit normal pointing into the domain.
    pub normal: V3,
    /// Plane offset `normal · x` of its points (m).
    pub offset: f64,
    /// Material, for the contact table.
    pub material: MaterialId,
    /// Velocity of the wall's surface (m/s); the plane itself does not move (a conveyor-belt
    /// wall), which is all the verification set-ups need.
    pub velocity: V3,
}

impl Wall {
    /// The plane through `point` with inward `normal` (normalised here).
    pub fn new(point: V3, normal: V3, material: MaterialId) -> Self {
        let n = scale(normal, 1.0 / norm(normal));
        Wall {
            normal: n,
            offset: dot(n, point),
            material,
            velocity: ZERO,
        }
    }

    /// Signed distance of `p` from the plane, positive inside (m).
    #[inline(always)]
    pub fn distance(&self, p: V3) -> f64 {
        dot(self.normal, p) - self.offset
    }
}

/// Adds the forces of every wall on one particle to `force`/`torque` and the opposite force to
/// `reaction` (one slot per wall). `hist` holds this particle's tangential history, one per
/// wall. Frozen particles (`inv_mass == 0`) feel no walls.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn wall_forces<const HERTZ: bool, const RATIO: bool, const ROLL: bool>(
    walls: &[Wall],
    table: &[PairParams],
    nmat: usize,
    material: MaterialId,
    s: &Shape,
    m: &Motion,
    hist: &mut [V3],
    dt: f64,
    force: &mut V3,
    torque: &mut V3,
    reaction: &mut [V3],
) {
    for (w, wall) in walls.iter().enumerate() {
        let delta = s.radius - wall.distance(s.pos);
        if delta <= 0.0 || m.inv_mass == 0.0 {
            if hist[w] != ZERO {
                hist[w] = ZERO;
            }
            continue;
        }
        // From the particle towards the wall.
        let n = scale(wall.normal, -1.0);
        let v_rel = sub(
            sub(wall.velocity, m.vel),
            cross(scale(m.angvel, s.radius), n),
        );
        let pp = &table[material.0 as usize * nmat + wall.material.0 as usize];
        let out = contact_force::<HERTZ, RATIO, ROLL>(
            pp,
            dt,
            n,
            delta,
            v_rel,
            s.radius,
            1.0 / m.inv_mass,
            m.angvel,
            &mut hist[w],
        );
        *force = add(*force, out.force);
        *torque = add(*torque, axpy(out.roll_torque, out.n_cross_ft, s.radius));
        reaction[w] = sub(reaction[w], out.force);
    }
}
