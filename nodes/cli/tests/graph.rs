//! Several incise processes over real shared memory: kill -9 the fem mid-contact and the force
//! fades out within 50 ms; restart it and, once the device has withdrawn and pressed again (a
//! restarted fem holds out a tool that is already in the body), contact resumes with no manual
//! clean-up; bad poses from another process are rejected while the output stays finite and
//! within the device limit.

mod common;

use common::{norm, wait_for_contact, Nodes};
use incise_msgs::bus::{latest, publish};
use incise_msgs::shm::{monotonic_ns, topic, ContactModel, ToolPose};
use std::time::{Duration, Instant};

#[test]
fn killing_the_fem_fades_the_force_and_a_restart_resumes_contact() {
    let dir = tempfile::tempdir().unwrap();
    let summary = dir.path().join("haptic.json");
    let mut nodes = Nodes::new("graph");
    let bus = nodes.bus();
    let wrench = bus.subscriber(topic::TOOL_WRENCH).unwrap();
    let haptic = nodes.spawn(&[
        "haptic",
        "--duration",
        "20",
        "--summary",
        summary.to_str().unwrap(),
    ]);
    let devsim_args = [
        "devsim",
        "--scene",
        "sphere",
        "--duration",
        "20",
        "--depth",
        "0.008",
    ];
    let devsim = nodes.spawn(&devsim_args);
    let fem = nodes.spawn(&["fem", "sphere", "--duration", "20"]);
    let w = wait_for_contact(&wrench, 0.05, Duration::from_secs(8))
        .expect("a contact force within 8 s");
    eprintln!("in contact: |F| = {:.3} N", norm(&w.force));

    // the deformed surface reaches viewers over shared memory (a triangle list, ~30 Hz)
    let surface = bus.surface_subscriber().unwrap();
    let start = Instant::now();
    let mut got = None;
    while got.is_none() && start.elapsed() < Duration::from_secs(2) {
        std::thread::sleep(Duration::from_millis(5));
        while let Ok(Some(sample)) = surface.receive() {
            got = Some((*sample.user_header(), sample.payload().to_vec()));
        }
    }
    let (header, tris) = got.expect("a surface sample");
    assert_eq!(header.triangles as usize, tris.len());
    let expect = incise_fem::surface::Surface::extract(
        &incise_fem::Scene::load("sphere")
            .unwrap()
            .build_grid(&mut |_, _| {}),
    )
    .triangle_count();
    assert_eq!(tris.len(), expect, "the whole sphere surface");
    assert!(tris.iter().all(|t| t
        .vertices
        .iter()
        .flatten()
        .all(|c| c.is_finite() && c.abs() < 1.0)
        && t.label == 1));

    // kill -9 the fem mid-contact: the haptic loop must fade the force to zero within 50 ms
    let mut killed = nodes.children.remove(fem);
    killed.kill().unwrap();
    let t_kill = monotonic_ns();
    killed.wait().unwrap();
    let mut faded_after = None;
    let start = Instant::now();
    while start.elapsed() < Duration::from_millis(500) {
        std::thread::sleep(Duration::from_micros(500));
        if let Some(w) = latest(&wrench) {
            if norm(&w.force) == 0.0 && w.stamp_ns > t_kill {
                faded_after = Some((w.stamp_ns - t_kill) as f64 * 1e-6);
                break;
            }
        }
    }
    let ms = faded_after.expect("the force reaches zero within 500 ms of kill -9");
    eprintln!("force zero {ms:.1} ms after kill -9");

    // bad poses from another process, while the fem is down
    let poses = bus.publisher(topic::TOOL_POSE).unwrap();
    for (i, p) in [
        [f64::NAN, 0.0, 0.0],
        [f64::INFINITY, 0.0, 0.0],
        [1e12, 0.0, 0.0],
    ]
    .iter()
    .enumerate()
    {
        publish(
            &poses,
            ToolPose {
                seq: 1 << 40 | i as u64,
                stamp_ns: monotonic_ns(),
                position: *p,
                ..Default::default()
            },
        )
        .unwrap();
        std::thread::sleep(Duration::from_millis(5));
    }

    // corrupt contact models from another process: rejected and counted
    let models = bus.publisher(topic::SIM_CONTACT).unwrap();
    let mut m = ContactModel {
        seq: 1,
        stamp_ns: monotonic_ns(),
        n_contacts: 9999,
        ..Default::default()
    };
    publish(&models, m).unwrap();
    std::thread::sleep(Duration::from_millis(5));
    m.n_contacts = 1;
    m.stamp_ns = monotonic_ns();
    m.stiffness[0] = f64::NAN;
    publish(&models, m).unwrap();
    std::thread::sleep(Duration::from_millis(5));

    // restart: the new fem opens the same services (stale resources of the killed one are
    // cleaned). It holds out the tool that is still in the body (issue 20, item 5), so the
    // device withdraws and presses again: a new devsim, whose press starts above the body
    nodes.spawn(&["fem", "sphere", "--duration", "20"]);
    let t_restart = Instant::now();
    nodes.terminate(devsim);
    // terminated (and reaped) above: the wait only returns its status
    let _ = nodes.children.remove(devsim).wait();
    nodes.spawn(&devsim_args);
    let resumed = wait_for_contact(&wrench, 0.05, Duration::from_secs(8));
    eprintln!(
        "contact resumed {:.2} s after the restart",
        t_restart.elapsed().as_secs_f64()
    );
    let mut worst: f64 = 0.0;
    for _ in 0..200 {
        std::thread::sleep(Duration::from_millis(1));
        if let Some(w) = latest(&wrench) {
            assert!(w.force.iter().all(|c| c.is_finite()));
            worst = worst.max(norm(&w.force));
        }
    }
    // SIGTERM, so that the haptic node writes its summary
    nodes.terminate(haptic);
    nodes.stop();
    assert!(ms <= 50.0, "faded to zero after {ms:.1} ms (> 50 ms)");
    assert!(resumed.is_some(), "contact resumed after the fem restarted");
    assert!(worst <= 3.3 + 1e-9, "within the device limit ({worst} N)");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).expect("haptic summary")).unwrap();
    assert!(
        s["bad_poses"].as_u64().unwrap() >= 3,
        "bad poses counted: {s}"
    );
    assert!(s["stale_ticks"].as_u64().unwrap() > 0);
    assert!(
        s["bad_models"].as_u64().unwrap() >= 2,
        "corrupt models counted: {s}"
    );
}

