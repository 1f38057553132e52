//! The one integration-test binary (one link step on a 2-core machine).

mod checkpoint;
mod cli;
mod clump;
mod common;
mod corpus;
mod dem;
mod deploy;
mod deposit;
mod ensemble;
mod export;
mod fews;
mod fleet;
mod fluid;
mod frames;
mod hardening;
mod inertia;
mod layers;
mod packing;
mod placement;
mod presets;
mod run;
mod scenario;
mod screening;
mod service;
mod start;
mod validator_props;
