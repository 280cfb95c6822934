//! Scene files (TOML, documented key by key in `config/README.md`): the volume, the grid levels,
//! materials per label, fixed regions and the solver. Every error names the file, the line and the
//! key. Built-in scenes (`liver`, `breast`, `cantilever`, `sphere`, `u-tube`, `brain`) are the files in
//! `config/`, compiled in, so a name works wherever a path does.

use crate::error::{SceneError, VolumeError};
use crate::grid::{BranchedGrid, Material, Materials};
use crate::sim::{Simulation, SolverParams};
use crate::solver::Method;
use crate::tool::Tool;
use crate::volume::LabelVolume;
use crate::{nifti, phantom};
use nalgebra::Vector3;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use toml::Spanned;

mod file;
mod sections;
mod tools;

use file::{Ctx, SceneFile};
use sections::{
    parse_collision, parse_cuts, parse_cutting, parse_fixed, parse_levels, parse_materials,
    parse_min_fragment, parse_solver, parse_volume,
};
use tools::parse_tools;

/// The scenes compiled into the binary.
pub const BUILTIN: [(&str, &str); 10] = [
    ("liver", include_str!("../../../../config/liver.toml")),
    ("breast", include_str!("../../../../config/breast.toml")),
    (
        "cantilever",
        include_str!("../../../../config/cantilever.toml"),
    ),
    ("sphere", include_str!("../../../../config/sphere.toml")),
    ("u-tube", include_str!("../../../../config/u-tube.toml")),
    ("brain", include_str!("../../../../config/brain.toml")),
    (
        "brain-1mm",
        include_str!("../../../../config/brain-1mm.toml"),
    ),
    ("fold", include_str!("../../../../config/fold.toml")),
    ("flaps", include_str!("../../../../config/flaps.toml")),
    ("flap", include_str!("../../../../config/flap.toml")),
];

pub fn builtin(name: &str) -> Option<&'static str> {
    BUILTIN.iter().find(|(n, _)| *n == name).map(|(_, s)| *s)
}

/// A region whose nodes do not move.
#[derive(Clone, Debug, PartialEq)]
pub enum FixedRegion {
    /// Axis-aligned box in world coordinates (m), bounds inclusive.
    Box {
        min: Vector3<f64>,
        max: Vector3<f64>,
    },
    /// Every node next to a voxel of this label.
    Label(u32),
}

/// A loaded scene.
#[derive(Clone, Debug)]
pub struct Scene {
    /// The file, or `builtin:NAME`.
    pub source: PathBuf,
    /// The TOML text (kept for session metadata).
    pub text: String,
    pub volume: LabelVolume,
    pub levels: u32,
    pub materials: Materials,
    pub fixed: Vec<FixedRegion>,
    /// Line of each fixed region in `source` (for messages).
    pub fixed_lines: Vec<usize>,
    pub solver: SolverParams,
    /// The `[tool]` or `[[tool]]`s, one per device (ids distinct).
    pub tools: Vec<Tool>,
    /// `[collision]`: collision between cut parts and folds, if the scene asks for it.
    pub collision: Option<crate::collide::LdiParams>,
    /// `[[cut]]` boxes (world, m), cut at the start as `cut_mode` says.
    pub cuts: Vec<(Vector3<f64>, Vector3<f64>)>,
    /// `[cutting] mode`: sever faces (default) or remove voxels.
    pub cut_mode: crate::cut::CutMode,
    /// `[cutting] refine_to`: the level the cells a cut reaches (and their neighbours) are
    /// refined to in `separate` mode; None: not refined.
    pub refine_to: Option<u32>,
    /// `[cutting] min_fragment_voxels`: a part a cut frees with at most this many voxels is
    /// dropped (0: every part kept).
    pub min_fragment_voxels: u32,
}

/// The TOML text of a scene file or built-in scene (what a recording keeps of its scene).
pub fn source_text(spec: &str) -> Option<String> {
    match incise_msgs::limits::read_text(Path::new(spec)) {
        Ok(t) => Some(t),
        Err(_) => builtin(spec).map(str::to_string),
    }
}

