//! The packing a preparation leaves (`summary.json`'s `packing`): the porosity of the deposit
//! in horizontal layers, its coordination number, the fabric of its contact normals and how
//! near it is to equilibrium. A preparation is judged by these against another's, within the
//! spread between seeds.

use serde::{Deserialize, Serialize};

use crate::physics::dem::particles::NO_CLUMP;
use crate::physics::world::World;
use crate::scenario::{Scenario, build};

/// Horizontal layers of the porosity profile, from the floor to the ground.
pub const LAYERS: usize = 8;

/// The packing of a prepared deposit, prototype lengths.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Packing {
    /// Porosity of the grains between the floor and the ground, over the domain's footprint.
    pub porosity: f64,
    /// The same in [`LAYERS`] layers of equal thickness, from the floor up.
    pub layers: Vec<Layer>,
    /// Mean contacts of a grain (grains, structure and walls).
    pub coordination: f64,
    /// Share of the grains with fewer than two contacts.
    pub rattler_share: f64,
    /// The vertical component of the fabric tensor (⅓ for isotropic contact normals).
    pub fabric_zz: f64,
    /// The fabric's anisotropy `√(3/2 F′:F′)` (0 isotropic, 1 every normal along one axis).
    pub fabric_deviator: f64,
    /// Mean unbalanced force on a grain over the mean contact force.
    pub unbalanced_ratio: f64,
}

/// One layer of the porosity profile.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Layer {
    /// Its bottom (m above the floor).
    pub from_m: f64,
    /// Its top (m).
    pub to_m: f64,
    /// Its porosity.
    pub porosity: f64,
}

/// The volume of a sphere of radius `r` centred at height `zc` between heights `a` and `b`.
pub fn slab_volume(zc: f64, r: f64, a: f64, b: f64) -> f64 {
    let lo = (a - zc).max(-r);
    let hi = (b - zc).min(r);
    if hi <= lo {
        return 0.0;
    }
    let f = |u: f64| r * r * u - u * u * u / 3.0;
    std::f64::consts::PI * (f(hi) - f(lo))
}

/// The packing of the free grains of `w` (model units) below `ground` (model m above the
/// floor), reported in prototype lengths.
pub fn measure(s: &Scenario, w: &World, ground: f64) -> Packing {
    let b = build::model_box(s);
    let area = b[0] * b[1];
    let ps = &w.particles;
    let h = ground / LAYERS as f64;
    let mut solid = [0.0; LAYERS];
    for k in 0..ps.len() {
        if ps.clump[k] != NO_CLUMP {
            continue;
        }
        let (p, r) = (ps.shape[k].pos, ps.shape[k].radius);
        for (i, v) in solid.iter_mut().enumerate() {
            *v += slab_volume(p[2], r, i as f64 * h, (i + 1) as f64 * h);
        }
    }
    let proto = |z: f64| s.scaling.length_to_prototype(z);
    let layers = solid
        .iter()
        .enumerate()
        .map(|(i, v)| Layer {
            from_m: proto(i as f64 * h),
            to_m: proto((i + 1) as f64 * h),
            porosity: 1.0 - v / (area * h),
        })
        .collect();
    let c = w.contact_census();
    Packing {
        porosity: 1.0 - solid.iter().sum::<f64>() / (area * ground),
        layers,
        coordination: c.coordination(),
        rattler_share: c.rattlers as f64 / c.grains.max(1) as f64,
        fabric_zz: c.fabric[2][2],
        fabric_deviator: c.fabric_deviator(),
        unbalanced_ratio: c.unbalanced_ratio(),
    }
}

#[cfg(test)]
mod tests {
    use super::slab_volume;

    #[test]
    fn slabs_of_a_sphere_add_up_to_its_volume() {
        let (zc, r): (f64, f64) = (0.3, 0.1);
        let whole = 4.0 / 3.0 * std::f64::consts::PI * r.powi(3);
        let parts: f64 = (0..7)
            .map(|i| slab_volume(zc, r, 0.17 + 0.03 * i as f64, 0.2 + 0.03 * i as f64))
            .sum();
        assert!((slab_volume(zc, r, 0.0, 1.0) - whole).abs() < 1e-15);
        // 0.17 to 0.38 holds the sphere's part below 0.38
        let cap = std::f64::consts::PI * 0.02f64.powi(2) * (3.0 * r - 0.02) / 3.0;
        assert!(
            (parts - (whole - cap)).abs() < 1e-12 * whole,
            "{parts} {}",
            whole - cap
        );
        // a half
        assert!((slab_volume(zc, r, 0.3, 0.5) - 0.5 * whole).abs() < 1e-15);
        assert_eq!(slab_volume(zc, r, 0.5, 0.6), 0.0);
    }
}
