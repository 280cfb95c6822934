//! Errors. Every error that reaches a user names the file and the field or byte range at fault.

use std::path::PathBuf;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum VolumeError {
    #[error("volume dimensions {dims:?} rejected: {why}")]
    Dimensions { dims: [usize; 3], why: String },
    #[error("voxel spacing along axis {axis} is {value}: it must be a finite length > 0 (m)")]
    Spacing { axis: usize, value: f64 },
    #[error("unknown phantom `{0}` (expected one of: box, sphere, u-tube, liver, breast)")]
    UnknownPhantom(String),
    #[error("no voxel holds a label (all {0} are 0): there is no tissue to simulate")]
    NoTissue(usize),
}

#[derive(Debug, Error)]
pub enum NiftiError {
    #[error("{path}: cannot read: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a NIfTI-1 file: {why}")]
    NotNifti { path: PathBuf, why: String },
    #[error("{path}: header field `{field}`: {why}")]
    Header {
        path: PathBuf,
        field: &'static str,
        why: String,
    },
    #[error("{path}: truncated: the header promises {expected} bytes of voxel data at offset {offset}, the file has {found}")]
    Truncated {
        path: PathBuf,
        offset: usize,
        expected: usize,
        found: usize,
    },
    #[error("{path}: voxel ({i}, {j}, {k}) holds {value}, which is not a label (labels are integers ≥ 0)")]
    NotALabel {
        path: PathBuf,
        i: usize,
        j: usize,
        k: usize,
        value: f64,
    },
    #[error("{path}: {source}")]
    Volume { path: PathBuf, source: VolumeError },
}

#[derive(Debug, Error)]
pub enum SceneError {
    #[error("{path}: cannot read: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}:{line}: `{field}`: {why}")]
    Field {
        path: PathBuf,
        line: usize,
        field: String,
        why: String,
    },
    #[error(transparent)]
    Nifti(#[from] NiftiError),
    #[error("{path}: [volume]: {source}")]
    Volume { path: PathBuf, source: VolumeError },
    #[error("levels {0}: expected 0 to 10")]
    Levels(u32),
}

#[derive(Debug, Error)]
pub enum SimError {
    #[error("the linear system is not positive definite ({0}): a NaN or Inf in it, or, in a static solve, a part of the body not held by any [[fixed]] region")]
    NotPositiveDefinite(String),
    #[error("the conjugate-gradient solve did not converge in {iterations} iterations (residual {residual:e})")]
    NoConvergence { iterations: usize, residual: f64 },
    #[error("the static solve did not converge: after {iterations} iterations (and load steps down to 1/64 of the load) the out-of-balance force is {residual:e} of the load")]
    StaticNoConvergence { iterations: usize, residual: f64 },
    #[error("the simulation state became non-finite at step {step}")]
    NonFinite { step: u64 },
    #[error("probe point ({x}, {y}, {z}) m is not inside the material")]
    ProbeOutside { x: f64, y: f64, z: f64 },
    #[error("sparse solver: {0}")]
    Solver(String),
    #[error("collision between parts ({backend}): {source}")]
    Collision {
        backend: String,
        source: crate::collide::LdiError,
    },
}
