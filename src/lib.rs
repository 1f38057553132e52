pub mod bench;
pub mod physics;
