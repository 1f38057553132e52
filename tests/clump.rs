//! Rigid clumps (DESIGN §2.2): torque-free rotation and rigid-body motion.

use levee::physics::clump::MemberSphere;
use levee::physics::dem::contact::{ContactProps, Damping};
use levee::physics::dem::particles::MaterialId;
use levee::physics::dem::walls::Wall;
use levee::physics::params::ContactTable;
use levee::physics::world::{ClumpSpec, World, WorldBuilder};
use nalgebra::Vector3;

use crate::common::{mass, params, rel};

fn clump_world(
    spheres: Vec<MemberSphere>,
    vel: [f64; 3],
    angvel: [f64; 3],
    gravity: [f64; 3],
    walls: &[Wall],
    dt: f64,
) -> World {
    let props = ContactProps::linear(1e5, 1e5, 0.5, Damping::Restitution(0.5));
    let mut b = WorldBuilder::new(params(Some(dt), gravity, 1.0), ContactTable::single(props));
    b.add_clump(ClumpSpec {
        spheres,
        density: 2650.0,
        material: MaterialId(0),
        vel,
        angvel,
        planar: None,
    });
    for w in walls {
        b.add_wall(*w);
    }
    b.build().unwrap()
}

/// Angular momentum about the centre of mass and kinetic energy computed from the member
/// spheres (their positions, velocities and own spins), not from the body's state.
fn members_momentum(w: &World) -> (Vector3<f64>, f64) {
    let c = &w.clumps[0];
    let mut l = Vector3::zeros();
    let mut ke = 0.0;
    for m in &c.members {
        let k = w.particles.index_of[m.id.0 as usize] as usize;
        let s = w.particles.shape[k];
        let mo = w.particles.motion[k];
        let mm = mass(s.radius);
        let r = Vector3::from(s.pos) - c.pos;
        let v = Vector3::from(mo.vel);
        let om = Vector3::from(mo.angvel);
        let i_own = 0.4 * mm * s.radius * s.radius;
        l += r.cross(&v) * mm + om * i_own;
        ke += 0.5 * mm * v.norm_squared() + 0.5 * i_own * om.norm_squared();
    }
    (l, ke)
}

/// Torque-free asymmetric body (four unequal spheres, no symmetry axis) spinning about a
/// non-principal axis: the angular momentum from the members is conserved to 1e-9 relative and
/// the kinetic energy to 1e-6 over 20,000 steps (Dullweber–Leimkuhler–McLachlan splitting), while
/// the angular velocity itself wanders (the body tumbles).
#[test]
fn torque_free_asymmetric_clump_conserves_angular_momentum() {
    let spheres = vec![
        MemberSphere {
            pos: Vector3::new(0.0, 0.0, 0.0),
            radius: 3e-3,
        },
        MemberSphere {
            pos: Vector3::new(6e-3, 1e-3, 0.0),
            radius: 2e-3,
        },
        MemberSphere {
            pos: Vector3::new(1e-3, 5e-3, 2e-3),
            radius: 2.5e-3,
        },
        MemberSphere {
            pos: Vector3::new(-2e-3, 1e-3, 7e-3),
            radius: 1.5e-3,
        },
    ];
    let mut w = clump_world(spheres, [0.0; 3], [20.0, 7.0, -13.0], [0.0; 3], &[], 1e-5);
    let inertia = w.clumps[0].inertia;
    assert!(
        rel(inertia[0], inertia[1]) > 0.05 && rel(inertia[1], inertia[2]) > 0.05,
        "asymmetric: {inertia:?}"
    );
    let (l0, ke0) = members_momentum(&w);
    let w0 = w.clumps[0].angular_velocity();
    let mut worst_l = 0.0f64;
    let mut worst_e = 0.0f64;
    for _ in 0..20_000 {
        w.step().unwrap();
        let (l, ke) = members_momentum(&w);
        worst_l = worst_l.max((l - l0).norm() / l0.norm());
        worst_e = worst_e.max(rel(ke, ke0));
    }
    let w1 = w.clumps[0].angular_velocity();
    assert!((w1 - w0).norm() / w0.norm() > 0.1, "the body should tumble");
    assert!(worst_l < 1e-9, "angular momentum drift {worst_l:.3e}");
    assert!(worst_e < 1e-6, "kinetic energy drift {worst_e:.3e}");
}

