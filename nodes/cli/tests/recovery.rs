//! The fem never gives up (issue #15): a step that fails is rolled back and remedied, and a
//! checkpoint brings a tissue back exactly. On the shipped brain scene, driven by the
//! benchmark's scripted cut (`incise_devsim::scripted_cut`: down into the body, then back and
//! forth across it, pressing and cutting).

mod common;

use incise_fem::recover::{Action, Fault};
use incise_fem::tissue::Tissue;
use incise_fem::tool::Pose;
use incise_msgs::bus::drain;
use incise_msgs::shm::{topic, SimStats, ToolWrench};
use incise_recorder::{cdr, read};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn brain() -> (incise_fem::Scene, Tissue) {
    let scene = incise_fem::scene::open("brain", None).unwrap();
    let tissue = scene.tissue(&mut |_, _| {}).unwrap();
    (scene, tissue)
}

/// The scripted cut's pose at step `i` (1 = the first).
fn pose(scene: &incise_fem::Scene, tissue: &Tissue, i: u64) -> Pose {
    let (lo, hi, _) = incise_devsim::body_box(scene);
    let margin = tissue.tool().unwrap().repulsion.bound();
    incise_devsim::scripted_cut(lo, hi, margin, i as f64 * tissue.sim.params.dt)
}

fn finite(t: &Tissue) -> bool {
    t.sim
        .x
        .iter()
        .chain(&t.sim.v)
        .all(|p| p.iter().all(|c| c.is_finite()))
        && t.model().wrench.iter().all(|c| c.is_finite())
        && t.model().stiffness.iter().all(|c| c.is_finite())
}

/// What a clean run of `steps` steps does at each step: (contacts, faces severed so far).
fn reference(steps: u64) -> Vec<(usize, usize)> {
    let (scene, mut t) = brain();
    (1..=steps)
        .map(|i| {
            let st = t.step(pose(&scene, &t, i)).unwrap();
            assert!(
                t.recovered.is_none(),
                "step {i} of a clean run needed a recovery"
            );
            (st.contacts, t.severed_faces)
        })
        .collect()
}

/// Each injected fault is caught, rolled back and retried in sub-steps; the run goes on, every
/// state finite, and the cut goes on as in a clean run.
#[test]
fn injected_faults_are_rolled_back_and_the_fem_goes_on() {
    let _one = common::one_graph();
    let steps = 300;
    let clean = reference(steps);
    // the first step in contact, and the first that cuts
    let touch = clean.iter().position(|c| c.0 > 0).unwrap() as u64 + 1;
    let cut = clean
        .iter()
        .position(|c| c.1 > 0)
        .expect("the clean run cuts") as u64
        + 1;
    assert!(
        touch + 10 < cut && cut + 20 < steps,
        "touch {touch}, cut {cut}"
    );
    let faults: Vec<Fault> = [
        format!("nan-contact@{}", touch + 2),
        format!("solver-stall@{}", touch + 5),
        format!("dt100@{}", cut + 10),
    ]
    .iter()
    .map(|s| s.parse().unwrap())
    .collect();
    let (scene, mut t) = brain();
    t.faults = faults.clone();
    let mut seen = Vec::new();
    for i in 1..=steps {
        t.step(pose(&scene, &t, i)).unwrap();
        assert!(finite(&t), "step {i}: a non-finite state or model");
        assert_eq!(t.sim.steps, i);
        if let Some(r) = &t.recovered {
            seen.push((r.step, r.action, r.reason.clone()));
        }
    }
    let at = |s: u64| seen.iter().find(|r| r.0 == s).cloned();
    // the NaN contact: the state became non-finite (or the factorisation saw it), the retry
    // (without the fault) went through in two sub-steps
    let nan = at(touch + 2).expect("the NaN contact was caught");
    assert_eq!(nan.1, Action::Split(2), "{nan:?}");
    assert!(
        nan.2.contains("non-finite") || nan.2.contains("positive definite"),
        "{nan:?}"
    );
    let stall = at(touch + 5).expect("the stalled solver was caught");
    assert_eq!(stall.1, Action::Split(2), "{stall:?}");
    assert!(stall.2.contains("did not converge"), "{stall:?}");
    // dt × 100: a step of a whole second; whether it is caught (energy, inversion) or not, the
    // body is finite and cutting goes on
    assert!(
        t.recoveries.total() >= 2 && t.recoveries.held == 0,
        "{:?}",
        t.recoveries
    );
    assert!(
        t.severed_faces > clean[cut as usize + 9].1,
        "the cut went on"
    );
    t.surface.check_closed_manifold().unwrap();
}

