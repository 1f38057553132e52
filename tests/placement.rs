//! Placing the structure on the deposit: the base rests on the surface grains,
//! whatever the deposit's depth, and nothing overlaps the structure when it appears.

use levee::physics::dem::particles::ParticleId;
use levee::physics::world::{SphereSpec, World};
use levee::run::place_structures;
use levee::scenario::{Limits, Scenario, build};

fn scenario(json: &str) -> Scenario {
    Scenario::parse(json.as_bytes(), &Limits::default()).unwrap()
}

/// The grains of `w` where they are now.
fn grains_now(w: &World, specs: &[SphereSpec]) -> Vec<SphereSpec> {
    (0..specs.len())
        .map(|k| {
            let mut g = specs[k];
            g.pos = w.particles.position(ParticleId(k as u32));
            g
        })
        .collect()
}

/// Places the structure on `w`, seats it under its weight for `t` model seconds with the
/// preparation's local damping (the weight ramped in over the first half), and returns the
/// placement's report and, after seating, the base, the centre's x and the turn of the long
/// axis in the x–z plane in degrees, positive when the end at larger x is the higher (model
/// units).
fn place_and_seat(
    s: &Scenario,
    w: &World,
    specs: &[SphereSpec],
    t: f64,
) -> (levee::run::placement::PlacementReport, f64, f64, f64) {
    let (mut nw, placed) = place_structures(s, w, specs).unwrap();
    let z0 = nw.clumps[0].pos[2];
    // the weight ramped in over the first half, as the place_structure stage does
    levee::run::seat(&mut nw, 0.5 * t, &levee::run::Stop::default()).unwrap();
    let steps = (0.5 * t / nw.dt()).ceil() as u64;
    nw.run(steps).unwrap();
    let c = &nw.clumps[0];
    let base = placed[0].base_placed_m + (c.pos[2] - z0);
    // the turn of the structure's long axis in the x–z plane, positive when its downstream
    // end is the higher
    let axis = c.orientation * nalgebra::Vector3::x();
    let pitch = axis[2].atan2(axis[0]).to_degrees();
    (placed[0].clone(), base, c.pos[0], pitch)
}

/// Simple-cubic lattices of 3, 12 and 20 layers of 20 × 3 grains of 4 mm (model = prototype at
/// 1 g):
/// the ground is the top layer's top, the base is placed where a drop first touches (the
/// structure stands 0.3 d off the columns, so its members meet the top grains off their
/// axes: sqrt(1 − 0.3²) d = 0.954 d above their centres, a base 0.046 d under the top), no
/// grain overlaps it then, and after 0.04 s of seating the base is within 0.1 d of the top,
/// the centre within 0.05 d of the asked x, and the rotation under 0.5°. A base at the 90th
/// percentile of every grain's top lies a whole diameter under the top of a lattice of ten
/// layers or more, and the structure is thrown off.
#[test]
fn the_structure_rests_on_a_lattice_of_any_depth() {
    let d = 0.004;
    for layers in [3u64, 12, 20] {
        let json = format!(
            r#"{{
              "name": "lattice-{layers}",
              "centrifuge": {{ "g_level": 1 }},
              "domain": {{ "length_m": {len}, "width_m": {wid}, "height_m": {h} }},
              "soil": {{
                "grading": {{ "kind": "single", "diameter_m": {d} }},
                "source": {{ "kind": "lattice", "counts": [20, 3, {layers}] }}
              }},
              "structures": [ {{ "centre_x_m": {xc}, "length_m": {sl}, "height_m": {sh}, "density_kg_m3": 2000 }} ]
            }}"#,
            len = 20.0 * d,
            wid = 3.0 * d,
            h = (layers as f64 + 12.0) * d,
            xc = 10.3 * d,
            sl = 8.0 * d,
            sh = 5.0 * d,
        );
        let s = scenario(&json);
        let specs = build::grains(&s);
        let w = build::builder(&s, &specs, 9.81, 0.3)
            .unwrap()
            .build()
            .unwrap();
        let top = layers as f64 * d;
        let (p, base, x, angle) = place_and_seat(&s, &w, &specs, 0.04);
        assert!(
            (p.ground_level_m - top).abs() < 1e-9 * d,
            "{layers}: ground {}",
            p.ground_level_m
        );
        let want = top - (1.0 - (1.0f64 - 0.09).sqrt()) * d;
        assert!(
            (p.base_placed_m - want).abs() < 1e-9 * d,
            "{layers}: placed {} against {want}",
            p.base_placed_m
        );
        assert_eq!(p.overlapping_grains, 0, "{layers}");
        assert!(
            p.largest_overlap_of_radius < 1e-9,
            "{layers}: {}",
            p.largest_overlap_of_radius
        );
        assert!(
            (base - top).abs() < 0.1 * d,
            "{layers} layers: base {base} against the top {top}"
        );
        assert!(
            (x - 10.3 * d).abs() < 0.05 * d,
            "{layers} layers: centre x {x}"
        );
        assert!(angle.abs() < 0.5, "{layers} layers: rotated {angle}°");
    }
}

