//! Collision between cut parts and folds on cut bodies (the built-in scenes `fold` and `flaps`):
//! the GPU and CPU paths find the same contacts, and the fem's response with either keeps the
//! parts from passing through each other.

mod common;

use incise_fem::collide::PartContact;
use incise_fem::tissue::{PartCollision, Tissue};
use incise_fem::tool::Pose;
use incise_fem::Scene;
use incise_gpu::{Gpu, GpuLdi};
use nalgebra::Vector3;
use std::collections::BTreeMap;

fn tissue(scene: &str) -> Tissue {
    Scene::load(scene).unwrap().tissue(&mut |_, _| {}).unwrap()
}

/// No tool in the way.
fn away() -> Pose {
    Pose::at(Vector3::new(1e3, 1e3, 1e3))
}

fn run(t: &mut Tissue, steps: usize) {
    for _ in 0..steps {
        t.step(away()).unwrap();
    }
}

/// Force on every vertex, summed over the contacts.
fn forces(c: &[PartContact]) -> BTreeMap<u32, Vector3<f64>> {
    let mut out = BTreeMap::new();
    for c in c {
        for (v, f) in c.forces() {
            *out.entry(v).or_insert_with(Vector3::zeros) += f;
        }
    }
    out
}

/// The same contacts: pairs, volumes within 0.1 %, forces within 1 % (norm over all vertices),
/// crossings within 0.1 % (f32 against f64 may move a pixel centre across an edge).
fn assert_same(cpu: &PartCollision, gpu: &PartCollision) {
    let pairs = |p: &PartCollision| p.contacts.iter().map(|c| c.parts).collect::<Vec<_>>();
    assert_eq!(pairs(cpu), pairs(gpu));
    for (c, g) in cpu.contacts.iter().zip(&gpu.contacts) {
        assert!(
            (c.volume - g.volume).abs() <= 1e-3 * c.volume,
            "{:?}: volume cpu {:e} gpu {:e}",
            c.parts,
            c.volume,
            g.volume
        );
    }
    let (fc, fg) = (forces(&cpu.contacts), forces(&gpu.contacts));
    let norm = fc.values().map(|f| f.norm_squared()).sum::<f64>().sqrt();
    let diff = fc
        .keys()
        .chain(fg.keys())
        .map(|v| {
            let z = Vector3::zeros();
            (fc.get(v).unwrap_or(&z) - fg.get(v).unwrap_or(&z)).norm_squared()
        })
        .sum::<f64>()
        .sqrt();
    assert!(
        diff <= 1e-2 * norm,
        "forces differ by {diff:e} N of {norm:e} N"
    );
    let (a, b) = (cpu.found.fragments as f64, gpu.found.fragments as f64);
    assert!((a - b).abs() <= 1e-3 * a, "crossings cpu {a} gpu {b}");
    assert_eq!(gpu.found.rays_broken, 0);
}

/// The scene run without the response until its parts interpenetrate; both paths detect then.
fn detect_both(scene: &str, steps: usize, gpu: Gpu) -> (PartCollision, PartCollision) {
    let mut t = tissue(scene);
    let mut cpu = t.part_collision.take().expect("the scene has [collision]");
    run(&mut t, steps);
    let mut on_gpu = PartCollision::new(cpu.params, Box::new(GpuLdi::new(gpu)));
    cpu.detect(&t.surface).unwrap();
    on_gpu.detect(&t.surface).unwrap();
    (cpu, on_gpu)
}

/// Intersection volume at the end of `steps` with the response on, on the given backend.
fn with_response(scene: &str, steps: usize, gpu: Option<Gpu>) -> (f64, Vec<Vector3<f64>>) {
    let mut t = tissue(scene);
    if let Some(g) = gpu {
        t.part_collision
            .as_mut()
            .unwrap()
            .set_backend(Box::new(GpuLdi::new(g)));
    }
    run(&mut t, steps);
    let pc = t.part_collision.as_mut().unwrap();
    pc.detect(&t.surface).unwrap();
    (pc.volume(), t.sim.x.clone())
}

fn check(scene: &str, pair: [u32; 2], steps: usize, gpu: Gpu) {
    let (cpu, on_gpu) = detect_both(scene, steps, gpu.clone());
    assert_eq!(
        cpu.contacts.iter().map(|c| c.parts).collect::<Vec<_>>(),
        vec![pair],
        "{scene}: without a response the parts interpenetrate"
    );
    let free = cpu.volume();
    assert!(free > 1e-7, "{scene}: {free:e} m³");
    assert_same(&cpu, &on_gpu);
    eprintln!(
        "{scene}: without response V = {free:e} m³ ({} crossings, {} boundary crossings)",
        cpu.found.fragments,
        cpu.found.boundaries.len()
    );
    let (v_cpu, x_cpu) = with_response(scene, steps, None);
    let (v_gpu, x_gpu) = with_response(scene, steps, Some(gpu));
    eprintln!("{scene}: with the response V = {v_cpu:e} m³ (cpu), {v_gpu:e} m³ (gpu)");
    assert!(
        v_cpu < 0.2 * free,
        "{scene}: cpu response leaves {v_cpu:e} of {free:e} m³"
    );
    assert!(
        v_gpu < 0.2 * free,
        "{scene}: gpu response leaves {v_gpu:e} of {free:e} m³"
    );
    // the two runs differ only by f32 rounding in the contact forces
    let dx = x_cpu
        .iter()
        .zip(&x_gpu)
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max);
    assert!(dx < 5e-4, "{scene}: cpu and gpu runs end {dx:e} m apart");
}

#[test]
fn a_cut_bar_folding_onto_itself() {
    let Some(gpu) = common::gpu("a_cut_bar_folding_onto_itself") else {
        return;
    };
    // the notch's faces meet: one part with itself
    check("fold", [0, 0], 100, gpu);
}

#[test]
fn two_flaps_pressed_together() {
    let Some(gpu) = common::gpu("two_flaps_pressed_together") else {
        return;
    };
    // the slot made two parts: the left flap leans onto the right
    check("flaps", [0, 1], 60, gpu);
}
