//! Step a built-in scene: the cantilever beam under gravity (`cargo run -p incise-fem --example
//! step_scene [scene]`). The pipeline of paper §3: label volume → Dynamic Branched Grid →
//! condensed elements → corotational implicit steps.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let name = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "cantilever".into());
    let scene = incise_fem::Scene::load(&name)?;
    let mut sim = scene.simulation(&mut |_, _| {})?;
    println!(
        "{name}: {} elements, {} dofs",
        sim.grid.elements.len(),
        sim.dofs()
    );
    for step in 1..=20 {
        let st = sim.step()?;
        if step % 5 == 0 {
            println!(
                "step {step}: max displacement {:.3e} m, {} solver iterations",
                sim.max_displacement(),
                st.solve_stats.iterations
            );
        }
    }
    Ok(())
}
