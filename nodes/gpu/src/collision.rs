//! Which path computes the collision between cut parts and folds (the fem node's, `incise sim`'s
//! and `incise render`'s `--collision`): the scene's choice, on or off, the GPU's LDI path or
//! the CPU's.

use crate::{Gpu, GpuError, GpuLdi};
use incise_fem::collide::CpuLdi;
use incise_fem::tissue::{PartCollision, Tissue};
use incise_fem::Scene;

/// `--collision`: the collision between cut parts and folds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CollisionChoice {
    /// As the scene says ([collision] present: the GPU path if an adapter is present, else the
    /// CPU path; absent: off).
    Scene,
    /// On (the scene's settings or the defaults): the GPU path if an adapter is present.
    Auto,
    /// On, the GPU path (an error without an adapter).
    Gpu,
    /// On, the CPU path.
    Cpu,
    Off,
}

impl CollisionChoice {
    pub const ALL: [CollisionChoice; 5] = [
        CollisionChoice::Scene,
        CollisionChoice::Auto,
        CollisionChoice::Gpu,
        CollisionChoice::Cpu,
        CollisionChoice::Off,
    ];

    pub fn name(self) -> &'static str {
        match self {
            CollisionChoice::Scene => "scene",
            CollisionChoice::Auto => "auto",
            CollisionChoice::Gpu => "gpu",
            CollisionChoice::Cpu => "cpu",
            CollisionChoice::Off => "off",
        }
    }
}

impl std::fmt::Display for CollisionChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for CollisionChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|c| c.name()).collect();
                format!("`{s}`: expected one of {}", names.join(", "))
            })
    }
}

/// Set up the tissue's collision between parts as `choice` says; the path in use, if any.
pub fn apply(
    tissue: &mut Tissue,
    scene: &Scene,
    choice: CollisionChoice,
) -> Result<Option<String>, GpuError> {
    let params = match (choice, scene.collision) {
        (CollisionChoice::Off, _) | (CollisionChoice::Scene, None) => {
            tissue.part_collision = None;
            return Ok(None);
        }
        (_, Some(p)) => p,
        (_, None) => incise_fem::scene::default_collision(&scene.volume, scene.tool()),
    };
    let mut pc = PartCollision::new(params, Box::<CpuLdi>::default());
    match choice {
        CollisionChoice::Cpu => {}
        CollisionChoice::Gpu => pc.set_backend(Box::new(GpuLdi::new(Gpu::new()?))),
        _ => match Gpu::new() {
            Ok(gpu) => pc.set_backend(Box::new(GpuLdi::new(gpu))),
            Err(e) => tracing::warn!("collision between parts on the CPU: {e}"),
        },
    }
    let name = pc.backend();
    tissue.part_collision = Some(pc);
    Ok(Some(name))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_a_bad_one_lists_the_choices() {
        for c in CollisionChoice::ALL {
            assert_eq!(c.name().parse::<CollisionChoice>(), Ok(c));
        }
        let e = "gpus".parse::<CollisionChoice>().unwrap_err();
        assert!(
            e.contains("gpus") && e.contains("scene, auto, gpu, cpu, off"),
            "{e}"
        );
    }
}