/// Each thread's allowed CPUs (`Cpus_allowed_list` of /proc/PID/task/*/status).
fn thread_cpus(pid: u32) -> Vec<String> {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return Vec::new();
    };
    tasks
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("status")).ok())
        .filter_map(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
                .map(|v| v.trim().to_string())
        })
        .collect()
}

/// Wait until every thread of `pid` is allowed exactly `want`; the threads' lists otherwise.
fn wait_for_cpus(pid: u32, want: &str) -> Result<(), Vec<String>> {
    let t = Instant::now();
    loop {
        let now = thread_cpus(pid);
        if !now.is_empty() && now.iter().all(|c| c == want) {
            // and still so a moment later, when the node has started its threads
            std::thread::sleep(Duration::from_millis(500));
            let later = thread_cpus(pid);
            return if later.iter().all(|c| c == want) {
                Ok(())
            } else {
                Err(later)
            };
        }
        if t.elapsed() > Duration::from_secs(20) {
            return Err(now);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The fem keeps off the haptic loop's core: `incise fem --cpus L` holds every thread of the
/// node on L, and `incise run` with a pinned haptic node (`--cpu N`) starts its fem on every
/// other CPU (the kernel's own account, /proc/PID/task/*/status).
#[test]
fn the_fem_keeps_off_the_haptic_loops_core() {
    let allowed = incise_haptic::rt::allowed_cpus();
    if allowed.len() < 2 {
        common::skip(
            "the_fem_keeps_off_the_haptic_loops_core",
            &format!("one CPU allowed here ({allowed:?}): nothing to keep apart"),
        );
        return;
    }
    let (rt_cpu, others) = (allowed[0], allowed[1..].to_vec());
    let others_list = incise_haptic::rt::cpu_list(&others);
    let last = allowed[allowed.len() - 1].to_string();
    let mut nodes = Nodes::new("pinned");
    let fem = nodes.spawn(&["fem", "--cpus", &last, "--duration", "30"]);
    let pid = nodes.children[fem].id();
    wait_for_cpus(pid, &last).unwrap_or_else(|l| panic!("fem --cpus {last}: threads on {l:?}"));
    nodes.terminate(fem);

    // through the supervisor: its fem child gets the complement of the haptic node's CPU
    let dir = tempfile::tempdir().unwrap();
    let graph = dir.path().join("pinned.toml");
    std::fs::write(
        &graph,
        format!(
            "[[node]]\nkind = \"fem\"\n\n[[node]]\nkind = \"haptic\"\nargs = [\"--cpu\", \"{rt_cpu}\"]\n"
        ),
    )
    .unwrap();
    let run = nodes.spawn(&["run", graph.to_str().unwrap(), "--duration", "30"]);
    let run_pid = nodes.children[run].id();
    let t = Instant::now();
    let fem_pid = loop {
        // the run's child whose command line is `… fem …`
        let found = std::fs::read_dir("/proc").unwrap().find_map(|e| {
            let pid: u32 = e.ok()?.file_name().to_str()?.parse().ok()?;
            let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
            let ppid: u32 = stat
                .rsplit(')')
                .next()?
                .split_whitespace()
                .nth(1)?
                .parse()
                .ok()?;
            let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
            let fem = cmd.split(|b| *b == 0).any(|a| a == b"fem");
            (ppid == run_pid && fem).then_some(pid)
        });
        if let Some(p) = found {
            break p;
        }
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "incise run started no fem"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    wait_for_cpus(fem_pid, &others_list).unwrap_or_else(|l| {
        panic!(
            "incise run with haptic --cpu {rt_cpu}: its fem's threads on {l:?}, not {others_list}"
        )
    });
    nodes.terminate(run);
}