/// A two-sphere dumbbell spinning about a principal axis while translating moves as a rigid
/// body: centre at x0 + V t and rotation angle ω t (to 1e-9 m and 1e-9 rad over 1 s of motion),
/// and the members keep their distance (1e-12 relative) also through a collision with a floor.
#[test]
fn dumbbell_moves_as_a_rigid_body() {
    let r = 2e-3;
    let half = 5e-3;
    let spheres = vec![
        MemberSphere {
            pos: Vector3::new(-half, 0.0, 0.1),
            radius: r,
        },
        MemberSphere {
            pos: Vector3::new(half, 0.0, 0.1),
            radius: r,
        },
    ];
    let (v, om) = (0.05, 3.0);
    let mut w = clump_world(
        spheres.clone(),
        [v, 0.0, 0.0],
        [0.0, 0.0, om],
        [0.0; 3],
        &[],
        5e-5,
    );
    let x0 = w.clumps[0].pos;
    w.run(20_000).unwrap();
    let t = w.time();
    let c = &w.clumps[0];
    assert!(
        (c.pos - (x0 + Vector3::new(v * t, 0.0, 0.0))).norm() < 1e-9,
        "centre {:?}",
        c.pos
    );
    let m0 = c.member_position(&c.members[1]) - c.pos;
    let angle = m0.y.atan2(m0.x);
    let expected = (om * t + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
        - std::f64::consts::PI;
    assert!(
        (angle - expected).abs() < 1e-9,
        "angle {angle}, expected {expected}"
    );

    // dropped tilted onto a floor under gravity, with friction: still rigid
    let tilted = vec![
        MemberSphere {
            pos: Vector3::new(-half, 0.0, 0.012),
            radius: r,
        },
        MemberSphere {
            pos: Vector3::new(half, 0.0, 0.006),
            radius: r,
        },
    ];
    let floor = Wall::new([0.0; 3], [0.0, 0.0, 1.0], MaterialId(0));
    let mut w = clump_world(
        tilted,
        [0.1, 0.0, 0.0],
        [0.0; 3],
        [0.0, 0.0, -9.81],
        &[floor],
        5e-6,
    );
    let dist = |w: &World| {
        let ps = &w.particles;
        let a = ps.position(w.clumps[0].members[0].id);
        let b = ps.position(w.clumps[0].members[1].id);
        (Vector3::from(a) - Vector3::from(b)).norm()
    };
    let d0 = dist(&w);
    let mut worst = 0.0f64;
    let mut touched = false;
    for _ in 0..40_000 {
        w.step().unwrap();
        worst = worst.max(rel(dist(&w), d0));
        touched |= w.wall_reactions()[0][2] < 0.0;
    }
    assert!(touched, "the dumbbell must hit the floor");
    assert!(worst < 1e-12, "member distance changed by {worst:.3e}");
    // it comes to rest on the floor carrying its weight
    let weight = w.clumps[0].mass * 9.81;
    assert!(
        rel(-w.wall_reactions()[0][2], weight) < 0.01,
        "floor carries {} N of {weight} N",
        -w.wall_reactions()[0][2]
    );
}

/// External force and moment input (for the water loads): a free clump under a constant
/// external force F accelerates at F / M, and under a moment about a principal axis spins up at
/// M / I, within 1e-9 relative.
#[test]
fn clump_external_loads() {
    let spheres = vec![
        MemberSphere {
            pos: Vector3::new(-4e-3, 0.0, 0.0),
            radius: 2e-3,
        },
        MemberSphere {
            pos: Vector3::new(4e-3, 0.0, 0.0),
            radius: 2e-3,
        },
    ];
    let mut w = clump_world(spheres, [0.0; 3], [0.0; 3], [0.0; 3], &[], 5e-5);
    let id = levee::physics::clump::ClumpId(0);
    let c = w.clump_mut(id);
    let (m, iz) = (c.mass, {
        // the moment of inertia about the world z axis (a principal axis of the dumbbell)
        let r = c.orientation.to_rotation_matrix();
        let ib = nalgebra::Matrix3::from_diagonal(&c.inertia);
        (r * ib * r.transpose())[(2, 2)]
    });
    c.ext_force = Vector3::new(0.0, 1e-3, 0.0);
    c.ext_torque = Vector3::new(0.0, 0.0, 1e-6);
    // the first evaluation happened at build time, without the external load: re-evaluate
    w.run(1).unwrap();
    let (t0, v0, w0) = (
        w.time(),
        w.clumps[0].vel.y,
        w.clumps[0].angular_velocity().z,
    );
    w.run(1000).unwrap();
    let dt = w.time() - t0;
    let a = (w.clumps[0].vel.y - v0) / dt;
    let alpha = (w.clumps[0].angular_velocity().z - w0) / dt;
    assert!(
        rel(a, 1e-3 / m) < 1e-9,
        "acceleration {a}, expected {}",
        1e-3 / m
    );
    assert!(
        rel(alpha, 1e-6 / iz) < 1e-9,
        "angular acceleration {alpha}, expected {}",
        1e-6 / iz
    );
}

/// A clump travelling ten periods along a periodic axis beside a row of free spheres (listed
/// neighbours across the periodic faces, never touching): the clump is brought back into the
/// box by whole periods at the neighbour rebuilds, so the list's periodic shifts stay in range
/// (before, a clump more than a period out made a shift code past the table and the run
/// panicked), and with no contact its velocity and the spheres stay exactly as they were.
#[test]
fn a_clump_crossing_a_periodic_axis_many_times() {
    use levee::physics::world::SphereSpec;
    let mut p = params(None, [0.0; 3], 0.05);
    p.domain.lo = [-0.05, -0.02, -0.05];
    p.domain.hi = [0.05, 0.02, 0.05];
    p.domain.periodic = [false, true, false];
    let props = ContactProps::linear(1e5, 1e5, 0.5, Damping::Restitution(0.5));
    let mut b = WorldBuilder::new(p, ContactTable::single(props));
    let r = 0.004;
    b.add_clump(ClumpSpec {
        spheres: vec![
            MemberSphere {
                pos: Vector3::new(0.0, -0.01, 0.0),
                radius: r,
            },
            MemberSphere {
                pos: Vector3::new(0.0, 0.01, 0.0),
                radius: r,
            },
        ],
        density: 2650.0,
        material: MaterialId(0),
        vel: [0.0, 2.0, 0.0],
        angvel: [0.0; 3],
        planar: None,
    });
    // a row of spheres 0.5 mm from the members' path (inside the neighbour skin)
    let row: Vec<[f64; 3]> = [-0.015, -0.005, 0.005, 0.015]
        .iter()
        .map(|&y| [2.0 * r + 0.0005, y, 0.0])
        .collect();
    for q in &row {
        b.add_sphere(SphereSpec::new(*q, r, 2650.0));
    }
    let mut w = b.build().unwrap();
    let t_end = 0.2; // 0.4 m: ten periods of 0.04 m
    let steps = (t_end / w.dt()).ceil() as u64;
    w.run(steps).expect("the run goes on");
    let c = &w.clumps[0];
    assert!(
        (-0.02..0.02 + 0.011).contains(&c.pos.y),
        "the clump is near the box: y = {}",
        c.pos.y
    );
    assert_eq!(c.vel, Vector3::new(0.0, 2.0, 0.0), "no contact, no change");
    // where it is: 2 m/s × t, modulo the period
    let travelled = 2.0 * w.time();
    let want = (travelled + 0.02).rem_euclid(0.04) - 0.02;
    let got = (c.pos.y + 0.02).rem_euclid(0.04) - 0.02;
    assert!((got - want).abs() < 1e-9, "{got} vs {want}");
    for (k, q) in row.iter().enumerate() {
        let i = w.particles.index_of[k] as usize;
        let p = w.particles.shape[i].pos;
        assert!(
            (0..3).all(|a| (p[a] - q[a]).abs() < 1e-15),
            "sphere {k} untouched: {p:?}"
        );
    }
}

/// A box of members with a square cross-section (two equal principal moments, so any pair of
/// axes in that plane is principal) keeps the world axes as its body frame, and the box of
/// its members' extent in that frame is the structure's own box, within 1e-12 m. (The eigen
/// solver alone turned the body frame of this clump by 156° about x, and the box grew by 16 %
/// across.)
#[test]
fn a_square_section_clump_keeps_the_world_axes() {
    use levee::physics::clump::Clump;
    let (n, size, r) = ([8usize, 4, 4], [0.04, 0.02, 0.02], 0.0025);
    let mut spheres = Vec::new();
    for k in 0..n[2] {
        for j in 0..n[1] {
            for i in 0..n[0] {
                let c = [i, j, k];
                spheres.push(MemberSphere {
                    pos: Vector3::from_fn(|a, _| 0.1 + (c[a] as f64 + 0.5) * size[a] / n[a] as f64),
                    radius: r,
                });
            }
        }
    }
    let c = Clump::from_spheres(&spheres, 2000.0);
    assert!(
        c.orientation.angle() < 1e-12,
        "body frame turned {:?}",
        c.orientation.scaled_axis()
    );
    for (a, &len) in size.iter().enumerate() {
        let lo = c
            .members
            .iter()
            .map(|m| m.offset[a] - r)
            .fold(f64::INFINITY, f64::min);
        let hi = c
            .members
            .iter()
            .map(|m| m.offset[a] + r)
            .fold(f64::NEG_INFINITY, f64::max);
        assert!(((hi - lo) - len).abs() < 1e-12, "axis {a}: {} m", hi - lo);
    }
    // the principal moments, in world-axis order: Σ m_k (0.4 r² + |d|² − d_a²)
    let mk = c.mass / spheres.len() as f64;
    for a in 0..3 {
        let i: f64 = spheres
            .iter()
            .map(|s| {
                let d = s.pos - c.pos;
                mk * (0.4 * r * r + d.norm_squared() - d[a] * d[a])
            })
            .sum();
        assert!(
            rel(c.inertia[a], i) < 1e-12,
            "axis {a}: {} vs {i}",
            c.inertia[a]
        );
    }
    assert!(
        rel(c.inertia[1], c.inertia[2]) < 1e-12,
        "the two equal moments"
    );
}

/// A clump held to plane motion (normal y, as a structure across a periodic strip) under an
/// external load with components along and about every axis: it does not move along y nor
/// turn about x or z (below 1e-15), and within the plane it accelerates and spins as a free
/// body, `a = F/M` and `α_y = T_y/I_y` within 1e-9 relative. A clump whose y axis is not
/// principal is refused with a message naming the axis.
#[test]
fn a_planar_clump_moves_in_its_plane_only() {
    let props = ContactProps::linear(1e5, 1e5, 0.5, Damping::Restitution(0.5));
    let build = |spheres: Vec<MemberSphere>| {
        let mut b = WorldBuilder::new(
            params(Some(5e-5), [0.0; 3], 1.0),
            ContactTable::single(props),
        );
        b.add_clump(ClumpSpec {
            spheres,
            density: 2650.0,
            material: MaterialId(0),
            vel: [0.0; 3],
            angvel: [0.0; 3],
            planar: Some(1),
        });
        b.build()
    };
    // a 3 × 2 × 2 block of members: principal axes along the world's
    let mut block = Vec::new();
    for k in 0..2 {
        for j in 0..2 {
            for i in 0..3 {
                block.push(MemberSphere {
                    pos: Vector3::new(
                        0.2 + 4e-3 * i as f64,
                        0.2 + 4e-3 * j as f64,
                        0.2 + 4e-3 * k as f64,
                    ),
                    radius: 2e-3,
                });
            }
        }
    }
    let mut w = build(block).unwrap();
    let id = levee::physics::clump::ClumpId(0);
    let c = w.clump_mut(id);
    let (m, iy, y0) = (c.mass, c.inertia[1], c.pos.y);
    c.ext_force = Vector3::new(1e-3, 2e-3, -1e-3);
    c.ext_torque = Vector3::new(3e-6, 1e-6, -2e-6);
    w.run(1).unwrap();
    let c = &w.clumps[0];
    let (t0, v0, w0) = (w.time(), c.vel, c.angular_velocity().y);
    w.run(1000).unwrap();
    let c = &w.clumps[0];
    let dt = w.time() - t0;
    assert!(
        (c.pos.y - y0).abs() < 1e-15 && c.vel.y == 0.0,
        "y {}",
        c.pos.y - y0
    );
    let om = c.angular_velocity();
    assert!(om.x.abs() < 1e-15 && om.z.abs() < 1e-15, "ω {om:?}");
    let turn = c.orientation.scaled_axis();
    assert!(
        turn.x.abs() < 1e-15 && turn.z.abs() < 1e-15,
        "turned {turn:?}"
    );
    assert!(turn.y.abs() > 1e-6, "it did turn about y: {turn:?}");
    for (a, f) in [(0, 1e-3), (2, -1e-3)] {
        let acc = (c.vel[a] - v0[a]) / dt;
        assert!(rel(acc, f / m) < 1e-9, "axis {a}: {acc} vs {}", f / m);
    }
    let alpha = (om.y - w0) / dt;
    assert!(rel(alpha, 1e-6 / iy) < 1e-9, "α_y {alpha} vs {}", 1e-6 / iy);

    // an L of three members: no principal axis along y
    let l = vec![
        MemberSphere {
            pos: Vector3::new(0.2, 0.2, 0.2),
            radius: 2e-3,
        },
        MemberSphere {
            pos: Vector3::new(0.204, 0.2, 0.2),
            radius: 2e-3,
        },
        MemberSphere {
            pos: Vector3::new(0.2, 0.204, 0.2),
            radius: 2e-3,
        },
    ];
    let e = build(l).unwrap_err().to_string();
    assert!(e.contains("clump 0") && e.contains("principal axis"), "{e}");
}
