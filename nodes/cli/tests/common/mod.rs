//! Helpers shared by the multi-process tests: spawning nodes of the one `incise` binary, and
//! recording what they publish over real shared memory.
#![allow(dead_code)] // each test binary uses its own subset

use incise_msgs::bus::{drain, latest, Bus, Sub};
use incise_msgs::shm::{topic, ContactModel, SimStats, ToolPose, ToolWrench};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

/// One real-time graph at a time within a test binary: each test runs fem, haptic, bridge and
/// a device on the 2 cores of the reference machine, and two at once starve each other (a
/// driver replica stalled for 50 ms at a time under CI's load).
static ONE_GRAPH: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Hold this for the whole test (a failed test's poisoned lock is taken as well).
pub fn one_graph() -> std::sync::MutexGuard<'static, ()> {
    ONE_GRAPH.lock().unwrap_or_else(|e| e.into_inner())
}

/// Nodes of one test graph, in their own bus domain (tests of one binary run in parallel), killed
/// when dropped so that a failing assertion leaves no node running.
pub struct Nodes {
    pub domain: String,
    pub children: Vec<Child>,
    /// Extra environment for every node (e.g. ROS_DOMAIN_ID).
    pub env: Vec<(String, String)>,
}

impl Nodes {
    pub fn new(domain: &str) -> Self {
        Self {
            domain: format!("{domain}-{}", std::process::id()),
            children: Vec::new(),
            env: Vec::new(),
        }
    }

    /// This test's own connection to the graph's domain.
    pub fn bus(&self) -> Bus {
        Bus::in_domain(&format!("incise-test-{}", self.domain), &self.domain).unwrap()
    }

    /// How this graph's nodes start: the incise binary in the graph's domain, with `env`.
    fn launcher(&self) -> incise_launch::Launcher {
        let mut l = incise_launch::Launcher::new(env!("CARGO_BIN_EXE_incise"))
            .env(incise_msgs::bus::DOMAIN_VAR, &self.domain);
        for (k, v) in &self.env {
            l = l.env(k, v);
        }
        l
    }

    fn push(&mut self, l: incise_launch::Launcher, args: &[&str]) -> usize {
        let argv: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        self.children.push(l.spawn(&argv).expect("spawn node"));
        self.children.len() - 1
    }

    /// Start `incise <args>`; its index in `children`.
    pub fn spawn(&mut self, args: &[&str]) -> usize {
        self.push(self.launcher(), args)
    }

    /// Start `incise <args>` inside network namespace `netns` (`ip netns exec`).
    pub fn spawn_in(&mut self, netns: &str, args: &[&str]) -> usize {
        self.push(
            self.launcher().wrapped_in(&["ip", "netns", "exec", netns]),
            args,
        )
    }

    /// SIGTERM one node (it ends its loop and writes its summary) and wait for it.
    pub fn terminate(&mut self, i: usize) {
        incise_launch::terminate(&mut self.children[i], Duration::from_secs(20));
    }

    /// SIGTERM every node, then wait for them all; asserts that each ended cleanly (a node that
    /// crashed mid-run fails the test that ran it).
    pub fn stop(&mut self) {
        for c in &mut self.children {
            // SAFETY: a signal to our own child, not yet waited for
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        }
        let statuses: Vec<_> = self.children.iter_mut().map(|c| c.wait()).collect();
        self.children.clear();
        for (i, st) in statuses.into_iter().enumerate() {
            let st = st.expect("wait for a node");
            assert!(
                st.success(),
                "node {i} of `{}` ended with {st}",
                self.domain
            );
        }
    }
}

