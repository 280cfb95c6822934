//! Haptic ticks from the fem's contact model (`cargo run -p incise-haptic --example one_tick`):
//! the ball probe pressed 3 mm into the sphere scene gives a model (force and stiffness, paper
//! §3.4); the 1 kHz core then renders a tool 1 mm deeper than that model's pose by extrapolating
//! it — more force than the model's, within the device's limit and rate.

use incise_fem::tissue::Tissue;
use incise_fem::tool::{Pose, Tool};
use incise_haptic::{HapticConfig, HapticCore};
use incise_msgs::shm::ToolPose;
use nalgebra::Vector3;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut scene = incise_fem::Scene::load("sphere")?;
    // without gravity, so the soft ball's top stays at z = 0.08
    scene.solver.gravity = Vector3::zeros();
    let mut fem = Tissue::new(
        scene.simulation(&mut |_, _| {})?,
        Tool::sphere(0.01, 0.0, 1e7),
    );
    // the ball's centre 3 mm below touching the top (z = 0.08 + radius)
    let pressed = Vector3::new(0.04, 0.04, 0.087);
    // come down onto it from above, 0.1 mm a step
    for k in 0..=50 {
        let z = (0.092 - 1e-4 * k as f64).max(pressed.z);
        fem.step(Pose::at(Vector3::new(pressed.x, pressed.y, z)))?;
    }
    let now = 1_000_000_000;
    let model = fem.model().to_msg(1, now, 0, fem.sim.steps);
    println!(
        "model: {:.3} N up at z = {:.4} m",
        model.wrench[2], model.position[2]
    );
    let mut core = HapticCore::new(HapticConfig::default());
    core.offer_model(&model, now);
    let mut w = core.tick(now);
    for k in 1..=20u64 {
        // the tool 1 mm deeper than the model's pose
        core.offer_pose(&ToolPose {
            seq: k,
            stamp_ns: now + k * 1_000_000,
            position: [pressed.x, pressed.y, pressed.z - 0.001],
            ..Default::default()
        });
        w = core.tick(now + k * 1_000_000);
    }
    println!("rendered 1 mm deeper after 20 ticks (a model is fresh for 35 ms): {:.3} N up (flags {:#x})", w.force[2], w.flags);
    Ok(())
}
