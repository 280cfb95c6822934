//! Collision between cut parts and folds, CPU path (the GPU twin is tested in incise-gpu against
//! this one): nothing collides at rest, a fold and two flaps pressed together are found as the
//! right pairs, and the fem's response keeps the intersection small.

use incise_fem::tissue::Tissue;
use incise_fem::tool::Pose;
use incise_fem::Scene;
use nalgebra::Vector3;

fn tissue(scene: &str) -> Tissue {
    Scene::load(scene).unwrap().tissue(&mut |_, _| {}).unwrap()
}

fn away() -> Pose {
    Pose::at(Vector3::new(1e3, 1e3, 1e3))
}

/// Intersection volume after `steps`, with the response on or off.
fn volume_after(scene: &str, steps: usize, response: bool) -> (f64, Vec<[u32; 2]>) {
    let mut t = tissue(scene);
    let off = if response {
        None
    } else {
        t.part_collision.take()
    };
    for _ in 0..steps {
        t.step(away()).unwrap();
    }
    let mut pc = t.part_collision.take().or(off).expect("[collision]");
    pc.detect(&t.surface).unwrap();
    (pc.volume(), pc.contacts.iter().map(|c| c.parts).collect())
}

#[test]
fn nothing_collides_at_rest() {
    // cut scenes, and bodies whose parts or arms come within a voxel of each other at rest
    for scene in ["fold", "flaps", "u-tube", "liver"] {
        let mut t = tissue(scene);
        let mut pc = t.part_collision.take().unwrap_or_else(|| {
            incise_fem::tissue::PartCollision::new(
                incise_fem::collide::LdiParams {
                    pixel: t
                        .sim
                        .grid
                        .voxel
                        .iter()
                        .cloned()
                        .fold(f64::INFINITY, f64::min),
                    max_layers: 32,
                    stiffness: 1e7,
                },
                Box::<incise_fem::collide::CpuLdi>::default(),
            )
        });
        pc.detect(&t.surface).unwrap();
        assert!(
            pc.found.fragments > 0,
            "{scene}: the surface was rasterized"
        );
        assert_eq!(pc.found.rays_broken, 0, "{scene}: watertight");
        assert!(
            pc.contacts.is_empty(),
            "{scene}: {:?}",
            pc.contacts
                .iter()
                .map(|c| (c.parts, c.volume))
                .collect::<Vec<_>>()
        );
    }
}

#[test]
fn the_cut_scenes_are_cut_into_the_parts_they_say() {
    let t = tissue("flaps");
    let tris: Vec<[u32; 3]> = t.surface.triangles().copied().collect();
    let parts = incise_fem::collide::parts(&tris, t.surface.vertices.len());
    assert_eq!(parts.iter().max(), Some(&1), "the slot makes two parts");
    let t = tissue("fold");
    let tris: Vec<[u32; 3]> = t.surface.triangles().copied().collect();
    let parts = incise_fem::collide::parts(&tris, t.surface.vertices.len());
    assert_eq!(parts.iter().max(), Some(&0), "the notch leaves one part");
    // 24·4·6 voxels less the notch: one column of 4 × 4
    assert_eq!(t.removed_voxels, 16);
}

#[test]
fn the_response_keeps_a_fold_and_two_flaps_from_passing_through() {
    for (scene, steps, pair) in [("fold", 100, [0, 0]), ("flaps", 60, [0, 1])] {
        let (free, pairs) = volume_after(scene, steps, false);
        assert_eq!(pairs, vec![pair], "{scene}");
        let (held, _) = volume_after(scene, steps, true);
        assert!(
            held < 0.1 * free,
            "{scene}: {held:e} m³ with the response, {free:e} without"
        );
    }
    // deterministic: the same run twice
    assert_eq!(
        volume_after("fold", 30, true),
        volume_after("fold", 30, true)
    );
}
