//! Helpers shared by the tests.

use levee::physics::dem::contact::ContactProps;
use levee::physics::params::{ContactTable, DemParams, Domain};
use levee::physics::world::{SphereSpec, World, WorldBuilder};

/// Density of quartz grains (kg/m³).
pub const RHO: f64 = 2650.0;

pub fn mass(r: f64) -> f64 {
    RHO * 4.0 / 3.0 * std::f64::consts::PI * r.powi(3)
}

/// Parameters for an open box `[-l, l]³`, no periodic axes.
pub fn params(dt: Option<f64>, gravity: [f64; 3], l: f64) -> DemParams {
    DemParams {
        dt,
        gravity,
        skin: None,
        local_damping: 0.0,
        domain: Domain {
            lo: [-l; 3],
            hi: [l; 3],
            periodic: [false; 3],
        },
    }
}

/// A world of the given spheres and walls with one contact material.
pub fn world(
    p: DemParams,
    c: ContactProps,
    spheres: &[SphereSpec],
    walls: &[levee::physics::dem::walls::Wall],
) -> World {
    let mut b = WorldBuilder::new(p, ContactTable::single(c));
    for s in spheres {
        b.add_sphere(*s);
    }
    for w in walls {
        b.add_wall(*w);
    }
    b.build().expect("valid world")
}

/// The levee binary as a command, with prepared deposits off (`LEVEE_DEPOSITS=off`), so that
/// one test's runs do not start from another's deposits or write into the working folder;
/// the deposit tests ask for theirs.
pub fn levee() -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_levee"));
    c.env("LEVEE_DEPOSITS", "off");
    c
}

/// Runs `f` in a pool of `threads` threads.
pub fn with_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

pub fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

/// A child process that is killed (and reaped) when dropped, so a failing test leaves no
/// `levee serve` or `levee worker` behind it: the panic's unwinding drops the guard.
pub struct KillOnDrop(pub std::process::Child);

impl std::ops::Deref for KillOnDrop {
    type Target = std::process::Child;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl std::ops::DerefMut for KillOnDrop {
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.0
    }
}

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        // Both fail only when the process has already been reaped: nothing is left to do.
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Says that the test `name` is skipped and why, on the test process's own stderr, past the
/// harness's capture, so that the run shows it next to the test's `ok` (libtest has no skip).
pub fn skipped(name: &str, reason: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr().lock(), "SKIPPED {name}: {reason}");
}