/// A step that fails in every try right after a cut (the session's third): the cut is undone (the
/// faces whole again, the grid and the surface as before it, the earlier cuts kept) and the
/// session goes on; one that fails in every try without a cut before it holds the body at rest
/// for that step.
#[test]
fn a_step_that_fails_every_try_undoes_the_cut_before_it_or_holds() {
    let _one = common::one_graph();
    let steps = 250;
    let clean = reference(steps);
    // the third step that cuts: an undo replays the cuts before it (not only the first)
    let cut = (1..clean.len())
        .filter(|&i| clean[i].1 > clean[i - 1].1)
        .nth(2)
        .expect("the clean run cut on three steps") as u64
        + 1;
    let touch = clean.iter().position(|c| c.0 > 0).unwrap() as u64 + 1;
    let (scene, mut t) = brain();
    t.faults = vec![
        format!("solver-stall@{}x9", cut + 1).parse().unwrap(),
        format!("solver-stall@{}x9", touch + 1).parse().unwrap(),
    ];
    // what a cut changes: faces severed, elements, nodes, triangles, the cut log
    let shape = |t: &Tissue| {
        (
            t.severed_faces,
            t.sim.grid.elements.len(),
            t.sim.grid.nodes(),
            t.surface.triangle_count(),
            t.cut_log.len(),
        )
    };
    let mut before_cut = None;
    for i in 1..=steps {
        if i == cut {
            before_cut = Some(shape(&t));
        }
        let x0 = t.sim.x.clone();
        t.step(pose(&scene, &t, i)).unwrap();
        assert!(finite(&t), "step {i}");
        if i == touch + 1 {
            let r = t
                .recovered
                .clone()
                .expect("the step in contact failed every try");
            assert_eq!(r.action, Action::Held, "{r:?}");
            assert_eq!(t.sim.x, x0, "a held step leaves the body where it was");
            assert!(t.sim.v.iter().all(|v| v.norm() == 0.0));
        }
        if i == cut + 1 {
            let r = t
                .recovered
                .clone()
                .expect("the step after the cut failed every try");
            assert_eq!(r.action, Action::CutUndone, "{r:?}");
            let now = shape(&t);
            assert_eq!(
                Some(now),
                before_cut,
                "the cut undone: grid, surface and log as before it"
            );
            t.surface.check_closed_manifold().unwrap();
        }
    }
    assert_eq!(
        (t.recoveries.cuts_undone, t.recoveries.held),
        (1, 1),
        "{:?}",
        t.recoveries
    );
    // and the blade cut again after the undo
    assert!(t.severed_faces > 0);
    t.surface.check_closed_manifold().unwrap();
}