/// A random deposit of 1,500 grains (4–6 mm, about 18 grains deep) rained and settled at
/// 100 g (0.08 s): the structure placed on it touches and overlaps no grain, and once seated
/// (0.01 s of weight ramp, 0.01 s more) its base is within 0.25 d50 of the ground beside it
/// (the mean, over both sides, of the highest grain tops in bins of one d50 within four d50
/// of the footprint, read before the placement), its centre within 0.1 d50 of the asked x,
/// and it leans no more than the ground slopes (from one side to the other, or from one half
/// of the footprint to the other, whichever is steeper) plus 1°. The ground read
/// under the footprint agrees with the ground beside it to 0.5 d50 (a rained surface varies
/// by about a grain's radius from place to place). The 90th percentile of every grain's top
/// under the footprint, the old rule, lies more than 0.5 d50 under the ground. The structure
/// bears 20 kPa, a sixth or so of the bed's bearing capacity (0.5 γ B N_γ with N_γ ≈ 4). Three
/// times as tall on a shallower bed of the same grains at a tenth of the gravity (three times
/// the load for the bearing capacity), it sank on and on through these frictional spheres
/// without rolling resistance.
#[test]
fn the_structure_rests_on_a_settled_random_deposit() {
    let json = r#"{
      "name": "random-deposit",
      "seed": 3,
      "centrifuge": { "g_level": 1 },
      "domain": { "length_m": 0.12, "width_m": 0.015, "height_m": 0.4 },
      "soil": {
        "grading": { "kind": "uniformity", "d_min_m": 0.004, "d_max_m": 0.006, "uniformity_coefficient": 1.2, "d50_m": 0.005 },
        "source": { "kind": "deposit", "depth_m": 0.09, "particle_count": 1500 }
      },
      "structures": [ { "centre_x_m": 0.06, "length_m": 0.04, "height_m": 0.01, "density_kg_m3": 2000 } ]
    }"#;
    let s = scenario(json);
    let specs = build::grains(&s);
    let mut w = build::builder(&s, &specs, 981.0, 0.3)
        .unwrap()
        .build()
        .unwrap();
    let steps = (0.08 / w.dt()).ceil() as u64;
    w.run(steps).unwrap();
    let g = grains_now(&w, &specs);
    let d50 = 0.005;
    // the ground beside the footprint (x 0.04–0.08 m)
    let bin = d50;
    let side = |a: f64, b: f64| {
        let nx = ((b - a) / bin).round() as usize;
        let ny = (0.015f64 / bin).round() as usize;
        let mut t = vec![f64::NEG_INFINITY; nx * ny];
        for q in &g {
            if q.pos[0] >= a && q.pos[0] < b {
                let i = (((q.pos[0] - a) / (b - a) * nx as f64) as usize).min(nx - 1);
                let j = ((q.pos[1].rem_euclid(0.015) / 0.015 * ny as f64) as usize).min(ny - 1);
                t[j * nx + i] = t[j * nx + i].max(q.pos[2] + q.radius);
            }
        }
        let t: Vec<f64> = t.into_iter().filter(|x| x.is_finite()).collect();
        t.iter().sum::<f64>() / t.len() as f64
    };
    let (left, right) = (side(0.04 - 4.0 * d50, 0.04), side(0.08, 0.08 + 4.0 * d50));
    let beside = 0.5 * (left + right);
    // the ground's slope from one side of the footprint to the other
    let slope = ((right - left) / (0.04 + 4.0 * d50)).atan().to_degrees();
    // and under it, from one half of the footprint to the other
    let under_slope = ((side(0.06, 0.08) - side(0.04, 0.06)) / 0.02)
        .atan()
        .to_degrees();
    let deepest = g.iter().map(|q| q.pos[2] + q.radius).fold(0.0, f64::max);
    assert!(
        beside > 5.0 * d50 && beside <= deepest,
        "ground beside {beside}"
    );
    // the old rule, the 90th percentile of every grain's top under the footprint, lies
    // outside the tolerance below
    let mut under: Vec<f64> = g
        .iter()
        .filter(|q| q.pos[0] >= 0.04 && q.pos[0] <= 0.08)
        .map(|q| q.pos[2] + q.radius)
        .collect();
    under.sort_by(f64::total_cmp);
    let p90 = under[(0.9 * (under.len() - 1) as f64) as usize];
    assert!(
        beside - p90 > 0.5 * d50,
        "90th percentile {p90}, ground beside {beside}"
    );
    let (p, base, x, angle) = place_and_seat(&s, &w, &specs, 0.02);
    assert_eq!(p.overlapping_grains, 0);
    assert!(
        p.largest_overlap_of_radius < 1e-9,
        "{}",
        p.largest_overlap_of_radius
    );
    assert!(
        (p.ground_level_m - beside).abs() < 0.5 * d50,
        "ground under {} beside {beside}",
        p.ground_level_m
    );
    assert!(
        p.base_placed_m >= p.ground_level_m - 1e-12,
        "placed {} ground {}",
        p.base_placed_m,
        p.ground_level_m
    );
    assert!(
        (base - beside).abs() < 0.25 * d50,
        "seated base {base}, ground beside {beside}"
    );
    assert!((x - 0.06).abs() < 0.1 * d50, "centre x {x}");
    assert!(
        angle.abs() < slope.abs().max(under_slope.abs()) + 1.0,
        "turned {angle}° on a ground sloping {slope}° across, {under_slope}° under it"
    );
}
