//! Checkpoints: a coupled run resumed from a checkpoint ends bitwise where the
//! uninterrupted run ends.

use levee::physics::clump::MemberSphere;
use levee::physics::coupling::CoupledWorld;
use levee::physics::dem::contact::{ContactProps, Damping};
use levee::physics::dem::particles::MaterialId;
use levee::physics::dem::walls::Wall;
use levee::physics::fluid::{Face, Fluid, FluidGrid, FluidParams, Patch};
use levee::physics::params::{ContactTable, DemParams, Domain};
use levee::physics::world::{ClumpSpec, SphereSpec, WorldBuilder};
use levee::run::checkpoint;

/// Grains settling in water under a falling box clump, with walls and a water level.
fn scene() -> CoupledWorld {
    let d = 3e-3;
    let hi = [0.036, 0.012, 0.06];
    let params = DemParams {
        dt: None,
        gravity: [0.0, 0.0, -98.1],
        skin: None,
        local_damping: 0.0,
        domain: Domain {
            lo: [0.0; 3],
            hi,
            periodic: [false, true, false],
        },
    };
    let c = ContactProps::linear(1e5, 1e5, 0.5, Damping::Restitution(0.5));
    let mut b = WorldBuilder::new(params, ContactTable::single(c));
    b.add_wall(Wall::new([0.0; 3], [0.0, 0.0, 1.0], MaterialId(0)));
    b.add_wall(Wall::new([0.0; 3], [1.0, 0.0, 0.0], MaterialId(0)));
    b.add_wall(Wall::new(
        [hi[0], 0.0, 0.0],
        [-1.0, 0.0, 0.0],
        MaterialId(0),
    ));
    for k in 0..6 {
        for j in 0..3 {
            for i in 0..10 {
                let jitter = ((i * 7 + j * 13 + k * 29) % 11) as f64 / 11.0;
                b.add_sphere(SphereSpec::new(
                    [
                        (i as f64 + 0.5) * 3.5e-3 + 1e-4 * jitter,
                        (j as f64 + 0.5) * 4e-3,
                        (k as f64 + 0.5) * 3.5e-3,
                    ],
                    0.5 * d * (0.9 + 0.2 * jitter),
                    2650.0,
                ));
            }
        }
    }
    let mut members = Vec::new();
    for i in 0..4 {
        for k in 0..2 {
            members.push(MemberSphere {
                pos: nalgebra::Vector3::new(0.012 + 3e-3 * i as f64, 0.006, 0.03 + 3e-3 * k as f64),
                radius: 1.5e-3,
            });
        }
    }
    b.add_clump(ClumpSpec {
        spheres: members,
        density: 3000.0,
        material: MaterialId(0),
        vel: [0.0; 3],
        angvel: [0.0; 3],
        planar: None,
    });
    let dem = b.build().unwrap();
    let grid = FluidGrid::over([0.0; 3], [hi[0], hi[1], 0.04], [4, 1, 4]);
    let fluid = FluidParams {
        viscosity: 0.01,
        ..FluidParams::default()
    };
    let mut f = Fluid::new(grid, fluid, 98.1, vec![Patch::whole(Face::ZMax, 0)]).unwrap();
    f.set_level(0, 0.05);
    CoupledWorld::new(dem, f, 10).unwrap()
}

fn fingerprint(w: &CoupledWorld) -> (u64, Vec<u64>, Vec<u64>) {
    let p = w.fluid.pressure.iter().map(|x| x.to_bits()).collect();
    let c = &w.dem.clumps[0];
    let pose = c
        .pos
        .iter()
        .chain(c.orientation.coords.iter())
        .chain(c.vel.iter())
        .map(|x| x.to_bits())
        .collect();
    (w.dem.state_hash(), p, pose)
}

