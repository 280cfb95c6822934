//! The scene file as TOML gives it: one type per section, every value with its span (so that
//! an error names the line), and the context errors are made in.

use super::*;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct SceneFile {
    pub(super) volume: VolumeSection,
    #[serde(default)]
    pub(super) grid: GridSection,
    #[serde(default)]
    pub(super) material: Vec<MaterialSection>,
    pub(super) default_material: Option<DefaultMaterialSection>,
    #[serde(default)]
    pub(super) fixed: Vec<FixedSection>,
    #[serde(default)]
    pub(super) solver: SolverSection,
    #[serde(default)]
    pub(super) tool: OneOrMany<ToolSection>,
    pub(super) collision: Option<CollisionSection>,
    #[serde(default)]
    pub(super) cut: Vec<CutSection>,
    #[serde(default)]
    pub(super) cutting: CuttingSection,
}

/// `[cutting]`: how the cutting shapes (and the `[[cut]]`s) cut.
#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub(super) struct CuttingSection {
    pub(super) mode: Option<Spanned<String>>,
    pub(super) refine_to: Option<Spanned<i64>>,
    pub(super) min_fragment_voxels: Option<Spanned<i64>>,
}

/// `[[cut]]`: voxels removed before the first step (a cut planned ahead).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct CutSection {
    #[serde(rename = "box")]
    pub(super) bbox: Spanned<BoxSpec>,
}

/// `[collision]`: collision between cut parts and folds (layered depth images, paper §3).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct CollisionSection {
    pub(super) pixel: Option<Spanned<f64>>,
    pub(super) stiffness: Option<Spanned<f64>>,
    pub(super) max_layers: Option<Spanned<i64>>,
}

/// `[tool]` (one) or `[[tool]]` (several): a TOML table or an array of tables.
pub(super) struct OneOrMany<T>(pub(super) Vec<T>);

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
pub(super) struct ToolSection {
    pub(super) id: Option<Spanned<i64>>,
    pub(super) name: Option<String>,
    /// Device profile of its driver (generic, omni, touch-wrench, forcedimension,
    /// forcedimension-omega7, dvrk-mtm or a file).
    pub(super) profile: Option<String>,
    pub(super) namespace: Option<String>,
    pub(super) shape: Spanned<String>,
    pub(super) jaw_half_extents: Option<Spanned<[f64; 3]>>,
    pub(super) grasp_stiffness: Option<Spanned<f64>>,
    pub(super) close_below: Option<Spanned<f64>>,
    pub(super) close_buttons: Option<Spanned<i64>>,
    pub(super) max_grasp_voxels: Option<Spanned<i64>>,
    pub(super) radius: Option<Spanned<f64>>,
    pub(super) cut_radius: Option<Spanned<f64>>,
    pub(super) length: Option<Spanned<f64>>,
    pub(super) half_extents: Option<Spanned<[f64; 3]>>,
    pub(super) cut_half_extents: Option<Spanned<[f64; 3]>>,
    pub(super) height: Option<Spanned<f64>>,
    pub(super) thickness: Option<Spanned<f64>>,
    pub(super) edge_radius: Option<Spanned<f64>>,
    pub(super) contact_stiffness: Option<Spanned<f64>>,
    pub(super) cut_pressure_pa: Option<Spanned<f64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct VolumeSection {
    pub(super) nifti: Option<Spanned<String>>,
    pub(super) phantom: Option<Spanned<String>>,
    pub(super) size: Option<Spanned<Vec<i64>>>,
    pub(super) voxel_size: Option<Spanned<toml::Value>>,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub(super) struct GridSection {
    pub(super) levels: Option<Spanned<i64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct MaterialSection {
    pub(super) label: Spanned<i64>,
    pub(super) name: Option<String>,
    pub(super) young_modulus: Spanned<f64>,
    pub(super) poisson_ratio: Spanned<f64>,
    pub(super) density: Spanned<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct DefaultMaterialSection {
    pub(super) name: Option<String>,
    pub(super) young_modulus: Spanned<f64>,
    pub(super) poisson_ratio: Spanned<f64>,
    pub(super) density: Spanned<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct FixedSection {
    #[serde(rename = "box")]
    pub(super) bbox: Option<Spanned<BoxSpec>>,
    pub(super) label: Option<Spanned<i64>>,
}

#[derive(Deserialize, Clone, Copy)]
#[serde(deny_unknown_fields)]
pub(super) struct BoxSpec {
    pub(super) min: [f64; 3],
    pub(super) max: [f64; 3],
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub(super) struct SolverSection {
    pub(super) dt: Option<Spanned<f64>>,
    pub(super) gravity: Option<Spanned<toml::Value>>,
    pub(super) rayleigh_mass: Option<Spanned<f64>>,
    pub(super) rayleigh_stiffness: Option<Spanned<f64>>,
    pub(super) method: Option<Spanned<String>>,
    pub(super) tolerance: Option<Spanned<f64>>,
    pub(super) max_iterations: Option<Spanned<i64>>,
    pub(super) refactor_iterations: Option<Spanned<i64>>,
    pub(super) compliance_every: Option<Spanned<i64>>,
}

pub(super) struct Ctx<'a> {
    pub(super) path: &'a Path,
    pub(super) src: &'a str,
}

impl Ctx<'_> {
    pub(super) fn line(&self, span: std::ops::Range<usize>) -> usize {
        self.src[..span.start.min(self.src.len())]
            .matches('\n')
            .count()
            + 1
    }
    pub(super) fn err<T>(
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
