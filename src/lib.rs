//! levee: coupled DEM / pore-fluid simulation of flood-induced failure of levees and hydraulic
//! structures.
//!
//! Layers (DESIGN §1), each using only those before it:
//!
//! * [`physics`]: the synchronous, deterministic core (DEM, clumps; the fluid follows);
//! * [`mod@bench`]: the benchmark scenes, built from the physics alone.

// Kernels index several parallel arrays with one loop variable; iterator chains would hide that.
#![allow(clippy::needless_range_loop)]

pub mod bench;
pub mod physics;
pub mod run;
pub mod scenario;
pub mod service;
