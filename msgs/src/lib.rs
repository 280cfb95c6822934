//! incise-msgs: every type that crosses an incise process boundary.
//!
//! Today that is the machine-readable output of the `incise` command (`--json`), which tests,
//! scripts and CI read; the iceoryx2 payloads and ROS 2 messages join them here as the nodes that
//! exchange them are built. Units are SI and spelled out in field names where they could be in
//! doubt (`_m`, `_kg`, `_ms`).

pub mod bus;
pub mod limits;
pub mod output;
pub mod quat;
pub mod ros;
pub mod shm;
pub mod viz;

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// `incise scene info --json`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SceneInfo {
    pub source: String,
    /// Fine grid dimensions (voxels).
    pub dims: [usize; 3],
    /// Non-empty fine voxels.
    pub fine_voxels: usize,
    /// Voxel count per non-zero label.
    pub labels: BTreeMap<u32, usize>,
    pub levels: u32,
    /// Non-empty coarse cells.
    pub cells: usize,
    pub elements: usize,
    /// Cells holding more than one (superimposed) element.
    pub superimposed_cells: usize,
    pub nodes: usize,
    pub fixed_nodes: usize,
    /// Unknowns of the mechanical system (3 per free node).
    pub dofs: usize,
    /// Connected components of the coarse model.
    pub components: usize,
    /// Σ of the condensed mass matrices.
    pub mass_kg: f64,
    /// Non-empty voxels × voxel volume.
    pub volume_m3: f64,
    /// Fine voxel size per axis.
    pub spacing_m: [f64; 3],
    /// Coarse element size per axis.
    pub element_size_m: [f64; 3],
    pub build_s: f64,
    /// Fine voxels the scene's `[[cut]]` boxes removed before the first step. Every other count
    /// here (voxels, labels, elements, nodes, mass, volume) is of the body *after* them: the body
    /// `incise sim` and the nodes simulate.
    #[serde(default)]
    pub cut_voxels: usize,
    /// Faces the `[[cut]]`s severed (`separate` mode: no voxel removed).
    #[serde(default)]
    pub severed_faces: usize,
    /// `[cutting] mode`.
    #[serde(default)]
    pub cut_mode: String,
}

/// Summary statistics of a timing series, milliseconds.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Default)]
pub struct Timing {
    pub median_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
    pub samples: u64,
}

/// `incise sim --json`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SimReport {
    pub scene: String,
    pub steps: u64,
    #[serde(rename = "static")]
    pub static_solve: bool,
    /// A static solve's out-of-balance force left, relative to the load (`--static`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub static_residual: Option<f64>,
    /// The load steps it needed (1: the full load at once).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub static_load_steps: Option<usize>,
    /// Steps of dynamic relaxation before its iterations (0: none needed; a soft body that
    /// collapses under its own weight needs them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub static_relaxation_steps: Option<usize>,
    pub method: String,
    pub elements: usize,
    pub dofs: usize,
    /// Largest node displacement at the end.
    pub max_displacement_m: f64,
    /// The probe point (world frame), if one was given.
    pub probe_m: Option<[f64; 3]>,
    /// Displacement at the probe point (world frame), interpolated in its element.
    pub probe_displacement_m: Option<[f64; 3]>,
    pub kinetic_energy_j: f64,
    /// Mean linear-solver iterations per step (static: corotational iterations).
    pub iterations_mean: f64,
    pub refactorizations: u64,
    /// Per phase: `build` (grid + condensation), then per step `fem`, `solve`, `integrate`, `step`;
    /// with a tool also `embed`, `collision`, `propagation`, `grid_update`, `remesh`,
    /// `contact_model` (and `fem` is then the whole FEM step).
    pub timings: BTreeMap<String, Timing>,
    /// With a tool path: fine voxels cut in the session.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub removed_voxels: Option<usize>,
    /// With a tool path: faces between fine voxels severed (`separate` mode).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub severed_faces: Option<usize>,
    /// The scene's `[cutting] mode` (`separate` or `remove`).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub cut_mode: Option<String>,
    /// The body's mass at the first step and at the end, kg (Σ of the elements' condensed mass:
    /// a cut that removes voxels removes exactly their share; a cut that severs loses none).
    #[serde(default)]
    pub mass_before_kg: f64,
    #[serde(default)]
    pub mass_after_kg: f64,
    /// Surface triangles at the end.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub triangles: Option<usize>,
    /// Force on the tool at the end (world frame), N.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub tool_force_n: Option<[f64; 3]>,
    /// Largest |force| on the tool during the session, N.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub tool_force_max_n: Option<f64>,
}

