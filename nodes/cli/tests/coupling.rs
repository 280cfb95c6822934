//! The haptic coupling across processes, over real shared memory: devsim → pose → fem (~40 Hz)
//! and haptic (1 kHz) → wrench, recorded by this test as a subscriber.
//!
//! * Extrapolation is worth it: on a slow press the coupled 1 kHz force stays within a stated
//!   error of the fem forced to 1 kHz (run here, in-process, on the same pose path: a ground truth
//!   free of timing noise); a zero-order hold measured beside it is clearly worse.
//! * Force continuity at cut-through: the fem's force drops abruptly when the blade severs the
//!   bar (by ~1.7 N between two 40 Hz models); the device force changes by at most the device
//!   profile's force-rate limit, 500 N/s = 0.5 N per 1 ms tick. Why that bound is safe: a
//!   full-scale change of a 3.3 N device (Touch class) then takes ≥ 6.6 ms, so the command has no
//!   content above ~75 Hz to excite the arm's structural modes or to kick the hand, while a
//!   real cut-through (tissue giving way) still reads as sudden; it holds whatever the fem
//!   sends, because the limiter is the last stage before the finite guard.
//! * The loop closes through a hand over shared memory as over ROS 2: `devsim --hand` holds its
//!   handle with a grip spring, and the rendered force pushes it back to aim + F / k_grip.

mod common;

use common::{norm, Nodes, Recorder};
use incise_msgs::shm::wrench_flags;
use std::time::Duration;

/// The sphere phantom (top at z = 0.08 m) without gravity and well damped, so that a slow press
/// is quasi-static and the 1 kHz truth depends on the tool's depth alone; a 40 Hz step.
const PRESS_SCENE: &str = r#"
[volume]
phantom = "sphere"
size = [16, 16, 16]
voxel_size = 0.005
[grid]
levels = 2
[[material]]
label = 1
young_modulus = 2.0e4
poisson_ratio = 0.45
density = 1000.0
[[fixed]]
box = { min = [-1.0, -1.0, -1.0], max = [1.0, 1.0, 0.011] }
[solver]
dt = 0.025
gravity = [0.0, 0.0, 0.0]
rayleigh_mass = 20.0
rayleigh_stiffness = 0.01
[tool]
shape = "sphere"
radius = 0.01
contact_stiffness = 1.0e7
"#;

const X: f64 = 0.04;
const Z0: f64 = 0.08 + 0.01 + 0.003; // the ball 3 mm above the top
const V: f64 = 0.01; // 1 cm/s
const DEPTH: f64 = 0.006;
const T_DOWN: f64 = (Z0 - (0.08 + 0.01 - DEPTH)) / V;
const T_END: f64 = T_DOWN + 0.4;

fn press_z(t: f64) -> f64 {
    Z0 - V * t.clamp(0.0, T_DOWN)
}

/// One coupled run (fem at 40 Hz, haptic in `mode`) over the press; the recording.
fn coupled_press(dir: &std::path::Path, mode: &str) -> Recorder {
    let scene = dir.join("press.toml");
    let path = dir.join("press.csv");
    let mut nodes = Nodes::new(&format!("press-{mode}"));
    let bus = nodes.bus();
    let mut rec = Recorder::new(&bus);
    nodes.spawn(&["fem", scene.to_str().unwrap(), "--surface-hz", "0"]);
    nodes.spawn(&["haptic", "--extrapolation", mode]);
    // the device starts once the fem is stepping, so every run sees the same press
    let start = std::time::Instant::now();
    while rec.stat.is_empty() || rec.wrench.is_empty() {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "fem and haptic up"
        );
        rec.record(Duration::from_millis(10));
    }
    rec = Recorder::new(&bus);
    nodes.spawn(&[
        "devsim",
        "--scene",
        scene.to_str().unwrap(),
        "--tool-path",
        path.to_str().unwrap(),
    ]);
    rec.record(Duration::from_secs_f64(T_END + 0.5));
    nodes.stop();
    rec
}