/// A scene from a TOML file, a built-in name or a bare NIfTI label volume (`.nii`, `.nii.gz`:
/// 3 levels), at `levels` if given (what every `incise` command takes as its scene).
pub fn open(input: &str, levels: Option<u32>) -> Result<Scene, SceneError> {
    let mut scene = if input.ends_with(".nii") || input.ends_with(".nii.gz") {
        let vol = nifti::read(Path::new(input))?;
        vol.has_tissue().map_err(|source| SceneError::Volume {
            path: input.into(),
            source,
        })?;
        Scene::from_volume(vol, 3, PathBuf::from(input))
    } else {
        Scene::load(input)?
    };
    if let Some(l) = levels {
        if l > 10 {
            return Err(SceneError::Levels(l));
        }
        scene.levels = l;
    }
    Ok(scene)
}

impl Scene {
    /// Load a scene file, or a built-in scene by name.
    pub fn load(spec: &str) -> Result<Scene, SceneError> {
        let path = Path::new(spec);
        if path.exists() {
            let src = incise_msgs::limits::read_text(path).map_err(|source| SceneError::Io {
                path: path.into(),
                source,
            })?;
            let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
            return Self::parse(&src, path, &base);
        }
        if let Some(src) = builtin(spec) {
            let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config");
            return Self::parse(src, &PathBuf::from(format!("builtin:{spec}")), &base);
        }
        Err(SceneError::Io {
            path: path.into(),
            source: std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!(
                    "no such file, and not a built-in scene ({})",
                    BUILTIN
                        .iter()
                        .map(|(n, _)| *n)
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            ),
        })
    }

    /// A scene around a bare label volume: default material, no fixed region, default solver.
    pub fn from_volume(volume: LabelVolume, levels: u32, source: PathBuf) -> Scene {
        Scene {
            source,
            text: String::new(),
            volume,
            levels,
            materials: Materials::uniform(Material::default_tissue()),
            fixed: Vec::new(),
            fixed_lines: Vec::new(),
            solver: SolverParams::default(),
            tools: Vec::new(),
            collision: None,
            cuts: Vec::new(),
            cut_mode: crate::cut::CutMode::default(),
            refine_to: None,
            min_fragment_voxels: 0,
        }
    }

    /// Parse scene TOML; relative NIfTI paths resolve against `base`.
    pub fn parse(src: &str, path: &Path, base: &Path) -> Result<Scene, SceneError> {
        let cx = Ctx { path, src };
        let file: SceneFile = toml::from_str(src).map_err(|e| SceneError::Parse {
            path: path.into(),
            message: e.to_string(),
        })?;
        let volume = parse_volume(&cx, &file.volume, base)?;
        let levels = parse_levels(&cx, &file.grid)?;
        let materials = parse_materials(&cx, &file)?;
        let fixed = parse_fixed(&cx, &file.fixed)?;
        let solver = parse_solver(&cx, &file.solver)?;
        let tools = parse_tools(&cx, &file.tool.0)?;
        let collision = match &file.collision {
            None => None,
            Some(c) => Some(parse_collision(&cx, c, &volume, tools.first())?),
        };
        let (cut_mode, refine_to) = parse_cutting(&cx, &file.cutting, levels)?;
        let min_fragment_voxels = parse_min_fragment(&cx, &file.cutting)?;
        let cuts = parse_cuts(&cx, &file.cut, &volume, cut_mode)?;
        Ok(Scene {
            tools,
            collision,
            cuts,
            cut_mode,
            refine_to,
            min_fragment_voxels,
            source: path.into(),
            text: src.into(),
            volume,
            levels,
            materials,
            fixed_lines: fixed
                .iter()
                .map(|(_, span)| cx.line(span.clone()))
                .collect(),
            fixed: fixed.into_iter().map(|(f, _)| f).collect(),
            solver,
        })
    }

    /// Build the branched grid (progress as in [`BranchedGrid::build`]).
    pub fn build_grid(&self, progress: &mut dyn FnMut(usize, usize)) -> BranchedGrid {
        BranchedGrid::build(&self.volume, self.levels, &self.materials, progress)
    }

