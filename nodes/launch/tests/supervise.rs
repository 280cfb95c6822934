//! The supervisor against real processes (`/bin/sh` stands in for the incise binary: the
//! supervisor only needs a program that takes arguments and signals).

use incise_launch::{Launcher, NodeKind, NodeSpec, Supervisor};
use std::time::{Duration, Instant};

fn sh() -> Launcher {
    Launcher::new("/bin/sh")
}

fn wait_until(mut f: impl FnMut() -> bool) -> bool {
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(10) {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    false
}

#[test]
fn a_dead_node_is_restarted_only_when_it_should_be_and_reported_once() {
    let mut s = Supervisor::new(sh());
    let mut again = NodeSpec::new(NodeKind::Fem, &[]);
    again.restart = true;
    // `sh fem` fails (no such script): the node dies at once, every time
    s.start("fem", &again).unwrap();
    s.start_argv(&["-c", "exit 3"]).unwrap();
    let mut deaths = Vec::new();
    assert!(wait_until(|| {
        deaths.extend(s.poll().unwrap());
        deaths.iter().filter(|d| d.node == "fem").count() >= 2
            && deaths.iter().any(|d| d.node == "-c")
    }));
    // the one that is not restarted is reported once, with its status
    std::thread::sleep(Duration::from_millis(100));
    deaths.extend(s.poll().unwrap());
    let once: Vec<_> = deaths.iter().filter(|d| d.node == "-c").collect();
    assert_eq!(once.len(), 1, "{deaths:?}");
    assert!(once[0].status.contains('3') && !once[0].restarted);
    assert!(s.nodes[0].restarts >= 1);
}

#[test]
fn stop_ends_recorders_last_and_kills_what_ignores_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let order = dir.path().join("order");
    let o = order.display().to_string();
    let mut l = sh();
    l.grace = Duration::from_millis(500);
    let mut s = Supervisor::new(l);
    // a recorder that notes when it was told to stop, a node that notes it too, and one
    // that ignores SIGTERM
    let script = |name: &str, delay: &str| {
        vec![
            "-c".to_string(),
            format!("trap '{delay} echo {name} >> {o}; exit 0' TERM; while :; do sleep 0.01; done"),
        ]
    };
    s.start_command("rec", Some(NodeKind::Record), script("rec", ""), false)
        .unwrap();
    s.start_command(
        "node",
        Some(NodeKind::Fem),
        script("node", "sleep 0.2;"),
        false,
    )
    .unwrap();
    s.start_argv(&["-c", "trap '' TERM; while :; do sleep 0.01; done"])
        .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let exits = s.stop();
    let text = std::fs::read_to_string(&order).unwrap();
    assert_eq!(
        text.lines().collect::<Vec<_>>(),
        ["node", "rec"],
        "{exits:?}"
    );
    assert!(exits.iter().any(|e| e.killed), "{exits:?}");
    assert!(
        exits
            .iter()
            .filter(|e| !e.killed)
            .all(|e| e.status == Some(0)),
        "{exits:?}"
    );
}

#[test]
fn a_node_dies_with_the_thread_that_started_it_even_without_a_clean_stop() {
    // the supervisor leaked, as if its process were killed: the kernel ends the node
    let pid = std::thread::spawn(|| {
        let mut s = Supervisor::new(sh());
        let i = s.start_argv(&["-c", "sleep 30"]).unwrap();
        let pid = s.pid(i);
        std::mem::forget(s);
        pid
    })
    .join()
    .unwrap();
    let state = || {
        std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .ok()
            .and_then(|s| s[s.rfind(')')? + 2..].chars().next())
    };
    // dead: gone, or a zombie nobody reaped (its Child was leaked)
    assert!(
        wait_until(|| matches!(state(), None | Some('Z'))),
        "node {pid} still {:?}",
        state()
    );
}

#[test]
fn a_node_that_keeps_dying_is_restarted_with_backoff_then_given_up() {
    let mut s = Supervisor::new(sh());
    s.policy = incise_launch::RestartPolicy {
        first: Duration::from_millis(50),
        max: Duration::from_secs(1),
        limit: 3,
        window: Duration::from_secs(60),
    };
    let mut fem = NodeSpec::new(NodeKind::Fem, &[]);
    fem.restart = true;
    // `sh fem` fails at once, every time
    s.start("fem", &fem).unwrap();
    let t = Instant::now();
    let mut deaths = Vec::new();
    assert!(wait_until(|| {
        deaths.extend(s.poll().unwrap());
        deaths.iter().any(|d| d.gave_up)
    }));
    // three restarts (after 50, 100, 200 ms), then the fourth death gives up
    assert_eq!(deaths.len(), 4, "{deaths:?}");
    assert!(
        deaths[..3].iter().all(|d| d.restarted && !d.gave_up),
        "{deaths:?}"
    );
    assert!(!deaths[3].restarted, "{deaths:?}");
    assert!(
        t.elapsed() >= Duration::from_millis(350),
        "backoff: {:?}",
        t.elapsed()
    );
    assert_eq!(s.given_up(), ["fem"]);
    assert_eq!(s.nodes[0].restarts, 3);
    // and nothing more is reported
    std::thread::sleep(Duration::from_millis(200));
    assert!(s.poll().unwrap().is_empty());
}