/// A checkpoint taken mid-cut, written and read back, resumes onto a freshly built tissue as the
/// same body: the same grid, surface and state bit for bit, and the two go on identically.
#[test]
fn a_checkpoint_resumes_the_cut_tissue_bit_for_bit() {
    // the surface's live vertices and where they are (a vertex a cut let go keeps whatever
    // place it had: the session's, or the replayed cut's, and no consumer reads it)
    let live = |s: &incise_fem::surface::Surface| -> Vec<(usize, [f64; 3])> {
        (0..s.positions.len())
            .filter(|&i| s.is_live(i as u32))
            .map(|i| (i, [s.positions[i].x, s.positions[i].y, s.positions[i].z]))
            .collect()
    };
    let _one = common::one_graph();
    let (scene, mut t) = brain();
    let mut i = 0;
    while t.severed_faces < 40 {
        i += 1;
        assert!(i < 400, "the scripted cut did not cut");
        t.step(pose(&scene, &t, i)).unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fem.checkpoint.json");
    incise_fem::checkpoint::write(&path, &t.checkpoint("brain")).unwrap();
    let c = incise_fem::checkpoint::read(&path).unwrap().unwrap();
    assert_eq!(c.cuts.len(), t.cut_log.len());
    let (_, mut r) = brain();
    r.resume(&c, &path).unwrap();
    assert_eq!(
        (
            r.severed_faces,
            r.sim.grid.elements.len(),
            r.surface.triangle_count(),
            r.sim.steps
        ),
        (
            t.severed_faces,
            t.sim.grid.elements.len(),
            t.surface.triangle_count(),
            t.sim.steps
        )
    );
    assert_eq!(r.sim.x, t.sim.x);
    assert_eq!(r.sim.v, t.sim.v);
    assert_eq!(live(&r.surface), live(&t.surface));
    // the tool withdrawn: both settle identically, bit for bit (from the same solver state: a
    // resumed fem factorises afresh, so the original does here too)
    t.sim.refresh_solver();
    let away = Pose::at(nalgebra::Vector3::new(1.0, 1.0, 1.0));
    for _ in 0..20 {
        t.step(away).unwrap();
        r.step(away).unwrap();
    }
    assert_eq!(r.sim.x, t.sim.x);
    assert_eq!(live(&r.surface), live(&t.surface));
    // one of another scene's tissue is refused, naming the file
    let (_, mut other) = {
        let s = incise_fem::scene::open("cantilever", None).unwrap();
        let t = s.tissue(&mut |_, _| {}).unwrap();
        (s, t)
    };
    let e = other.resume(&c, &path).unwrap_err().to_string();
    assert!(e.contains("fem.checkpoint.json"), "{e}");
    // a torn file is an error that names it, not a panic
    std::fs::write(&path, &std::fs::read(&path).unwrap()[..100]).unwrap();
    let e = incise_fem::checkpoint::read(&path).unwrap_err().to_string();
    assert!(
        e.contains("fem.checkpoint.json") && e.contains("not a checkpoint"),
        "{e}"
    );
}

/// The scripted cut as a tool path that first waits 2 s above the body (`t, x, y, z`, 100 Hz):
/// a fem that takes a second to start (a debug build) meets the blade coming in, not already in
/// the body (where it would hold it out).
fn waiting_cut_path(dir: &std::path::Path) -> std::path::PathBuf {
    let (scene, t) = brain();
    let (lo, hi, _) = incise_devsim::body_box(&scene);
    let margin = t.tool().unwrap().repulsion.bound();
    let mut text = String::new();
    for i in 0..2000 {
        let s = i as f64 * 0.01;
        let p = incise_devsim::scripted_cut(lo, hi, margin, (s - 2.0).max(0.0)).position;
        text += &format!("{s}, {}, {}, {}\n", p.x, p.y, p.z);
    }
    let path = dir.join("cut.csv");
    std::fs::write(&path, text).unwrap();
    path
}

/// A graph of the brain's fem (with `fem_options`), the haptic loop and a device on
/// [`waiting_cut_path`].
fn graph(dir: &std::path::Path, fem_options: &str) -> std::path::PathBuf {
    let path = waiting_cut_path(dir);
    let g = dir.join("graph.toml");
    std::fs::write(
        &g,
        format!(
            "[[node]]\nkind = \"fem\"\nargs = [\"brain\", \"--surface-hz\", \"0.5\"]\n{fem_options}\n\
             [[node]]\nkind = \"haptic\"\n[[node]]\nkind = \"devsim\"\nargs = [\"--scene\", \"brain\", \"--tool-path\", {:?}]\n",
            path.display().to_string()
        ),
    )
    .unwrap();
    g
}

/// A session on the brain with the three faults injected into the running fem node: the node
/// does not die (it is not restarted here: a death would end the run), it says what it did, no
/// force the device got exceeds the device's limit or is non-finite, and the bag of the session
/// replays in lockstep (the faults are part of the recorded configuration).
#[test]
fn a_faulted_session_goes_on_and_replays_in_lockstep() {
    let _one = common::one_graph();
    let dir = tempfile::tempdir().unwrap();
    // the fem steps at up to 100 Hz from ~1 s (slower once it cuts, in a debug build): the
    // blade touches the cortex at fem step ~150, cuts from ~200
    let graph = graph(
        dir.path(),
        "[node.options]\nfault = [\"nan-contact@180\", \"solver-stall@200\", \"dt100@225\"]",
    );
    let bag = dir.path().join("faults.mcap");
    let domain = format!("faults-{}", std::process::id());
    let out = Command::new(env!("CARGO_BIN_EXE_incise"))
        .args([
            "run",
            graph.to_str().unwrap(),
            "--duration",
            "7",
            "--record",
        ])
        .arg(&bag)
        .env(incise_msgs::bus::DOMAIN_VAR, &domain)
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    for step in [180, 200] {
        assert!(
            log.contains(&format!("fem step {step}: ")) && log.contains("rolled back"),
            "step {step} not reported: {log}"
        );
    }
    // every force the loop sent: finite, within the device's limit
    let limit = incise_haptic::safety::DeviceProfile::default().max_force;
    let mut forces = 0;
    read::read_messages(&bag, |m| {
        if m.channel.topic == "/incise/tool/wrench" {
            let w: ToolWrench = cdr::decode(m.data).unwrap();
            let f = common::norm(&w.force);
            assert!(f.is_finite() && f <= limit * (1.0 + 1e-12), "force {f} N");
            forces += 1;
        }
    })
    .unwrap();
    assert!(forces > 3000, "{forces} forces recorded");
    let out = Command::new(env!("CARGO_BIN_EXE_incise"))
        .args(["replay", "--lockstep", "--json"])
        .arg(&bag)
        .env(incise_msgs::bus::DOMAIN_VAR, &domain)
        .output()
        .unwrap();
    let r: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|_| panic!("{}", String::from_utf8_lossy(&out.stderr)));
    assert!(out.status.success() && r["identical"] == true, "{r}");
    assert_eq!(r["fem"]["identical"], true, "{r}");
    assert!(r["fem"]["steps_compared"].as_u64().unwrap() > 300, "{r}");
}