    /// Which nodes the fixed regions hold. A region that holds no node is an error: it is
    /// almost always a unit mistake (mm for m) or a label that is not in the volume.
    pub fn fixed_nodes(&self, grid: &BranchedGrid) -> Result<Vec<bool>, SceneError> {
        let mut fixed = vec![false; grid.nodes()];
        let tol = 1e-9 * grid.cell_size.iter().cloned().fold(0.0, f64::max);
        let s = 1usize << grid.levels;
        for (i, f) in self.fixed.iter().enumerate() {
            let mut count = 0;
            let mut hold = |n: u32, fixed: &mut Vec<bool>| {
                count += !fixed[n as usize] as usize;
                fixed[n as usize] = true;
            };
            match f {
                FixedRegion::Box { min, max } => {
                    for n in 0..grid.nodes() {
                        let w = self.volume.frame.to_world(&grid.node_rest(n));
                        if (0..3).all(|d| w[d] >= min[d] - tol && w[d] <= max[d] + tol) {
                            hold(n as u32, &mut fixed);
                        }
                    }
                }
                FixedRegion::Label(l) => {
                    for el in &grid.elements {
                        // an element made only of the held tissue is held whole
                        if el
                            .voxels
                            .iter()
                            .all(|&g| self.volume.labels[g as usize] == *l)
                        {
                            for &n in &el.nodes {
                                hold(n, &mut fixed);
                            }
                            continue;
                        }
                        for &g in &el.voxels {
                            if self.volume.labels[g as usize] != *l {
                                continue;
                            }
                            if s == 1 {
                                for &n in &el.nodes {
                                    hold(n, &mut fixed);
                                }
                                continue;
                            }
                            // the corner of the cell whose octant holds this voxel
                            let p = grid.voxel_coords(g as usize);
                            let a = (0..3).fold(0, |a, d| {
                                a | (((p[d] - el.origin[d] as usize >= s / 2) as usize) << d)
                            });
                            hold(el.nodes[a], &mut fixed);
                        }
                    }
                }
            }
            if count == 0 && self.region_is_void(f, grid, tol) {
                return Err(SceneError::Field {
                    path: self.source.clone(),
                    line: self.fixed_lines.get(i).copied().unwrap_or(0),
                    field: format!("fixed[{i}]"),
                    why: format!("{f:?} holds no node of the model (box coordinates are metres in the world frame)"),
                });
            }
        }
        Ok(fixed)
    }

    /// Another cutting mode than the file's (a command-line override): its `[[cut]]`s must still
    /// cut something in that mode.
    pub fn set_cut_mode(&mut self, mode: crate::cut::CutMode) -> Result<(), SceneError> {
        for (i, &(lo, hi)) in self.cuts.iter().enumerate() {
            let empty = match mode {
                crate::cut::CutMode::Remove => cut_voxels(&self.volume, lo, hi).next().is_none(),
                crate::cut::CutMode::Separate => cut_faces(&self.volume, lo, hi).is_empty(),
            };
            if empty {
                return Err(SceneError::Field {
                    path: self.source.clone(),
                    line: 0,
                    field: format!("cut[{i}].box"),
                    why: format!("cuts nothing in `{}` mode", mode.name()),
                });
            }
        }
        self.cut_mode = mode;
        Ok(())
    }

    /// The first tool (a one-tool scene's `[tool]`).
    pub fn tool(&self) -> Option<&Tool> {
        self.tools.first()
    }

    fn region_is_void(&self, f: &FixedRegion, grid: &BranchedGrid, tol: f64) -> bool {
        match f {
            FixedRegion::Label(l) => !self.volume.labels.contains(l),
            FixedRegion::Box { min, max } => !(0..grid.nodes()).any(|n| {
                let w = self.volume.frame.to_world(&grid.node_rest(n));
                (0..3).all(|d| w[d] >= min[d] - tol && w[d] <= max[d] + tol)
            }),
        }
    }

