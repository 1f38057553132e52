//! Parameters of a DEM world, passed by reference (after rapier's `IntegrationParameters`).

use crate::physics::dem::contact::{ContactProps, PairParams};
use crate::physics::dem::particles::MaterialId;
use crate::physics::math::V3;

pub use crate::physics::domain::Domain;

/// Safety factor applied to the stability limit when the time step is chosen automatically.
///
/// The limit is that of one linear contact, `2 √(m*/k)` (with the damping correction of
/// [`crate::physics::world::stability_limit`]); a particle in a packing has several contacts
/// acting in parallel (coordination 4–6), which lowers its own limit by about `1/√z`, and the
/// codes this follows use 0.1–0.2 of the single-contact limit. 0.15 keeps a margin over
/// `1/√6 ≈ 0.41` and the Hertz stiffening at large overlaps.
pub const AUTO_DT_SAFETY: f64 = 0.15;

/// Global parameters of the DEM step.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DemParams {
    /// Time step (s); `None` = automatic ([`AUTO_DT_SAFETY`] × the stability limit).
    pub dt: Option<f64>,
    /// Gravitational acceleration (m/s²), the centrifuge's N g at model scale.
    pub gravity: V3,
    /// Verlet skin (m): pairs closer than `r_i + r_j + skin` are listed; the list is rebuilt when
    /// a particle has moved more than `skin / 2` since the last build. `None` = 10 % of the
    /// smallest diameter.
    pub skin: Option<f64>,
    /// Non-viscous local damping coefficient α in [0, 1) (PFC's "local damping", for
    /// preparation stages): each force component is reduced by `α |F_k| sign(v_k)`. 0 = off.
    pub local_damping: f64,
    /// The box.
    pub domain: Domain,
}

/// Contact properties of every pair of materials, as LIGGGHTS' `peratomtypepair` tables.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ContactTable {
    n: usize,
    props: Vec<ContactProps>,
}

impl ContactTable {
    /// One material (id 0) used by every particle and wall.
    pub fn single(p: ContactProps) -> Self {
        ContactTable {
            n: 1,
            props: vec![p],
        }
    }

    /// `n` materials, every pair initially with `p`.
    pub fn uniform(n: usize, p: ContactProps) -> Self {
        ContactTable {
            n,
            props: vec![p; n * n],
        }
    }

    /// Sets the properties of the pair (a, b) and (b, a).
    pub fn set_pair(&mut self, a: MaterialId, b: MaterialId, p: ContactProps) {
        let (a, b) = (a.0 as usize, b.0 as usize);
        self.props[a * self.n + b] = p;
        self.props[b * self.n + a] = p;
    }

    /// Number of materials.
    pub fn materials(&self) -> usize {
        self.n
    }

    /// Properties of the pair (a, b).
    pub fn get(&self, a: MaterialId, b: MaterialId) -> &ContactProps {
        &self.props[a.0 as usize * self.n + b.0 as usize]
    }

    pub(crate) fn all(&self) -> &[ContactProps] {
        &self.props
    }

    pub(crate) fn compile(&self) -> Vec<PairParams> {
        self.props.iter().map(PairParams::from_props).collect()
    }
}
