//! The default press over a scene's body, as `incise devsim` publishes it (`cargo run -p
//! incise-devsim --example press [scene]`), printed instead of published.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let name = std::env::args().nth(1).unwrap_or_else(|| "sphere".into());
    let scene = incise_fem::Scene::load(&name)?;
    let script = incise_devsim::Script::for_scene(&scene, false, 0.01, 0.006);
    for k in 0..=8 {
        let t = k as f64 * 0.25;
        let p = script.at(t).position;
        println!(
            "t = {t:.2} s: tool at ({:.4}, {:.4}, {:.4}) m",
            p.x, p.y, p.z
        );
    }
    Ok(())
}
