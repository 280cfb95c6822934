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

/// The scenes compiled into the binary.
pub const BUILTIN: [(&str, &str); 9] = [
    ("liver", include_str!("../../../config/liver.toml")),
    ("breast", include_str!("../../../config/breast.toml")),
    (
        "cantilever",
        include_str!("../../../config/cantilever.toml"),
    ),
    ("sphere", include_str!("../../../config/sphere.toml")),
    ("u-tube", include_str!("../../../config/u-tube.toml")),
    ("brain", include_str!("../../../config/brain.toml")),
    ("fold", include_str!("../../../config/fold.toml")),
    ("flaps", include_str!("../../../config/flaps.toml")),
    ("flap", include_str!("../../../config/flap.toml")),
];

pub fn builtin(name: &str) -> Option<&'static str> {
    BUILTIN.iter().find(|(n, _)| *n == name).map(|(_, s)| *s)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneFile {
    volume: VolumeSection,
    #[serde(default)]
    grid: GridSection,
    #[serde(default)]
    material: Vec<MaterialSection>,
    default_material: Option<DefaultMaterialSection>,
    #[serde(default)]
    fixed: Vec<FixedSection>,
    #[serde(default)]
    solver: SolverSection,
    #[serde(default)]
    tool: OneOrMany<ToolSection>,
    collision: Option<CollisionSection>,
    #[serde(default)]
    cut: Vec<CutSection>,
}

/// `[[cut]]`: voxels removed before the first step (a cut planned ahead).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CutSection {
    #[serde(rename = "box")]
    bbox: Spanned<BoxSpec>,
}

/// `[collision]`: collision between cut parts and folds (layered depth images, paper §3).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CollisionSection {
    pixel: Option<Spanned<f64>>,
    stiffness: Option<Spanned<f64>>,
    max_layers: Option<Spanned<i64>>,
}

/// `[tool]` (one) or `[[tool]]` (several): a TOML table or an array of tables.
struct OneOrMany<T>(Vec<T>);

impl<T> Default for OneOrMany<T> {
    fn default() -> Self {
        Self(Vec::new())
    }
}