/// Direct vs recursive condensation, measured in one run.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct CondensationBench {
    /// All elements of the scene: median over repeats of the whole pass.
    pub scene_direct_ms: f64,
    pub scene_recursive_ms: f64,
    pub scene_speedup: f64,
    /// One full coarse element at level 3 (512 voxels).
    pub full_l3_direct_us: f64,
    pub full_l3_recursive_us: f64,
    pub full_l3_speedup: f64,
    /// One partially filled element of the scene at its level, the fullest non-full one.
    pub partial_direct_us: f64,
    pub partial_recursive_us: f64,
    pub partial_speedup: f64,
    pub partial_voxels: usize,
}

/// Share of the step time per phase, ours beside the paper's (§4.1), percent.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct PhaseShare {
    pub phase: String,
    pub ours_percent: f64,
    /// `None` where the paper reports no figure.
    pub paper_percent: Option<f64>,
}

/// `incise bench sim --json`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct BenchSimReport {
    pub scene: String,
    pub machine: String,
    pub method: String,
    pub steps: u64,
    pub fine_voxels: usize,
    pub elements: usize,
    pub dofs: usize,
    pub excitation: String,
    /// `fem`, `solve`, `integrate`.
    pub phases: BTreeMap<String, Timing>,
    pub step: Timing,
    pub steps_per_s_median: f64,
    pub iterations_mean: f64,
    pub refactorizations: u64,
    /// The solver's relative residual: the largest any measured step's solve left (0 for the
    /// direct method), and the tolerance it was asked for.
    #[serde(default)]
    pub residual_max: f64,
    #[serde(default)]
    pub tolerance: f64,
    /// `pcg-multigrid`: the dofs on each of its levels, finest first.
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub multigrid_levels: Vec<usize>,
    /// Seconds to build the branched grid (voxels to condensed elements) and the simulation.
    #[serde(default)]
    pub build_s: f64,
    /// Peak resident memory of the bench process, MiB (VmHWM).
    #[serde(default)]
    pub peak_rss_mib: f64,
    /// `--compare-method`: the main cutting run again with that method, same run.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub compared: Option<MethodComparison>,
    pub condensation: CondensationBench,
    /// With `--cut`: voxels removed, and the paper's phase split beside ours.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub removed_voxels: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub paper_split: Option<Vec<PhaseShare>>,
    /// With `--cut`: each cutting mode on the same trajectory in this run, the scene's first.
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub cut_modes: Vec<CutModeBench>,
    /// With `--cut`: steps/s median of `separate` over `remove`, same run.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub separate_over_remove: Option<f64>,
    /// `--cut`: one cut at a time of growing size on the fresh body, what each cost.
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub cut_cost: Vec<CutCost>,
    /// `--cut --split-cuts N`: N cuts that each split one cell (its whole cross-section
    /// severed or removed), per mode: the medians of what a topology change costs.
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub split_cost: Vec<SplitCost>,
    /// With `--cut`: how much the contact model's 6×6 changed between two of its refreshes,
    /// by how many steps apart they were (what a model of that age is off by).
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub model_change: Vec<ModelChange>,
}

/// `incise bench sim --compare-method M`: the main run again with method M, same trajectory.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct MethodComparison {
    pub method: String,
    pub step: Timing,
    pub steps_per_s_median: f64,
    pub phases: BTreeMap<String, Timing>,
    pub iterations_mean: f64,
    pub residual_max: f64,
    /// The main run's median steps/s over this method's.
    pub speedup: f64,
}

/// `incise bench sim --cut`: the first tool's contact-model stiffness K (6×6) at two refreshes
/// `lag_steps` apart, ‖K_i − K_j‖_F / ‖K_i‖_F over every such pair of the run.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ModelChange {
    pub lag_steps: u64,
    pub samples: usize,
    pub median: f64,
    pub p90: f64,
    pub max: f64,
}