#[test]
fn extrapolation_beats_zero_order_hold_against_the_fem_at_1khz() {
    // real-time graphs: one at a time (five side by side on 2 cores miss their deadlines)
    let _one = common::one_graph();
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("press.toml"), PRESS_SCENE).unwrap();
    std::fs::write(
        dir.path().join("press.csv"),
        format!(
            "# t, x, y, z: a slow press into the sphere, then hold\n0, {X}, {X}, {Z0}\n{T_DOWN}, {X}, {X}, {}\n{T_END}, {X}, {X}, {}\n",
            press_z(T_DOWN),
            press_z(T_DOWN)
        ),
    )
    .unwrap();

    // ground truth: the same scene stepped at 1 kHz along the same path
    let truth: Vec<f64> = {
        let mut scene =
            incise_fem::Scene::load(dir.path().join("press.toml").to_str().unwrap()).unwrap();
        scene.solver.dt = 0.001;
        let mut fem = scene.tissue(&mut |_, _| {}).unwrap();
        (0..=(T_DOWN * 1e3) as usize)
            .map(|i| {
                let z = press_z(i as f64 * 1e-3);
                fem.step(incise_fem::tool::Pose::at(nalgebra::Vector3::new(X, X, z)))
                    .unwrap();
                fem.model().wrench[2]
            })
            .collect()
    };
    let peak = truth.iter().cloned().fold(0.0, f64::max);
    eprintln!("1 kHz truth: peak {peak:.3} N at {:.1} mm", DEPTH * 1e3);
    assert!(peak > 0.2, "a press worth feeling ({peak} N)");
    let truth_at = |z: f64| {
        let s = ((Z0 - z) / V * 1e3).clamp(0.0, (truth.len() - 1) as f64);
        let (i, f) = (s.floor() as usize, s.fract());
        truth[i] * (1.0 - f) + truth[(i + 1).min(truth.len() - 1)] * f
    };

    let mut errors = Vec::new();
    for mode in ["model", "hold"] {
        let rec = coupled_press(dir.path(), mode);
        let models = rec.model.len();
        let steps = rec.stat.len() as f64;
        let span = match (rec.stat.first(), rec.stat.last()) {
            (Some(a), Some(b)) => (b.stamp_ns - a.stamp_ns) as f64 * 1e-9,
            _ => 0.0,
        };
        // compare where the tool moves in contact: from 1 mm deep to the end of the descent
        let (mut e2, mut r2, mut n, mut stale) = (0.0, 0.0, 0, 0);
        for w in &rec.wrench {
            let Some(p) = rec.pose_position(w.pose_seq) else {
                continue;
            };
            let depth = 0.08 + 0.01 - p[2];
            if depth < 0.001 || p[2] <= press_z(T_DOWN) + 1e-5 {
                continue;
            }
            let t = truth_at(p[2]);
            e2 += (w.force[2] - t).powi(2);
            r2 += t * t;
            n += 1;
            stale += (w.flags & wrench_flags::STALE != 0) as usize;
            assert!(norm(&w.force) <= 3.3 + 1e-9);
        }
        let err = (e2 / r2.max(1e-30)).sqrt();
        // the 40 Hz fem's own models against the truth at the poses they were computed at: the
        // part of the error that is the fem's time step, not the coupling
        let (mut m2, mut mr2) = (0.0, 0.0);
        for m in &rec.model {
            let depth = 0.08 + 0.01 - m.position[2];
            if depth >= 0.001 && m.position[2] > press_z(T_DOWN) + 1e-5 {
                let t = truth_at(m.position[2]);
                m2 += (m.wrench[2] - t).powi(2);
                mr2 += t * t;
            }
        }
        eprintln!(
            "{mode:>5}: the 40 Hz models themselves: relative RMS {:.4}",
            (m2 / mr2.max(1e-30)).sqrt()
        );
        eprintln!(
            "{mode:>5}: relative RMS error {err:.4} over {n} ticks in contact ({stale} stale); fem {:.1} steps/s, {models} models; {} wrenches lost by the recorder",
            steps / span.max(1e-9),
            rec.lost_wrenches()
        );
        // enough ticks to judge the force by: at least half of the descent's 500 (CI once had
        // 387, a VM stall of ~0.1 s; the deadlines the machine lets the loop miss are measured
        // by `incise bench loop`, not here)
        assert!(
            n > 250,
            "{mode}: {n} comparable ticks (1 mm to 6 mm at 1 cm/s: 0.5 s at 1 kHz)"
        );
        assert!(steps / span > 30.0, "{mode}: the fem kept ~40 Hz");
        errors.push(err);
    }
    assert!(
        errors[0] < 0.25 * errors[1],
        "extrapolation ({:.4}) must clearly beat the zero-order hold ({:.4})",
        errors[0],
        errors[1]
    );
    assert!(
        errors[0] < 0.02,
        "stated bound: the coupled force within 2 % RMS of the 1 kHz truth ({:.4})",
        errors[0]
    );
}

