//! A command's scene, and grid building with a progress bar (on stderr, drawn only on a terminal): what `incise sim`,
//! `incise scene info` and the benches show while a large scene builds.

use incise_fem::{Scene, SceneError, Simulation};

/// A command's scene (file, built-in name, NIfTI) at its `--levels`, the flag named if that is
/// out of range (the library's error says `levels`).
pub fn open_scene(input: &str, levels: Option<u32>) -> anyhow::Result<Scene> {
    incise_fem::scene::open(input, levels).map_err(|e| match e {
        SceneError::Levels(l) => anyhow::anyhow!("--levels {l}: expected 0 to 10"),
        e => e.into(),
    })
}
use indicatif::{ProgressBar, ProgressStyle};
use std::time::Instant;

/// A progress bar on stderr for grid building.
pub fn progress_bar(label: &str) -> ProgressBar {
    let pb = ProgressBar::new(1);
    pb.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {percent}% {elapsed}")
            .expect("a valid static template")
            .progress_chars("=> "),
    );
    pb.set_message(label.to_string());
    pb
}

/// The scene's simulation, built with a progress bar; and the seconds it took.
pub fn build_simulation(scene: &Scene) -> Result<(Simulation, f64), SceneError> {
    let pb = progress_bar("building branched grid");
    let t = Instant::now();
    let sim = scene.simulation(&mut |done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    })?;
    pb.finish_and_clear();
    Ok((sim, t.elapsed().as_secs_f64()))
}