/// One cut of `incise bench sim --cut`'s cost table: a square patch of faces severed
/// (`separate`) or a slab of voxels removed (`remove`) on the body at rest, timed by itself.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct CutCost {
    pub mode: String,
    /// The patch's side, voxels (side² faces or voxels asked for).
    pub side: usize,
    /// What the cut did: faces newly severed, voxels removed.
    pub severed_faces: usize,
    pub removed_voxels: usize,
    /// Elements or nodes came or went (the system's pattern and the solver's analysis follow).
    pub topology_changed: bool,
    /// The branched grid's update with the state's transfer, and the surface's re-extraction, ms.
    pub grid_update_ms: f64,
    pub remesh_ms: f64,
    /// The step after the cut, and its solve (which renews what the topology change voided), ms.
    pub next_step_ms: f64,
    pub next_solve_ms: f64,
}

/// `incise bench sim --cut --split-cuts N`, one mode: N cuts on the body at rest, each a
/// cell's cross-section (side 2^levels voxels, on the cell grid, in a cell of its own), each
/// followed by one step; medians over those that changed the topology.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SplitCost {
    pub mode: String,
    /// Cuts made, and how many of them changed the topology (the medians' samples).
    pub cuts: usize,
    pub topology_changes: usize,
    /// Faces severed or voxels removed by each cut (side²).
    pub size: usize,
    /// None where no cut changed the topology.
    pub grid_update_ms: Option<f64>,
    pub remesh_ms: Option<f64>,
    pub next_step_ms: Option<f64>,
    pub next_solve_ms: Option<f64>,
}

/// One cutting mode's run of `incise bench sim --cut`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct CutModeBench {
    pub mode: String,
    pub step: Timing,
    pub steps_per_s_median: f64,
    pub removed_voxels: usize,
    pub severed_faces: usize,
    pub mass_before_kg: f64,
    pub mass_after_kg: f64,
    pub elements_after: usize,
    pub triangles_after: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_info_json_has_the_documented_keys() {
        let info = SceneInfo {
            source: "x".into(),
            dims: [1, 2, 3],
            fine_voxels: 6,
            labels: [(1, 6)].into_iter().collect(),
            levels: 0,
            cells: 6,
            elements: 6,
            superimposed_cells: 0,
            nodes: 24,
            fixed_nodes: 0,
            dofs: 72,
            components: 1,
            mass_kg: 1.0,
            volume_m3: 1e-3,
            spacing_m: [0.1; 3],
            element_size_m: [0.1; 3],
            build_s: 0.0,
            cut_voxels: 0,
            severed_faces: 0,
            cut_mode: "separate".into(),
        };
        let v: serde_json::Value = serde_json::to_value(&info).unwrap();
        for k in [
            "fine_voxels",
            "labels",
            "levels",
            "cells",
            "elements",
            "superimposed_cells",
            "nodes",
            "dofs",
            "mass_kg",
            "volume_m3",
            "spacing_m",
        ] {
            assert!(v.get(k).is_some(), "missing {k}");
        }
        assert_eq!(v["labels"]["1"], 6);
        let back: SceneInfo = serde_json::from_value(v).unwrap();
        assert_eq!(back, info);
    }
}

/// Serde for fixed-size arrays longer than serde's derive supports (ContactModel's 6×6 matrices
/// and 64 contacts): a tuple of N elements — what CDR and the `.msg` `T[N]` fields expect (no
/// length prefix).
pub mod fixed {
    use serde::de::{Deserialize, Deserializer, Error, SeqAccess, Visitor};
    use serde::ser::{Serialize, SerializeTuple, Serializer};

    pub fn serialize<S: Serializer, T: Serialize, const N: usize>(
        a: &[T; N],
        s: S,
    ) -> Result<S::Ok, S::Error> {
        let mut t = s.serialize_tuple(N)?;
        for x in a {
            t.serialize_element(x)?;
        }
        t.end()
    }

    pub fn deserialize<'de, D, T, const N: usize>(d: D) -> Result<[T; N], D::Error>
    where
        D: Deserializer<'de>,
        T: Deserialize<'de> + Copy + Default,
    {
        struct V<T, const N: usize>(std::marker::PhantomData<T>);
        impl<'de, T: Deserialize<'de> + Copy + Default, const N: usize> Visitor<'de> for V<T, N> {
            type Value = [T; N];
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                write!(f, "an array of {N} elements")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<[T; N], A::Error> {
                let mut out = [T::default(); N];
                for (i, slot) in out.iter_mut().enumerate() {
                    *slot = seq
                        .next_element()?
                        .ok_or_else(|| A::Error::invalid_length(i, &self))?;
                }
                Ok(out)
            }
        }
        d.deserialize_tuple(N, V::<T, N>(std::marker::PhantomData))
    }
}