/// A gel bar (8 × 2 × 2 cm, E = 1 MPa) clamped at both ends, cut through in its middle by a
/// blade at 2 cm/s; a 40 Hz fem.
const BAR_SCENE: &str = r#"
[volume]
phantom = "box"
size = [32, 8, 8]
voxel_size = 0.0025
[grid]
levels = 1
[[material]]
label = 1
young_modulus = 1.0e6
poisson_ratio = 0.3
density = 1000.0
[[fixed]]
box = { min = [-1.0, -1.0, -1.0], max = [0.001, 1.0, 1.0] }
[[fixed]]
box = { min = [0.079, -1.0, -1.0], max = [1.0, 1.0, 1.0] }
[solver]
dt = 0.025
gravity = [0.0, 0.0, -9.81]
rayleigh_mass = 2.0
rayleigh_stiffness = 0.005
[tool]
shape = "blade"
length = 0.04
height = 0.03
thickness = 0.006
edge_radius = 0.002
contact_stiffness = 2.0e7
"#;

#[test]
fn the_device_force_stays_within_the_rate_limit_through_a_cut() {
    // real-time graphs: one at a time (five side by side on 2 cores miss their deadlines)
    let _one = common::one_graph();
    // the device profile's force-rate limit (incise_haptic::DeviceProfile::default): 500 N/s
    let rate = incise_haptic::DeviceProfile::default().max_force_rate;
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("bar.toml");
    std::fs::write(&scene, BAR_SCENE).unwrap();
    let path = dir.path().join("cut.csv");
    // the blade's edge (its lower side, 15 mm below the tool origin) from 3 mm above the bar's top
    // (z = 0.02) down to 10 mm below its bottom, then hold
    let (x, y, z0, z1) = (0.0401, 0.01, 0.02 + 0.015 + 0.003, -0.01 + 0.015);
    let t_down = (z0 - z1) / 0.02;
    std::fs::write(
        &path,
        format!(
            "# t, x, y, z: a blade down through the bar\n0, {x}, {y}, {z0}\n{t_down}, {x}, {y}, {z1}\n{}, {x}, {y}, {z1}\n",
            t_down + 0.5
        ),
    )
    .unwrap();
    let scene = scene.to_str().unwrap();
    let mut nodes = Nodes::new("cut");
    let bus = nodes.bus();
    let mut rec = Recorder::new(&bus);
    // the paper's mode: its kerf lets the blade leave the bar with no force on it (below); in
    // `separate` mode the halves close over the blade and rest on it (the fem tests cover it)
    nodes.spawn(&["fem", scene, "--cut-mode", "remove"]);
    let surface = bus.surface_subscriber().unwrap();
    nodes.spawn(&["haptic"]);
    let start = std::time::Instant::now();
    while rec.stat.is_empty() || rec.wrench.is_empty() {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "fem and haptic up"
        );
        rec.record(Duration::from_millis(10));
    }
    nodes.spawn(&[
        "devsim",
        "--scene",
        scene,
        "--tool-path",
        path.to_str().unwrap(),
    ]);
    rec.record(Duration::from_secs_f64(t_down + 0.8));
    // the surface viewers get after the cut: the bar in two, with the cut faces
    let mut cut_surface = None;
    while let Ok(Some(sample)) = surface.receive() {
        cut_surface = Some((*sample.user_header(), sample.payload().to_vec()));
    }
    nodes.stop();
    let (header, tris) = cut_surface.expect("surfaces published through the cut");
    let before = incise_fem::surface::Surface::extract(
        &incise_fem::Scene::load(scene)
            .unwrap()
            .build_grid(&mut |_, _| {}),
    )
    .triangle_count();
    eprintln!(
        "surface: {} triangles before, {} after the cut (step {})",
        before,
        tris.len(),
        header.sim_step
    );
    assert!(
        tris.len() > before,
        "the cut faces are in the published surface"
    );
    assert!(tris
        .iter()
        .all(|t| t.vertices.iter().flatten().all(|c| c.is_finite())));

    let removed = rec.stat.last().map(|s| s.removed_voxels).unwrap_or(0);
    let fem_force: Vec<f64> = rec
        .model
        .iter()
        .map(|m| norm(&[m.wrench[0], m.wrench[1], m.wrench[2]]))
        .collect();
    let fem_peak = fem_force.iter().cloned().fold(0.0, f64::max);
    let fem_jump = fem_force
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .fold(0.0, f64::max);
    let (mut out_jump, mut worst_ratio, mut peak) = (0.0f64, 0.0f64, 0.0f64);
    for w in rec.wrench.windows(2) {
        let dt_ms = (w[1].stamp_ns - w[0].stamp_ns) as f64 * 1e-6;
        let df = norm(&[
            w[1].force[0] - w[0].force[0],
            w[1].force[1] - w[0].force[1],
            w[1].force[2] - w[0].force[2],
        ]);
        out_jump = out_jump.max(df / dt_ms.max(1e-9));
        worst_ratio = worst_ratio.max(df / (rate * 1e-3 * dt_ms));
        peak = peak.max(norm(&w[1].force));
        assert!(w[1].force.iter().all(|c| c.is_finite()));
    }
    // cut-through: the blade has left the bar below; what stays is the cut face on the plate's
    // side (lateral)
    let push = |m: &incise_msgs::shm::ContactModel| m.wrench[2];
    let push_peak = rec.model.iter().map(push).fold(0.0, f64::max);
    let push_end = rec.model.last().map(push).unwrap_or(f64::NAN);
    eprintln!(
        "cut {removed} voxels; fem contact force: peak {fem_peak:.3} N, largest change between models {fem_jump:.3} N, upward {push_peak:.3} N at most and {push_end:.3} N at the end; device force: peak {peak:.3} N, largest change {out_jump:.3} N/ms ({:.2} of the limit); {} wrenches lost by the recorder",
        worst_ratio,
        rec.lost_wrenches()
    );
    assert!(removed > 0, "the blade cut");
    assert!(
        fem_jump > rate * 1e-3,
        "the fem's force jumps by more than the limit allows per ms ({fem_jump} N), so the bound is exercised"
    );
    assert!(
        push_end.abs() < 0.05 * push_peak,
        "cut through: the upward force is gone at the end ({push_end} of {push_peak} N)"
    );
    assert!(peak <= 3.3 + 1e-9);
    assert!(
        worst_ratio <= 1.0 + 1e-9,
        "device force changed by {out_jump} N/ms, above the {} N/ms limit",
        rate * 1e-3
    );
    // a lost sample only widens the interval the bound is checked over (still limit × Δt)
    assert!(
        rec.lost_wrenches() < rec.wrench.len() as u64 / 20,
        "the recorder saw nearly every tick"
    );
}

