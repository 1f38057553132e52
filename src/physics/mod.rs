//! The physics core: synchronous, deterministic, free of I/O. SI units at model scale.
//!
//! * [`world::World`] is a DEM world built by [`world::WorldBuilder`] from
//!   [`params::DemParams`], a [`params::ContactTable`], spheres, [`dem::walls::Wall`]s and
//!   clumps ([`clump::Clump`]); [`world::World::step`] advances it by one velocity-Verlet step.
//! * [`dem`] holds the pieces of a step: particle storage ([`dem::particles`]), contact laws
//!   ([`dem::contact`]), the neighbour grid and list ([`dem::neighbor_grid`]), walls.
//! * [`clump`] is the rigid body made of member spheres (the hydraulic structure).
//! * [`fluid::Fluid`] is the pore water on a coarse grid; [`coupling::CoupledWorld`] couples it
//!   with a world both ways (porosity, drag, pressure forces, loads on the structure).
//! * [`counters::Counters`] times each stage for benchmarks.
//!
//! The physics imports nothing of levee's other layers, no I/O (`std::fs`, `serde_json`) and
//! no async crate, and its modules import each other without a cycle (`domain`, `drag` and
//! `dem::kernel` sit below those that share them); `tests/layers.rs` checks all three.

pub mod clump;
pub mod counters;
pub mod coupling;
pub mod dem;
pub mod domain;
pub mod drag;
pub mod error;
pub mod fluid;
pub mod math;
pub mod params;
pub mod world;

pub use error::PhysicsError;