/// 100 coupled steps, a checkpoint (encoded, written to a file and read back), 300 more: the
/// resumed run's particles, clump pose and pressure field are bitwise those of the
/// uninterrupted run, over neighbour rebuilds and contact history, and both runs' counters
/// hold the largest Courant number the 400 steps reported.
#[test]
fn resume_is_bitwise_identical() {
    let mut a = scene();
    // the largest Courant number the steps report, which the counters keep across the resume
    let mut most = 0.0f64;
    for _ in 0..100 {
        most = most.max(a.step().unwrap().courant);
    }
    let dir = std::env::temp_dir().join(format!("levee-ck-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("state.ckpt");
    checkpoint::save(&path, &a).unwrap();
    let rebuilds_before = a.dem.counters.neighbor_rebuilds;
    for _ in 0..300 {
        most = most.max(a.step().unwrap().courant);
    }
    assert!(most > 0.0 && most < 1.0, "{most}");
    assert_eq!(a.counters.max_courant, most);
    assert!(
        a.dem.counters.neighbor_rebuilds > rebuilds_before,
        "the continued part rebuilds the neighbour list"
    );
    assert!(a.dem.touching_pairs() > 0, "there are contacts to carry");
    let mut b: CoupledWorld = checkpoint::load(&path).unwrap();
    for _ in 0..300 {
        b.step().unwrap();
    }
    assert_eq!(fingerprint(&a), fingerprint(&b));
    assert_eq!(b.counters.max_courant, most);
    assert!(a.dem.kinetic_energy() > 0.0);
    std::fs::remove_dir_all(&dir).ok();
}

/// A file that is not a checkpoint, of another format version, or whose state does not decode,
/// is refused clearly.
#[test]
fn bad_checkpoints_are_refused() {
    let err = checkpoint::from_bytes::<CoupledWorld>(b"hello world, not a checkpoint")
        .unwrap_err()
        .to_string();
    assert!(err.contains("not a levee checkpoint"), "{err}");
    let mut bytes = checkpoint::to_bytes(&scene()).unwrap();
    bytes[8] = 99;
    let err = checkpoint::from_bytes::<CoupledWorld>(&bytes)
        .unwrap_err()
        .to_string();
    assert!(err.contains("format 99"), "{err}");
    // the right header over a state cut short (or written by a build with other fields)
    let bytes = checkpoint::to_bytes(&scene()).unwrap();
    let err = checkpoint::from_bytes::<CoupledWorld>(&bytes[..bytes.len() / 2])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("damaged or cut short") && err.contains("re-run the stage"),
        "{err}"
    );
}

/// A checkpoint with a bit flipped anywhere in its state, bytes appended or its length
/// changed is refused by its checksum or its length before it is decoded (a flipped bit in a
/// position or a velocity would otherwise decode and resume another run without a word), and
/// a file that only looks like one, such as `/dev/zero`, is refused after its first bytes.
#[test]
fn damaged_checkpoints_are_refused_by_length_and_checksum() {
    let good = checkpoint::to_bytes(&scene()).unwrap();
    assert!(checkpoint::from_bytes::<CoupledWorld>(&good).is_ok());
    let n = good.len();
    // one bit in each of 64 places spread over the label and the state, and its last byte
    let places: Vec<usize> = (0..64).map(|k| 28 + k * (n - 29) / 63).collect();
    for &at in &places {
        let mut bad = good.clone();
        bad[at] ^= 1 << (at % 8);
        let err = checkpoint::from_bytes::<CoupledWorld>(&bad)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("checksum") && err.contains("re-run the stage"),
            "byte {at}: {err}"
        );
    }
    let mut longer = good.clone();
    longer.extend_from_slice(b"junk");
    let err = checkpoint::from_bytes::<CoupledWorld>(&longer)
        .unwrap_err()
        .to_string();
    assert!(err.contains(&format!("holds {}", n - 36 + 4)), "{err}");
    let mut relabelled = good.clone();
    relabelled[12] ^= 2;
    let err = checkpoint::from_bytes::<CoupledWorld>(&relabelled)
        .unwrap_err()
        .to_string();
    assert!(err.contains("damaged or cut short"), "{err}");
    // a bounded read: /dev/zero is not read beyond its first bytes
    let t = std::time::Instant::now();
    let err = checkpoint::load::<CoupledWorld>(std::path::Path::new("/dev/zero")).unwrap_err();
    let text = format!(
        "{err}: {}",
        std::error::Error::source(&err)
            .map(|e| e.to_string())
            .unwrap_or_default()
    );
    assert!(text.contains("not a levee checkpoint"), "{text}");
    assert!(t.elapsed().as_secs_f64() < 1.0, "{:?}", t.elapsed());
}