/// `incise devsim --hand`: the virtual device on shared memory with a hand on its handle; the
/// haptic loop's force pushes the handle back from where the hand aims, by F / k_grip at rest
/// (the same relation the ROS 2 devsim's test checks).
#[test]
fn devsim_on_shared_memory_closes_the_loop_through_the_hand() {
    // real-time graphs: one at a time (five side by side on 2 cores miss their deadlines)
    let _one = common::one_graph();
    let mut nodes = Nodes::new("devsim-hand");
    nodes.spawn(&["fem", "sphere", "--surface-hz", "0"]);
    nodes.spawn(&["haptic"]);
    common::held_press(&mut nodes, &["--hand"], "devsim --hand over shared memory");
}

/// SIGTERM to the haptic node mid-press (what `incise run` and a dying supervisor send): the
/// force is not dropped from where it was, nor left on the device — it ramps to zero over the
/// device's fade time (10 ms), linearly in time, flagged STOPPING, the last exactly 0.
#[test]
fn a_stopped_haptic_node_fades_the_force_out_first() {
    // real-time graphs: one at a time (five side by side on 2 cores miss their deadlines)
    let _one = common::one_graph();
    let mut nodes = Nodes::new("haptic-stop");
    let bus = nodes.bus();
    let mut rec = Recorder::new(&bus);
    nodes.spawn(&["fem", "sphere", "--surface-hz", "0"]);
    let haptic = nodes.spawn(&["haptic"]);
    nodes.spawn(&[
        "devsim",
        "--hand",
        "--scene",
        "sphere",
        "--depth",
        "0.006",
        "--duration",
        "8",
    ]);
    // pressing: the force has been above 0.1 N for a while
    let start = std::time::Instant::now();
    loop {
        rec.record(Duration::from_millis(50));
        let pressed = rec
            .wrench
            .iter()
            .rev()
            .take(200)
            .filter(|w| norm(&w.force) > 0.1)
            .count();
        if pressed == 200 {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(15),
            "the press is felt"
        );
    }
    // SAFETY: a signal to our own child, not yet waited for
    unsafe { libc::kill(nodes.children[haptic].id() as i32, libc::SIGTERM) };
    rec.record(Duration::from_millis(400));
    nodes.terminate(haptic);
    nodes.stop();
    let w: Vec<_> = rec.wrench.iter().filter(|w| w.tool_id == 0).collect();
    let first = w
        .iter()
        .position(|w| w.flags & wrench_flags::STOPPING != 0)
        .expect("forces flagged STOPPING after SIGTERM");
    let fade = &w[first..];
    let before = norm(&w[first - 1].force);
    let last = w.last().unwrap();
    eprintln!(
        "before {before:.3} N; fade over {} forces, {:.1} ms: {:?}",
        fade.len(),
        (last.stamp_ns - fade[0].stamp_ns) as f64 * 1e-6,
        fade.iter().map(|w| norm(&w.force)).collect::<Vec<_>>()
    );
    assert!(before > 0.1, "pressed when stopped: {before} N");
    assert!(
        fade.iter().all(|w| w.flags & wrench_flags::STOPPING != 0),
        "every force after the stop is flagged"
    );
    assert_eq!(last.force, [0.0; 3], "the last force is zero");
    assert_eq!(last.torque, [0.0; 3]);
    assert!(
        fade.len() >= 8,
        "a ramp over ~10 ms at 1 kHz: {} forces",
        fade.len()
    );
    // over the fade time, from the last force before the stop (a first flagged tick that came
    // late under load has already taken its share of the ramp)
    assert!(
        last.stamp_ns - w[first - 1].stamp_ns >= 8_000_000,
        "over the fade time"
    );
    // a ramp in time: each step at most the fade's slope over the time since the last force
    // (a tick that is late under load takes a bigger step, as it should), plus a little for the
    // core's own change
    let fade_ns = 10e6;
    let (mut prev, mut prev_ns) = (before, w[first - 1].stamp_ns);
    for f in fade {
        let n = norm(&f.force);
        let allowed = before * (f.stamp_ns - prev_ns) as f64 / fade_ns + 0.1 * before;
        assert!(
            (prev - n).abs() <= allowed,
            "no step: {prev} → {n} N in {:.2} ms (before {before} N)",
            (f.stamp_ns - prev_ns) as f64 * 1e-6
        );
        (prev, prev_ns) = (n, f.stamp_ns);
    }
}