impl Drop for Nodes {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

pub fn norm(f: &[f64; 3]) -> f64 {
    (f[0].powi(2) + f[1].powi(2) + f[2].powi(2)).sqrt()
}

/// Wait until the force stays above `f` for 100 ms; the newest wrench.
pub fn wait_for_contact(sub: &Sub<ToolWrench>, f: f64, within: Duration) -> Option<ToolWrench> {
    let start = Instant::now();
    let mut since = None;
    while start.elapsed() < within {
        std::thread::sleep(Duration::from_millis(1));
        if let Some(w) = latest(sub) {
            if norm(&w.force) > f {
                let s = *since.get_or_insert(Instant::now());
                if s.elapsed() > Duration::from_millis(100) {
                    return Some(w);
                }
            } else {
                since = None;
            }
        }
    }
    None
}

/// Every pose, wrench, contact model and step stat the graph publishes, as received.
pub struct Recorder {
    poses: Sub<ToolPose>,
    wrenches: Sub<ToolWrench>,
    models: Sub<ContactModel>,
    stats: Sub<SimStats>,
    pub pose: Vec<ToolPose>,
    pub wrench: Vec<ToolWrench>,
    pub model: Vec<ContactModel>,
    pub stat: Vec<SimStats>,
}

impl Recorder {
    pub fn new(bus: &Bus) -> Self {
        Self {
            poses: bus.recording_subscriber(topic::TOOL_POSE).unwrap(),
            wrenches: bus.recording_subscriber(topic::TOOL_WRENCH).unwrap(),
            models: bus.subscriber(topic::SIM_CONTACT).unwrap(),
            stats: bus.subscriber(topic::SIM_STATS).unwrap(),
            pose: Vec::new(),
            wrench: Vec::new(),
            model: Vec::new(),
            stat: Vec::new(),
        }
    }

    /// Record for `d`, draining every millisecond (the buffers hold 16 samples).
    pub fn record(&mut self, d: Duration) {
        let start = Instant::now();
        while start.elapsed() < d {
            std::thread::sleep(Duration::from_millis(1));
            self.poll();
        }
    }

    pub fn poll(&mut self) {
        drain(&self.poses, |p| self.pose.push(p));
        drain(&self.wrenches, |w| self.wrench.push(w));
        drain(&self.models, |m| self.model.push(m));
        drain(&self.stats, |s| self.stat.push(s));
    }

    /// Wrenches lost between the first and the last recorded (by their sequence numbers).
    pub fn lost_wrenches(&self) -> u64 {
        match (self.wrench.first(), self.wrench.last()) {
            (Some(a), Some(b)) => (b.seq - a.seq + 1).saturating_sub(self.wrench.len() as u64),
            _ => 0,
        }
    }

    /// The position of the pose with this sequence number, if it was recorded.
    pub fn pose_position(&self, seq: u64) -> Option<[f64; 3]> {
        self.pose
            .binary_search_by_key(&seq, |p| p.seq)
            .ok()
            .map(|i| self.pose[i].position)
    }
}

/// Whether `python3` can import every module in `modules` (e.g. "mcap, rosbags").
pub fn python_has(modules: &str) -> bool {
    Command::new("python3")
        .args(["-c", &format!("import {modules}")])
        .output()
        .is_ok_and(|o| o.status.success())
}

/// Run a Python helper script; it must succeed; its stdout as JSON (Null when it printed
/// nothing).
pub fn python_json(script: &str, args: &[&str]) -> serde_json::Value {
    let out = Command::new("python3")
        .arg(script)
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python3 {script} {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    if out.stdout.is_empty() {
        serde_json::Value::Null
    } else {
        serde_json::from_slice(&out.stdout).unwrap()
    }
}

/// A test that cannot run here says why where people see it — and fails instead when
/// `INCISE_REQUIRE_ALL` is set (CI sets it): a skip must never read as a pass there.
pub fn skip(test: &str, why: &str) {
    assert!(
        std::env::var_os("INCISE_REQUIRE_ALL").is_none(),
        "{test}: INCISE_REQUIRE_ALL is set but it cannot run: {why}"
    );
    eprintln!("skipped {test}: {why}");
    // cargo test hides a passing test's stderr: the test command (tests/run.sh) lists these
    // at the end, so that a skip never reads as "ok"
    let log = std::env::var_os("INCISE_SKIP_LOG")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| concat!(env!("CARGO_TARGET_TMPDIR"), "/incise-skipped.txt").into());
    if let Ok(mut f) = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)
    {
        let _ = std::io::Write::write_all(&mut f, format!("{test}: {why}\n").as_bytes());
    }
}