impl<'de, T: Deserialize<'de>> Deserialize<'de> for OneOrMany<T> {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V<T>(std::marker::PhantomData<T>);
        impl<'de, T: Deserialize<'de>> serde::de::Visitor<'de> for V<T> {
            type Value = OneOrMany<T>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a [tool] table or [[tool]] tables")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                m: A,
            ) -> Result<Self::Value, A::Error> {
                T::deserialize(serde::de::value::MapAccessDeserializer::new(m))
                    .map(|t| OneOrMany(vec![t]))
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                s: A,
            ) -> Result<Self::Value, A::Error> {
                Vec::<T>::deserialize(serde::de::value::SeqAccessDeserializer::new(s))
                    .map(OneOrMany)
            }
        }
        d.deserialize_any(V(std::marker::PhantomData))
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ToolSection {
    id: Option<Spanned<i64>>,
    name: Option<String>,
    /// Device profile of its driver (generic, omni, touch-wrench, forcedimension,
    /// forcedimension-omega7, dvrk-mtm or a file).
    profile: Option<String>,
    namespace: Option<String>,
    shape: Spanned<String>,
    jaw_half_extents: Option<Spanned<[f64; 3]>>,
    grasp_stiffness: Option<Spanned<f64>>,
    close_below: Option<Spanned<f64>>,
    close_buttons: Option<Spanned<i64>>,
    max_grasp_voxels: Option<Spanned<i64>>,
    radius: Option<Spanned<f64>>,
    cut_radius: Option<Spanned<f64>>,
    length: Option<Spanned<f64>>,
    half_extents: Option<Spanned<[f64; 3]>>,
    cut_half_extents: Option<Spanned<[f64; 3]>>,
    height: Option<Spanned<f64>>,
    thickness: Option<Spanned<f64>>,
    edge_radius: Option<Spanned<f64>>,
    contact_stiffness: Option<Spanned<f64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct VolumeSection {
    nifti: Option<Spanned<String>>,
    phantom: Option<Spanned<String>>,
    size: Option<Spanned<Vec<i64>>>,
    voxel_size: Option<Spanned<toml::Value>>,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct GridSection {
    levels: Option<Spanned<i64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MaterialSection {
    label: Spanned<i64>,
    name: Option<String>,
    young_modulus: Spanned<f64>,
    poisson_ratio: Spanned<f64>,
    density: Spanned<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DefaultMaterialSection {
    name: Option<String>,
    young_modulus: Spanned<f64>,
    poisson_ratio: Spanned<f64>,
    density: Spanned<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FixedSection {
    #[serde(rename = "box")]
    bbox: Option<Spanned<BoxSpec>>,
    label: Option<Spanned<i64>>,
}

#[derive(Deserialize, Clone, Copy)]
#[serde(deny_unknown_fields)]
struct BoxSpec {
    min: [f64; 3],
    max: [f64; 3],
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct SolverSection {
    dt: Option<Spanned<f64>>,
    gravity: Option<Spanned<toml::Value>>,
    rayleigh_mass: Option<Spanned<f64>>,
    rayleigh_stiffness: Option<Spanned<f64>>,
    method: Option<Spanned<String>>,
    tolerance: Option<Spanned<f64>>,
    max_iterations: Option<Spanned<i64>>,
    refactor_iterations: Option<Spanned<i64>>,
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
    /// `[[cut]]` boxes (world, m): the voxels whose centres they hold are removed at the start.
    pub cuts: Vec<(Vector3<f64>, Vector3<f64>)>,
}

struct Ctx<'a> {
    path: &'a Path,
    src: &'a str,
}

impl Ctx<'_> {
    fn line(&self, span: std::ops::Range<usize>) -> usize {
        self.src[..span.start.min(self.src.len())]
            .matches('\n')
            .count()
            + 1
    }
    fn err<T>(
        &self,
        span: std::ops::Range<usize>,
        field: &str,
        why: impl Into<String>,
    ) -> Result<T, SceneError> {
        Err(SceneError::Field {
            path: self.path.into(),
            line: self.line(span),
            field: field.into(),
            why: why.into(),
        })
    }
}

/// The TOML text of a scene file or built-in scene (what a recording keeps of its scene).
pub fn source_text(spec: &str) -> Option<String> {
    match std::fs::read_to_string(spec) {
        Ok(t) => Some(t),
        Err(_) => builtin(spec).map(str::to_string),
    }
}

/// A scene from a TOML file, a built-in name or a bare NIfTI label volume (`.nii`, `.nii.gz`:
/// 3 levels), at `levels` if given (what every `incise` command takes as its scene).
pub fn open(input: &str, levels: Option<u32>) -> Result<Scene, SceneError> {
    let mut scene = if input.ends_with(".nii") || input.ends_with(".nii.gz") {
        let vol = nifti::read(Path::new(input))?;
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
            let src = std::fs::read_to_string(path).map_err(|source| SceneError::Io {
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
        let cuts = parse_cuts(&cx, &file.cut, &volume)?;
        Ok(Scene {
            tools,
            collision,
            cuts,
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
                                a | (((p[d] - el.cell[d] as usize * s >= s / 2) as usize) << d)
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
        for &(lo, hi) in &self.cuts {
            let voxels: Vec<u32> = cut_voxels(&self.volume, lo, hi).collect();
            t.remove_voxels(&voxels);
        }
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

/// Layers a ray may hold by default (a cut, folded body crosses a ray a few times).
pub const DEFAULT_MAX_LAYERS: u32 = 32;

/// `[volume]`: a NIfTI file (relative to `base`) or a phantom with its size and voxel size.
fn parse_volume(cx: &Ctx, v: &VolumeSection, base: &Path) -> Result<LabelVolume, SceneError> {
    let (path, src) = (cx.path, cx.src);
    let volume = match (&v.nifti, &v.phantom) {
        (Some(_), Some(p)) => return cx.err(p.span(), "volume.phantom", "give either `nifti` or `phantom`, not both"),
        (None, None) => {
            return Err(SceneError::Field {
                path: path.into(),
                line: cx.line(src.find("[volume]").map(|s| s..s).unwrap_or(0..0)),
                field: "volume".into(),
                why: "needs `nifti = \"file.nii.gz\"` or `phantom = \"box\"|\"sphere\"|\"u-tube\"|\"liver\"|\"breast\"`".into(),
            })
        }
        (Some(n), None) => {
            for (name, span) in [("size", v.size.as_ref().map(|s| s.span())), ("voxel_size", v.voxel_size.as_ref().map(|s| s.span()))] {
                if let Some(span) = span {
                    return cx.err(span, &format!("volume.{name}"), "applies to phantoms only: a NIfTI file brings its own (never resampled silently)");
                }
            }
            let p = base.join(n.get_ref());
            nifti::read(&p)?
        }
        (None, Some(ph)) => {
            let name = ph.get_ref().as_str();
            let Some((dsize, dvox)) = phantom::defaults(name) else {
                return cx.err(ph.span(), "volume.phantom", VolumeError::UnknownPhantom(name.into()).to_string());
            };
            let size = match &v.size {
                None => dsize,
                Some(s) => {
                    let a = s.get_ref();
                    if a.len() != 3 || a.iter().any(|&d| d < 1) {
                        return cx.err(s.span(), "volume.size", format!("{a:?}: expected [nx, ny, nz] with every entry ≥ 1 (voxels)"));
                    }
                    [a[0] as usize, a[1] as usize, a[2] as usize]
                }
            };
            let voxel = match &v.voxel_size {
                None => dvox,
                Some(s) => match vec3_or_scalar(s.get_ref()) {
                    Some(x) if x.iter().all(|c| c.is_finite() && *c > 0.0) => x,
                    _ => return cx.err(s.span(), "volume.voxel_size", format!("{}: expected a length > 0 in metres, or [dx, dy, dz]", s.get_ref())),
                },
            };
            let span = v.size.as_ref().map(|s| s.span()).unwrap_or(ph.span());
            match phantom::build(name, size, voxel) {
                Ok(vol) => vol,
                Err(e) => return cx.err(span, "volume.size", e.to_string()),
            }
        }
    };

    Ok(volume)
}

/// `[grid]`: the number of levels of the branched grid.
fn parse_levels(cx: &Ctx, g: &GridSection) -> Result<u32, SceneError> {
    let levels = match &g.levels {
        None => 3,
        Some(l) => {
            let n = *l.get_ref();
            if !(0..=10).contains(&n) {
                return cx.err(l.span(), "grid.levels", format!("{n}: expected 0 to 10"));
            }
            n as u32
        }
    };

    Ok(levels)
}

/// `[default_material]` and `[[material]]`: each label's elasticity and density.
fn parse_materials(cx: &Ctx, file: &SceneFile) -> Result<Materials, SceneError> {
    let mut materials = Materials {
        list: Vec::new(),
        by_label: BTreeMap::new(),
        default: 0,
    };
    let check_material = |idx: &str,
                          e: &Spanned<f64>,
                          nu: &Spanned<f64>,
                          rho: &Spanned<f64>|
     -> Result<(), SceneError> {
        let (ev, nuv, rhov) = (*e.get_ref(), *nu.get_ref(), *rho.get_ref());
        if !(ev.is_finite() && ev > 0.0) {
            return cx.err(
                e.span(),
                &format!("{idx}.young_modulus"),
                format!("{ev}: expected a finite modulus > 0 (Pa)"),
            );
        }
        if !(nuv.is_finite() && nuv > -1.0 && nuv < 0.5) {
            return cx.err(
                nu.span(),
                &format!("{idx}.poisson_ratio"),
                format!("{nuv}: expected a value in (−1, 0.5)"),
            );
        }
        if !(rhov.is_finite() && rhov > 0.0) {
            return cx.err(
                rho.span(),
                &format!("{idx}.density"),
                format!("{rhov}: expected a finite density > 0 (kg/m³)"),
            );
        }
        Ok(())
    };
    match &file.default_material {
        Some(d) => {
            check_material(
                "default_material",
                &d.young_modulus,
                &d.poisson_ratio,
                &d.density,
            )?;
            materials.list.push(Material {
                name: d.name.clone().unwrap_or_else(|| "default".into()),
                young_modulus: *d.young_modulus.get_ref(),
                poisson_ratio: *d.poisson_ratio.get_ref(),
                density: *d.density.get_ref(),
            });
        }
        None => materials.list.push(Material::default_tissue()),
    }
    for (i, m) in file.material.iter().enumerate() {
        let idx = format!("material[{i}]");
        let label = *m.label.get_ref();
        if !(1..=u32::MAX as i64).contains(&label) {
            return cx.err(
                m.label.span(),
                &format!("{idx}.label"),
                format!("{label}: labels are integers ≥ 1 (0 is empty space)"),
            );
        }
        if materials.by_label.contains_key(&(label as u32)) {
            return cx.err(
                m.label.span(),
                &format!("{idx}.label"),
                format!("label {label} is given a material twice"),
            );
        }
        check_material(&idx, &m.young_modulus, &m.poisson_ratio, &m.density)?;
        materials.list.push(Material {
            name: m.name.clone().unwrap_or_else(|| format!("label {label}")),
            young_modulus: *m.young_modulus.get_ref(),
            poisson_ratio: *m.poisson_ratio.get_ref(),
            density: *m.density.get_ref(),
        });
        materials
            .by_label
            .insert(label as u32, (materials.list.len() - 1) as u16);
    }

    Ok(materials)
}

/// `[[fixed]]`: clamped regions (a box or a label), each with its span for line numbers.
fn parse_fixed(
    cx: &Ctx,
    sections: &[FixedSection],
) -> Result<Vec<(FixedRegion, std::ops::Range<usize>)>, SceneError> {
    let mut fixed = Vec::new();
    for (i, f) in sections.iter().enumerate() {
        let idx = format!("fixed[{i}]");
        match (&f.bbox, &f.label) {
            (Some(b), None) => {
                let bs = b.get_ref();
                let ok = bs.min.iter().chain(&bs.max).all(|c| c.is_finite())
                    && (0..3).all(|d| bs.min[d] <= bs.max[d]);
                if !ok {
                    return cx.err(
                        b.span(),
                        &format!("{idx}.box"),
                        "expected finite min ≤ max on every axis (m)",
                    );
                }
                fixed.push((
                    FixedRegion::Box {
                        min: Vector3::from(bs.min),
                        max: Vector3::from(bs.max),
                    },
                    b.span(),
                ));
            }
            (None, Some(l)) => {
                let n = *l.get_ref();
                if !(1..=u32::MAX as i64).contains(&n) {
                    return cx.err(
                        l.span(),
                        &format!("{idx}.label"),
                        format!("{n}: labels are integers ≥ 1"),
                    );
                }
                fixed.push((FixedRegion::Label(n as u32), l.span()));
            }
            _ => {
                let span = f
                    .bbox
                    .as_ref()
                    .map(|b| b.span())
                    .or(f.label.as_ref().map(|l| l.span()))
                    .unwrap_or(0..0);
                return cx.err(
                    span,
                    &idx,
                    "give exactly one of `box = { min = [..], max = [..] }` or `label = n`",
                );
            }
        }
    }

    Ok(fixed)
}

/// `[solver]`: the time step, damping, tolerance, gravity, method and iteration limits.
fn parse_solver(cx: &Ctx, s: &SolverSection) -> Result<SolverParams, SceneError> {
    let mut solver = SolverParams::default();
    let pos = |x: &Option<Spanned<f64>>,
               name: &str,
               allow_zero: bool|
     -> Result<Option<f64>, SceneError> {
        match x {
            None => Ok(None),
            Some(v) => {
                let f = *v.get_ref();
                if f.is_finite() && (f > 0.0 || (allow_zero && f == 0.0)) {
                    Ok(Some(f))
                } else {
                    cx.err(
                        v.span(),
                        &format!("solver.{name}"),
                        format!(
                            "{f}: expected a finite value {}",
                            if allow_zero { "≥ 0" } else { "> 0" }
                        ),
                    )
                }
            }
        }
    };
    if let Some(dt) = pos(&s.dt, "dt", false)? {
        solver.dt = dt;
    }
    if let Some(a) = pos(&s.rayleigh_mass, "rayleigh_mass", true)? {
        solver.rayleigh_mass = a;
    }
    if let Some(b) = pos(&s.rayleigh_stiffness, "rayleigh_stiffness", true)? {
        solver.rayleigh_stiffness = b;
    }
    if let Some(t) = pos(&s.tolerance, "tolerance", false)? {
        solver.tolerance = t;
    }
    if let Some(g) = &s.gravity {
        match g.get_ref() {
            toml::Value::Float(_) | toml::Value::Integer(_) => {
                let m = vec3_or_scalar(g.get_ref()).unwrap()[0];
                if !m.is_finite() {
                    return cx.err(g.span(), "solver.gravity", "must be finite");
                }
                solver.gravity = Vector3::new(0.0, 0.0, -m.abs());
            }
            other => match vec3_or_scalar(other) {
                Some(v) if v.iter().all(|c| c.is_finite()) => solver.gravity = Vector3::from(v),
                _ => {
                    return cx.err(
                        g.span(),
                        "solver.gravity",
                        format!("{other}: expected [gx, gy, gz] (m/s²) or a magnitude along −z"),
                    )
                }
            },
        }
    }
    if let Some(m) = &s.method {
        solver.method = match m.get_ref().parse::<Method>() {
            Ok(method) => method,
            Err(why) => return cx.err(m.span(), "solver.method", why),
        };
    }
    for (field, value, target) in [
        (
            "max_iterations",
            &s.max_iterations,
            &mut solver.max_iterations,
        ),
        (
            "refactor_iterations",
            &s.refactor_iterations,
            &mut solver.refactor_iterations,
        ),
    ] {
        if let Some(v) = value {
            let n = *v.get_ref();
            if !(1..=1_000_000).contains(&n) {
                return cx.err(
                    v.span(),
                    &format!("solver.{field}"),
                    format!("{n}: expected 1 to 1000000"),
                );
            }
            *target = n as usize;
        }
    }

    Ok(solver)
}

/// `[tool]` or `[[tool]]`: one tool per device, ids unique.
fn parse_tools(cx: &Ctx, list: &[ToolSection]) -> Result<Vec<Tool>, SceneError> {
    let mut tools: Vec<Tool> = Vec::new();
    let many = list.len() > 1;
    for (i, t) in list.iter().enumerate() {
        let key = if many {
            format!("tool[{i}]")
        } else {
            "tool".into()
        };
        if i == incise_msgs::shm::MAX_TOOLS {
            return cx.err(
                t.shape.span(),
                &key,
                format!(
                    "at most {} tools (the haptic loop serves as many devices)",
                    incise_msgs::shm::MAX_TOOLS
                ),
            );
        }
        let mut tool = parse_tool(cx, t, &key)?;
        tool.id = match &t.id {
            None => i as u32,
            Some(v) if (0..=u32::MAX as i64).contains(v.get_ref()) => *v.get_ref() as u32,
            Some(v) => {
                return cx.err(
                    v.span(),
                    &format!("{key}.id"),
                    format!("{}: expected 0 to {}", v.get_ref(), u32::MAX),
                )
            }
        };
        if let Some(other) = tools.iter().position(|o| o.id == tool.id) {
            let span = t.id.as_ref().map_or(t.shape.span(), |v| v.span());
            return cx.err(
                span,
                &format!("{key}.id"),
                format!(
                    "{}: tool[{other}] has this id already (each device drives one tool)",
                    tool.id
                ),
            );
        }
        if let Some(n) = &t.name {
            tool.name = n.clone();
        }
        if let Some(p) = &t.profile {
            tool.profile = p.clone();
        }
        if let Some(n) = &t.namespace {
            tool.namespace = n.clone();
        }
        tools.push(tool);
    }
    Ok(tools)
}

/// A `[[cut]]` box: its world corners (min, max), m.
type CutBox = (Vector3<f64>, Vector3<f64>);

/// `[[cut]]`: boxes of voxels removed before the first step (each must hold material).
fn parse_cuts(
    cx: &Ctx,
    sections: &[CutSection],
    volume: &LabelVolume,
) -> Result<Vec<CutBox>, SceneError> {
    let mut cuts = Vec::new();
    for (i, c) in sections.iter().enumerate() {
        let bs = c.bbox.get_ref();
        let ok = bs.min.iter().chain(&bs.max).all(|c| c.is_finite())
            && (0..3).all(|d| bs.min[d] <= bs.max[d]);
        let (lo, hi) = (Vector3::from(bs.min), Vector3::from(bs.max));
        if !ok {
            return cx.err(
                c.bbox.span(),
                &format!("cut[{i}].box"),
                "expected finite min ≤ max on every axis (m)",
            );
        }
        if cut_voxels(volume, lo, hi).next().is_none() {
            return cx.err(
                c.bbox.span(),
                &format!("cut[{i}].box"),
                "holds no voxel centre of the material: it would cut nothing",
            );
        }
        cuts.push((lo, hi));
    }
    Ok(cuts)
}

/// `[collision]`'s defaults: a pixel of the finest voxel spacing (it resolves what the surface
/// resolves) and the tool's penalty stiffness.
pub fn default_collision(volume: &LabelVolume, tool: Option<&Tool>) -> crate::collide::LdiParams {
    crate::collide::LdiParams {
        pixel: volume.spacing.iter().cloned().fold(f64::INFINITY, f64::min),
        max_layers: DEFAULT_MAX_LAYERS,
        stiffness: tool.map_or(DEFAULT_CONTACT_STIFFNESS, |t| t.contact_stiffness),
    }
}

fn parse_collision(
    cx: &Ctx,
    c: &CollisionSection,
    volume: &LabelVolume,
    tool: Option<&Tool>,
) -> Result<crate::collide::LdiParams, SceneError> {
    let positive = |v: &Spanned<f64>, key: &str, unit: &str| -> Result<f64, SceneError> {
        let x = *v.get_ref();
        if x.is_finite() && x > 0.0 {
            Ok(x)
        } else {
            cx.err(
                v.span(),
                &format!("collision.{key}"),
                format!("{x}: expected a finite value > 0 ({unit})"),
            )
        }
    };
    let d = default_collision(volume, tool);
    let pixel = match &c.pixel {
        Some(p) => positive(p, "pixel", "m")?,
        None => d.pixel,
    };
    let stiffness = match &c.stiffness {
        Some(k) => positive(k, "stiffness", "Pa/m")?,
        None => d.stiffness,
    };
    let max_layers = match &c.max_layers {
        None => d.max_layers,
        Some(m) => {
            let n = *m.get_ref();
            if !(2..=64).contains(&n) {
                return cx.err(
                    m.span(),
                    "collision.max_layers",
                    format!("{n}: expected 2 to 64 (the GPU path holds 64 per ray)"),
                );
            }
            n as u32
        }
    };
    Ok(crate::collide::LdiParams {
        pixel,
        max_layers,
        stiffness,
    })
}

fn parse_tool(cx: &Ctx, t: &ToolSection, key0: &str) -> Result<Tool, SceneError> {
    let shape = t.shape.get_ref().as_str();
    let need = |v: &Option<Spanned<f64>>, key: &str| -> Result<f64, SceneError> {
        match v {
            None => cx.err(
                t.shape.span(),
                &format!("{key0}.{key}"),
                format!("a `{shape}` tool needs `{key}` (m)"),
            ),
            Some(x) if x.get_ref().is_finite() && *x.get_ref() > 0.0 => Ok(*x.get_ref()),
            Some(x) => cx.err(
                x.span(),
                &format!("{key0}.{key}"),
                format!("{}: expected a finite length > 0 (m)", x.get_ref()),
            ),
        }
    };
    let opt = |v: &Option<Spanned<f64>>, key: &str| -> Result<f64, SceneError> {
        match v {
            None => Ok(0.0),
            Some(x) if x.get_ref().is_finite() && *x.get_ref() >= 0.0 => Ok(*x.get_ref()),
            Some(x) => cx.err(
                x.span(),
                &format!("{key0}.{key}"),
                format!("{}: expected a finite length ≥ 0 (m)", x.get_ref()),
            ),
        }
    };
    let vec3 = |v: &Option<Spanned<[f64; 3]>>,
                key: &str,
                required: bool|
     -> Result<Option<Vector3<f64>>, SceneError> {
        match v {
            None if required => cx.err(
                t.shape.span(),
                &format!("{key0}.{key}"),
                format!("a `{shape}` tool needs `{key} = [hx, hy, hz]` (m)"),
            ),
            None => Ok(None),
            Some(x) if x.get_ref().iter().all(|c| c.is_finite() && *c > 0.0) => {
                Ok(Some(Vector3::from(*x.get_ref())))
            }
            Some(x) => cx.err(
                x.span(),
                &format!("{key0}.{key}"),
                "expected three finite half extents > 0 (m)",
            ),
        }
    };
    let k = match &t.contact_stiffness {
        None => DEFAULT_CONTACT_STIFFNESS,
        Some(x) if x.get_ref().is_finite() && *x.get_ref() > 0.0 => *x.get_ref(),
        Some(x) => {
            return cx.err(
                x.span(),
                &format!("{key0}.contact_stiffness"),
                format!("{}: expected a finite stiffness > 0 (Pa/m)", x.get_ref()),
            )
        }
    };
    let nested = |inner: f64,
                  outer: f64,
                  key: &str,
                  span: std::ops::Range<usize>|
     -> Result<(), SceneError> {
        if inner >= outer {
            return cx.err(span, &format!("{key0}.{key}"), format!("{inner} must be smaller than the repulsion shape ({outer}): the cutting shape is nested inside it"));
        }
        Ok(())
    };
    let span_of = |v: &Option<Spanned<f64>>| v.as_ref().map(|x| x.span()).unwrap_or(t.shape.span());
    Ok(match shape {
        "sphere" => {
            let r = need(&t.radius, "radius")?;
            let c = opt(&t.cut_radius, "cut_radius")?;
            nested(c, r, "cut_radius", span_of(&t.cut_radius))?;
            Tool::sphere(r, c, k)
        }
        "capsule" => {
            let r = need(&t.radius, "radius")?;
            let l = need(&t.length, "length")?;
            let c = opt(&t.cut_radius, "cut_radius")?;
            nested(c, r, "cut_radius", span_of(&t.cut_radius))?;
            Tool::capsule(r, l, c, k)
        }
        "box" => {
            let h = vec3(&t.half_extents, "half_extents", true)?.unwrap();
            let c = vec3(&t.cut_half_extents, "cut_half_extents", false)?;
            if let (Some(c), Some(sp)) = (c, &t.cut_half_extents) {
                if (0..3).any(|d| c[d] >= h[d]) {
                    return cx.err(sp.span(), &format!("{key0}.cut_half_extents"), "must be smaller than half_extents on every axis: the cutting box is nested inside");
                }
            }
            Tool::boxed(h, c, k)
        }
        "blade" => {
            let l = need(&t.length, "length")?;
            let h = need(&t.height, "height")?;
            let th = need(&t.thickness, "thickness")?;
            let e = need(&t.edge_radius, "edge_radius")?;
            nested(e, th / 2.0, "edge_radius", span_of(&t.edge_radius))?;
            Tool::blade(l, h, th, e, k)
        }
        "grasper" => {
            let r = need(&t.radius, "radius")?;
            let l = need(&t.length, "length")?;
            let jaws = vec3(&t.jaw_half_extents, "jaw_half_extents", true)?.unwrap();
            let gk = match &t.grasp_stiffness {
                None => DEFAULT_GRASP_STIFFNESS,
                Some(x) if x.get_ref().is_finite() && *x.get_ref() > 0.0 => *x.get_ref(),
                Some(x) => {
                    return cx.err(
                        x.span(),
                        &format!("{key0}.grasp_stiffness"),
                        format!("{}: expected a finite stiffness > 0 (N/m)", x.get_ref()),
                    )
                }
            };
            let mut tool = Tool::grasper(r, l, jaws, k, gk);
            grasp_settings(cx, t, key0, tool.grasp.as_mut().expect("a grasper grasps"))?;
            tool
        }
        other => {
            return cx.err(
                t.shape.span(),
                &format!("{key0}.shape"),
                format!(
                "`{other}`: expected \"sphere\", \"capsule\", \"box\", \"blade\" or \"grasper\""
            ),
            )
        }
    })
}

/// A grasper's `close_below`, `close_buttons` and `max_grasp_voxels`.
fn grasp_settings(
    cx: &Ctx,
    t: &ToolSection,
    key0: &str,
    g: &mut crate::tool::Grasp,
) -> Result<(), SceneError> {
    if let Some(x) = &t.close_below {
        if !(x.get_ref().is_finite() && (0.0..=1.0).contains(x.get_ref())) {
            return cx.err(
                x.span(),
                &format!("{key0}.close_below"),
                format!(
                    "{}: expected a gripper opening in [0, 1] (0 closed, 1 open)",
                    x.get_ref()
                ),
            );
        }
        g.close_below = *x.get_ref();
    }
    if let Some(x) = &t.close_buttons {
        if !(0..=u32::MAX as i64).contains(x.get_ref()) {
            return cx.err(
                x.span(),
                &format!("{key0}.close_buttons"),
                format!(
                    "{}: expected a button bit mask, 0 to {}",
                    x.get_ref(),
                    u32::MAX
                ),
            );
        }
        g.buttons = *x.get_ref() as u32;
    }
    if let Some(x) = &t.max_grasp_voxels {
        if !(1..=incise_msgs::shm::MAX_CONTACTS as i64).contains(x.get_ref()) {
            return cx.err(
                x.span(),
                &format!("{key0}.max_grasp_voxels"),
                format!(
                    "{}: expected 1 to {} (a contact model carries {} contacts)",
                    x.get_ref(),
                    incise_msgs::shm::MAX_CONTACTS,
                    incise_msgs::shm::MAX_CONTACTS
                ),
            );
        }
        g.max_voxels = *x.get_ref() as usize;
    }
    Ok(())
}

fn vec3_or_scalar(v: &toml::Value) -> Option<[f64; 3]> {
    let num = |v: &toml::Value| match v {
        toml::Value::Float(f) => Some(*f),
        toml::Value::Integer(i) => Some(*i as f64),
        _ => None,
    };
    match v {
        toml::Value::Array(a) if a.len() == 3 => Some([num(&a[0])?, num(&a[1])?, num(&a[2])?]),
        other => num(other).map(|s| [s; 3]),
    }
}
