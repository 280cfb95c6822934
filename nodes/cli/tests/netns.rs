//! Two hosts: the device in one network namespace (Eclipse Cyclone DDS), fem + haptic + bridge in
//! another, joined only by a veth pair; DDS bound to that link (`incise bridge --interface`).
//! Needs root (CI runs as root); elsewhere it prints why it skips. Traffic stays inside the two
//! namespaces this test creates.

mod common;

use common::Nodes;
use std::process::Command;

fn ip(args: &[&str]) -> bool {
    Command::new("ip")
        .args(args)
        .output()
        .is_ok_and(|o| o.status.success())
}

/// The namespaces and link, removed when dropped.
struct TwoHosts {
    device: String,
    sim: String,
}

impl Drop for TwoHosts {
    fn drop(&mut self) {
        ip(&["netns", "del", &self.device]);
        ip(&["netns", "del", &self.sim]);
    }
}

#[test]
fn device_and_simulation_hosts_apart_over_ros2() {
    // SAFETY: geteuid has no preconditions
    if unsafe { libc::geteuid() } != 0 {
        common::skip(
            "device_and_simulation_hosts_apart_over_ros2",
            "network namespaces need root (CI runs as root)",
        );
        return;
    }
    if !common::python_has("cyclonedds") {
        common::skip(
            "device_and_simulation_hosts_apart_over_ros2",
            "Python `cyclonedds` is not installed (tests/run.sh installs it)",
        );
        return;
    }
    let id = std::process::id() % 100_000;
    let net = std::process::id() % 250 + 1;
    let hosts = TwoHosts {
        device: format!("inc-dev-{id}"),
        sim: format!("inc-sim-{id}"),
    };
    let (va, vb) = (format!("ivd{id}"), format!("ivs{id}"));
    let (a_ip, b_ip) = (format!("10.231.{net}.1"), format!("10.231.{net}.2"));
    for args in [
        vec!["netns", "add", hosts.device.as_str()],
        vec!["netns", "add", hosts.sim.as_str()],
        vec![
            "link",
            "add",
            va.as_str(),
            "type",
            "veth",
            "peer",
            "name",
            vb.as_str(),
        ],
        vec!["link", "set", va.as_str(), "netns", hosts.device.as_str()],
        vec!["link", "set", vb.as_str(), "netns", hosts.sim.as_str()],
    ] {
        assert!(ip(&args), "ip {args:?}");
    }
    for (ns, dev, addr) in [(&hosts.device, &va, &a_ip), (&hosts.sim, &vb, &b_ip)] {
        let cidr = format!("{addr}/24");
        for args in [
            vec!["-n", ns.as_str(), "link", "set", "lo", "up"],
            vec![
                "-n",
                ns.as_str(),
                "addr",
                "add",
                cidr.as_str(),
                "dev",
                dev.as_str(),
            ],
            vec![
                "-n",
                ns.as_str(),
                "link",
                "set",
                dev.as_str(),
                "up",
                "multicast",
                "on",
            ],
        ] {
            assert!(ip(&args), "ip {args:?}");
        }
    }
    let mut nodes = Nodes::new("netns");
    nodes.env.push(("ROS_DOMAIN_ID".into(), "7".into()));
    // the simulation host's graph, as a lab would write it: `incise run` with the bridge bound
    // to the link to the device host
    let dir = tempfile::tempdir().unwrap();
    let graph = dir.path().join("sim-host.toml");
    std::fs::write(
        &graph,
        format!(
            "[[node]]\nkind = \"fem\"\nargs = [\"sphere\", \"--surface-hz\", \"0\"]\n\n\
             [[node]]\nkind = \"haptic\"\n\n\
             [[node]]\nkind = \"bridge\"\nargs = [\"--profile\", \"generic\", \"--interface\", \"{b_ip}\"]\n"
        ),
    )
    .unwrap();
    nodes.spawn_in(
        &hosts.sim,
        &["run", graph.to_str().unwrap(), "--duration", "30"],
    );
    let uri = format!(
        "<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface address='{a_ip}'/></Interfaces>\
         <AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>\
         <Peers><Peer address='{b_ip}'/></Peers></Discovery></Domain></CycloneDDS>"
    );
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tests/interop/cyclone_device.py"
    );
    let out = Command::new("ip")
        .args([
            "netns",
            "exec",
            &hosts.device,
            "python3",
            script,
            "press",
            "generic",
            "--seconds",
            "6",
        ])
        .env("ROS_DOMAIN_ID", "7")
        .env("CYCLONEDDS_URI", &uri)
        .output()
        .unwrap();
    nodes.stop();
    assert!(
        out.status.success(),
        "device: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    eprintln!("two hosts over a veth pair: {r}");
    assert!(
        r["received"].as_u64().unwrap() > 100,
        "forces reached the device host: {r}"
    );
    assert!(
        r["peak_n"].as_f64().unwrap() > 0.05,
        "the press is felt: {r}"
    );
    assert!(
        r["round_trip_us"]["samples"].as_u64().unwrap() > 100,
        "round trips timed: {r}"
    );
    drop(hosts);
}