/// A fem node killed (kill -9) mid-press and started again, as `incise run` restarts it, with
/// the blade still in the breast: the new fem starts at rest around a tool it never saw come in,
/// so it holds the tool out (no contact, no cut) and says so — where it used to push with about
/// twice the force and cut voxels nobody cut. The device's force fades out instead of jumping.
#[test]
fn a_restarted_fem_does_not_cut_or_push_with_a_tool_it_did_not_see_come_in() {
    // real-time graphs: one at a time (five side by side on 2 cores miss their deadlines)
    let _one = common::one_graph();
    let mut nodes = Nodes::new("fem-restart");
    let bus = nodes.bus();
    let mut rec = Recorder::new(&bus);
    let fem = nodes.spawn(&["fem", "breast", "--surface-hz", "0"]);
    nodes.spawn(&["haptic"]);
    // the device comes in once the fem steps: a fem that starts late (beside the other graphs
    // of this binary) would otherwise see the blade already in the body at its start, and
    // rightly hold it out (what the restart below is about)
    let up = std::time::Instant::now();
    while rec.stat.is_empty() {
        rec.record(Duration::from_millis(50));
        assert!(
            up.elapsed() < Duration::from_secs(20),
            "the fem did not start"
        );
    }
    nodes.spawn(&[
        "devsim",
        "--scene",
        "breast",
        "--depth",
        "0.004",
        "--duration",
        "30",
    ]);
    // pressing: a second of steps in contact
    let start = std::time::Instant::now();
    loop {
        rec.record(Duration::from_millis(50));
        let touching = rec
            .stat
            .iter()
            .rev()
            .take(40)
            .filter(|s| s.contacts > 0)
            .count();
        if touching == 40 {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(25),
            "the blade is in the breast"
        );
    }
    let before = rec
        .wrench
        .iter()
        .map(|w| norm(&w.force))
        .fold(0.0, f64::max);
    let mut old = nodes.children.remove(fem);
    old.kill().unwrap(); // SIGKILL
    let _ = old.wait();
    rec = Recorder::new(&bus);
    nodes.spawn(&["fem", "breast", "--surface-hz", "0"]);
    // the new fem's first 2 s of steps (its seq starts again from 1)
    let start = std::time::Instant::now();
    while rec.stat.len() < 60 {
        rec.record(Duration::from_millis(50));
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "the new fem steps"
        );
    }
    nodes.stop();
    let touched = rec.stat.iter().filter(|s| s.contacts > 0).count();
    let cut = rec.stat.iter().map(|s| s.removed_voxels).max().unwrap();
    // the device's forces once the new fem steps (before it, the haptic loop extrapolated the
    // last model, then faded it out as stale)
    let t_new = rec.stat[0].stamp_ns;
    let after = rec
        .wrench
        .iter()
        .filter(|w| w.stamp_ns >= t_new)
        .map(|w| norm(&w.force))
        .fold(0.0, f64::max);
    eprintln!(
        "before: up to {before:.3} N; the restarted fem: {} steps, {touched} in contact, {cut} voxels cut; forces after: up to {after:.3} N",
        rec.stat.len()
    );
    assert!(before > 0.1, "the press was felt: {before} N");
    assert_eq!(rec.stat[0].seq, 1, "a new fem");
    assert_eq!(touched, 0, "no contact with a tool it did not see come in");
    assert_eq!(cut, 0, "nothing cut that nobody cut");
    assert!(
        after < 0.01 * before,
        "no force from the new fem while the tool is held out: {after} N (press {before} N)"
    );
}
