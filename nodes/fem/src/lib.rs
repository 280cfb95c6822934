//! incise-fem: the simulation core of incise, after Jeřábková et al. (2010), "Volumetric modeling
//! and interactive cutting of deformable bodies".
//!
//! Pipeline: a label [`volume`] (NIfTI or [`phantom`]) → the Dynamic Branched [`grid`] of coarse
//! hexahedral elements, whose stiffness and mass are [`condense`]d from the fine voxels → a
//! corotational implicit [`sim`]ulation solved with faer ([`solver`]). A [`scene`] TOML ties them.

pub mod checkpoint;
pub mod collide;
pub mod condense;
pub mod contact;
pub mod cut;
pub mod error;
pub mod grid;
pub mod hex;
pub mod import;
pub mod lists;
pub mod mg;
pub mod morton;
pub mod nifti;
pub mod node;
pub mod phantom;
pub mod recover;
pub mod rotation;
pub mod scene;
pub mod sim;
pub mod solver;
pub mod surface;
pub mod tissue;
pub mod tool;
pub mod toolpath;
pub mod topology;
pub mod volume;

pub use error::{NiftiError, SceneError, SimError, VolumeError};
pub use grid::{BranchedGrid, Material, Materials};
pub use scene::Scene;
pub use sim::{Simulation, SolverParams, StaticSolve, StepStats};
pub use volume::{Frame, LabelVolume};

/// The unit tests' pseudo-random numbers: xorshift64 from `seed`, uniform in [0, 1) (53 bits).
#[cfg(test)]
pub(crate) fn test_rng(mut seed: u64) -> impl FnMut() -> f64 {
    move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[cfg(test)]
thread_local! {
    /// Set: this thread runs the portable code only, not the vector kernels chosen at run time
    /// (to compare them on a machine that has both).
    pub(crate) static PORTABLE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether a test asked this thread for the portable code ([`PORTABLE`]); false outside tests.
#[inline(always)]
pub(crate) fn portable_only() -> bool {
    #[cfg(test)]
    return PORTABLE.with(|p| p.get());
    #[allow(unreachable_code)]
    false
}