/// kill -9 of the fem mid-cut: `incise run` restarts it and it resumes from its checkpoint, the
/// cut in place (the faces severed before the kill are severed after it), at the step it was.
#[test]
fn a_fem_killed_mid_cut_resumes_from_its_checkpoint() {
    let _one = common::one_graph();
    let domain = format!("resume-{}", std::process::id());
    let bus = incise_msgs::bus::Bus::in_domain(&format!("incise-test-{domain}"), &domain).unwrap();
    let stats = bus.subscriber(topic::SIM_STATS).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let graph = graph(dir.path(), "restart = true");
    let mut run = Command::new(env!("CARGO_BIN_EXE_incise"))
        .args(["run", graph.to_str().unwrap(), "--duration", "16"])
        .env(incise_msgs::bus::DOMAIN_VAR, &domain)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut last: Option<SimStats> = None;
    let t0 = Instant::now();
    // mid-cut: well into the sweep
    while last.is_none_or(|s| s.severed_faces < 150) {
        assert!(t0.elapsed() < Duration::from_secs(14), "no cut: {last:?}");
        drain(&stats, |s| last = Some(s));
        std::thread::sleep(Duration::from_millis(5));
    }
    let before = last.unwrap();
    let fem = Command::new("pgrep")
        .args(["-P", &run.id().to_string(), "-f", "incise fem"])
        .output()
        .unwrap();
    let pid: i32 = String::from_utf8_lossy(&fem.stdout)
        .split_whitespace()
        .next()
        .expect("the fem's pid")
        .parse()
        .unwrap();
    // SAFETY: a signal to the fem process the run started
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    // the restarted fem numbers its steps from 1 again (seq), its sim step from the checkpoint
    let mut after = None;
    let t1 = Instant::now();
    while after.is_none() {
        assert!(
            t1.elapsed() < Duration::from_secs(10),
            "the fem did not come back"
        );
        drain(&stats, |s: SimStats| {
            if after.is_none() && s.seq < before.seq / 2 {
                after = Some(s);
            }
        });
        std::thread::sleep(Duration::from_millis(5));
    }
    let after = after.unwrap();
    let _ = run.kill();
    let out = run.wait_with_output().unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(log.contains("resumed from checkpoint"), "{log}");
    // the checkpoint is at most one cutting step behind the kill (written after each one)
    assert!(
        after.severed_faces as f64 >= 0.9 * before.severed_faces as f64,
        "severed before the kill {}, after the restart {}",
        before.severed_faces,
        after.severed_faces
    );
    assert!(
        after.step + 20 >= before.step,
        "step {} → {}",
        before.step,
        after.step
    );
}