    /// Simulation, embedded surface and the scene's tool.
    pub fn tissue(
        &self,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<crate::tissue::Tissue, SceneError> {
        let mut t =
            crate::tissue::Tissue::with_tools(self.simulation(progress)?, self.tools.clone());
        t.cut_mode = self.cut_mode;
        t.refine_to = self.refine_to.unwrap_or(u32::MAX);
        t.min_fragment_voxels = self.min_fragment_voxels;
        for &(lo, hi) in &self.cuts {
            match self.cut_mode {
                crate::cut::CutMode::Remove => {
                    let voxels: Vec<u32> = cut_voxels(&self.volume, lo, hi).collect();
                    t.remove_voxels(&voxels);
                }
                crate::cut::CutMode::Separate => {
                    t.sever_faces(&cut_faces(&self.volume, lo, hi));
                }
            }
        }
        // the planned cuts are the scene's: a checkpoint replays only the session's
        t.cut_log.clear();
        t.part_collision = self.collision.map(|p| {
            crate::tissue::PartCollision::new(p, Box::<crate::collide::CpuLdi>::default())
        });
        Ok(t)
    }

    /// Grid, fixed nodes and solver: a ready simulation.
    pub fn simulation(
        &self,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<Simulation, SceneError> {
        let grid = self.build_grid(progress);
        let fixed = self.fixed_nodes(&grid)?;
        Ok(Simulation::new(
            grid,
            self.volume.frame.clone(),
            self.solver.clone(),
            fixed,
        ))
    }
}

/// Default penalty stiffness per unit contact area, Pa/m: 1 N at 1 mm over 1 cm².
pub const DEFAULT_CONTACT_STIFFNESS: f64 = 1e7;

/// Default stiffness of a grasper's hold, N/m: 1 N of pull stretches it by 1 mm.
pub const DEFAULT_GRASP_STIFFNESS: f64 = 1e3;

/// Non-empty voxels whose (world) centres lie in the box [lo, hi].
fn cut_voxels(
    volume: &LabelVolume,
    lo: Vector3<f64>,
    hi: Vector3<f64>,
) -> impl Iterator<Item = u32> + '_ {
    (0..volume.labels.len()).filter_map(move |g| {
        if volume.labels[g] == 0 {
            return None;
        }
        let c = volume
            .frame
            .to_world(&volume.voxel_centre(volume.coords(g)));
        (0..3)
            .all(|d| c[d] >= lo[d] && c[d] <= hi[d])
            .then_some(g as u32)
    })
}

/// Faces between two non-empty voxels whose centres' segment crosses the mid-plane of the box
/// [lo, hi] across its thinnest extent (world frame), within the box: a `[[cut]]` in `separate`
/// mode. A box flat on an axis (min = max) is a cut along that plane.
pub(crate) fn cut_faces(volume: &LabelVolume, lo: Vector3<f64>, hi: Vector3<f64>) -> Vec<u64> {
    let centre = (lo + hi) / 2.0;
    let half = (hi - lo) / 2.0;
    let axis = (0..3).min_by(|&i, &j| half[i].total_cmp(&half[j])).unwrap();
    let dims = volume.dims;
    let world = |g: usize| {
        volume
            .frame
            .to_world(&volume.voxel_centre(volume.coords(g)))
    };
    let reach = volume.spacing.iter().cloned().fold(0.0, f64::max);
    let mut faces = Vec::new();
    for g in 0..volume.labels.len() {
        if volume.labels[g] == 0 {
            continue;
        }
        let a = world(g);
        // only voxels within a voxel of the box can have a crossing face
        if (0..3).any(|d| a[d] < lo[d] - reach || a[d] > hi[d] + reach) {
            continue;
        }
        let p = volume.coords(g);
        for d in 0..3 {
            if p[d] + 1 >= dims[d] {
                continue;
            }
            let h = g + [1, dims[0], dims[0] * dims[1]][d];
            if volume.labels[h] == 0 {
                continue;
            }
            let b = world(h);
            if crate::cut::segment_crosses_rectangle(&(a - centre), &(b - centre), axis, &half) {
                faces.push(crate::grid::face_key(g, d));
            }
        }
    }
    faces
}

/// Layers a ray may hold by default (a cut, folded body crosses a ray a few times).
pub const DEFAULT_MAX_LAYERS: u32 = 32;

/// `[collision]`'s defaults: a pixel of the finest voxel spacing (it resolves what the surface
/// resolves) and the tool's penalty stiffness.
pub fn default_collision(volume: &LabelVolume, tool: Option<&Tool>) -> crate::collide::LdiParams {
    crate::collide::LdiParams {
        pixel: volume.spacing.iter().cloned().fold(f64::INFINITY, f64::min),
        max_layers: DEFAULT_MAX_LAYERS,
        stiffness: tool.map_or(DEFAULT_CONTACT_STIFFNESS, |t| t.contact_stiffness),
    }
}
