//! The discrete element engine: spheres, contact laws, neighbour search, walls and the pass
//! functions of one step. [`crate::physics::world::World`] composes them.

pub mod contact;
pub mod kernel;
pub mod neighbor_grid;
pub(crate) mod pairs;
pub mod particles;
pub mod walls;

pub use kernel::Kernel;