/// Whether Python's Cyclone DDS is there; a skip (or, under INCISE_REQUIRE_ALL, a failure)
/// otherwise.
pub fn cyclone_or_skip(test: &str) -> bool {
    if python_has("cyclonedds") {
        return true;
    }
    skip(
        test,
        "Python `cyclonedds` is not installed (pip install cyclonedds; .ci/run does)",
    );
    false
}

/// The Cyclone DDS driver replicas (tests/interop/cyclone_device.py).
pub const REPLICA: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../tests/interop/cyclone_device.py"
);

/// Start a driver replica (`press` or `listen`) on `ros_domain`; its JSON with `wait_replica`.
pub fn replica(ros_domain: &str, args: &[&str]) -> Child {
    Command::new("python3")
        .arg(REPLICA)
        .args(args)
        .env("ROS_DOMAIN_ID", ros_domain)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("python3")
}

/// A finished process's output: it must have succeeded; its stdout as JSON (`what` names it in
/// the failure).
fn json_out(out: std::process::Output, what: &str) -> serde_json::Value {
    assert!(
        out.status.success(),
        "{what} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{what}: its output is not JSON: {e}: {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

/// A replica's report; it must have succeeded.
pub fn wait_replica(c: Child, what: &str) -> serde_json::Value {
    json_out(
        c.wait_with_output().unwrap(),
        &format!("{what} (the replica)"),
    )
}

/// Run `cmd` (an `incise …` command, its arguments and environment set): it must succeed; its
/// stdout as JSON.
pub fn json_of(cmd: &mut Command) -> serde_json::Value {
    json_out(cmd.output().unwrap(), &format!("{cmd:?}"))
}

/// A held devsim (`how`: `--hand`, or `--ros PROFILE`) pressing 6 mm into the sphere for 4 s
/// beside the graph's running nodes; then every node stopped and its summary checked
/// ([`assert_hand_at_rest`]).
pub fn held_press(nodes: &mut Nodes, how: &[&str], what: &str) {
    let dir = tempfile::tempdir().unwrap();
    let summary = dir.path().join("devsim.json");
    let mut args = vec!["devsim"];
    args.extend_from_slice(how);
    args.extend_from_slice(&["--scene", "sphere", "--depth", "0.006", "--duration", "4"]);
    args.extend_from_slice(&["--summary", summary.to_str().unwrap()]);
    let devsim = nodes.spawn(&args);
    // the press reaches its depth after ~1.6 s; the hand then holds until the end
    let _ = nodes.children[devsim].wait();
    nodes.stop();
    assert_hand_at_rest(&summary, what);
}

/// A held devsim's summary (`--summary`): forces came back, and over its last half second the
/// handle rested where the grip balances the force, aim + F / k_grip (to 20 %).
pub fn assert_hand_at_rest(summary: &std::path::Path, what: &str) {
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(summary).expect("devsim summary")).unwrap();
    eprintln!("{what}: {s}");
    assert!(
        s["forces_received"].as_u64().unwrap() > 50,
        "{what}: forces came back: {s}"
    );
    let r = &s["last_0_5_s"];
    let (aim, z, f) = (
        r["aim_z"].as_f64().unwrap(),
        r["handle_z"].as_f64().unwrap(),
        r["force_z"].as_f64().unwrap(),
    );
    let k = s["hand_stiffness"].as_f64().unwrap();
    assert!(f > 0.05, "{what}: the sphere pushes back ({f} N)");
    assert!(
        (z - aim - f / k).abs() < 0.2 * f / k,
        "{what}: the handle rests where the grip balances the force: {z} vs {} (aim {aim})",
        aim + f / k
    );
}
