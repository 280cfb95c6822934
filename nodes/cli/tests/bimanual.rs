//! Two hands (paper §4.1) across real processes: the bimanual graph on the flap scene — a
//! grasper (tool 0) pulls the flap taut, a scalpel (tool 1) cuts across it — recorded to MCAP;
//! the grasper's force at 1 kHz shows the tension and its drop when the cut completes, bounded
//! in rate. And killing one device's stream fades only that device's force.

mod common;

use common::{norm, Nodes, Recorder};
use incise_msgs::shm::{wrench_flags, ToolPose, ToolWrench};
use incise_recorder::{cdr, read};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(p)
}

/// The haptic loop's device force-rate limit (the default profile), N/s.
const MAX_FORCE_RATE: f64 = 500.0;

#[test]
fn grasp_pull_cut_the_grasper_feels_the_tension_drop_at_1_khz() {
    let _one = common::one_graph();
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("bimanual.mcap");
    let run = common::json_of(
        Command::new(env!("CARGO_BIN_EXE_incise"))
            .args(["run", "config/graph-bimanual.toml", "--duration", "5.5"])
            .args(["--record", bag.to_str().unwrap(), "--json"])
            .current_dir(repo(""))
            .env(
                incise_msgs::bus::DOMAIN_VAR,
                format!("bimanual-{}", std::process::id()),
            ),
    );
    // the flap scene cuts in `separate` mode: faces severed, no voxel removed
    assert!(run["severed_faces"].as_u64().unwrap() > 0, "{run}");
    // both hands' forces, as recorded
    let mut w: [Vec<ToolWrench>; 2] = [Vec::new(), Vec::new()];
    let mut poses: [Vec<ToolPose>; 2] = [Vec::new(), Vec::new()];
    read::read_messages(&bag, |m| {
        if m.channel.topic == "/incise/tool/wrench" {
            let x: ToolWrench = cdr::decode(m.data).unwrap();
            if (x.tool_id as usize) < 2 {
                w[x.tool_id as usize].push(x);
            }
        } else if m.channel.topic == "/incise/tool/pose" {
            let x: ToolPose = cdr::decode(m.data).unwrap();
            if (x.tool_id as usize) < 2 {
                poses[x.tool_id as usize].push(x);
            }
        }
    })
    .unwrap();
    // the first force of either device (the second device's may come first)
    let t0 = w[0][0].stamp_ns.min(w[1][0].stamp_ns);
    // (poses may come before the first force)
    let secs = |stamp_ns: u64| (stamp_ns as i64 - t0 as i64) as f64 * 1e-9;
    let at = |s: &ToolWrench| secs(s.stamp_ns);
    for (id, forces) in w.iter().enumerate() {
        // one force per period: the median interval is the 1 ms period (a shared 2-core
        // machine may make the loop miss some deadlines, not change its period)
        let mut gaps: Vec<u64> = forces
            .windows(2)
            .map(|p| p[1].stamp_ns - p[0].stamp_ns)
            .collect();
        gaps.sort_unstable();
        let median_ms = gaps[gaps.len() / 2] as f64 * 1e-6;
        let span = at(forces.last().unwrap()) - at(&forces[0]);
        assert!(
            (median_ms - 1.0).abs() < 0.1 && forces.len() as f64 > 800.0 * span,
            "tool {id}: {} forces over {span:.2} s, median interval {median_ms} ms: expected 1 kHz",
            forces.len()
        );
    }
    // the scripts' moments, from the recorded poses rather than from the first force: how long
    // the fem takes to publish its first model (the first force) after the devsims began their
    // scripts is the machine's (under load, 0.1 s more put the grasper's lift inside a window
    // fixed on the first force)
    let scalpel_out = poses[1]
        .iter()
        .skip_while(|p| p.position[2] > 0.01)
        .find(|p| p.position[2] >= 0.03)
        .map(|p| secs(p.stamp_ns))
        .expect("the scalpel comes down into the flap and back out to 3 cm");
    let hold = poses[0]
        .iter()
        .rfind(|p| secs(p.stamp_ns) <= scalpel_out)
        .expect("the grasper's pose while the scalpel leaves")
        .position;
    let lifted = poses[0]
        .iter()
        .filter(|p| secs(p.stamp_ns) > scalpel_out)
        .find(|p| p.position[2] - hold[2] > 5e-4)
        .map_or(f64::INFINITY, |p| secs(p.stamp_ns));
    // on the script 3 cm up is 4.13 s and the lift's first half millimetre 5.05 s
    assert!(
        lifted - scalpel_out > 0.8,
        "the scalpel out at {scalpel_out:.2} s, the grasper lifting at {lifted:.2} s"
    );
    // the grasper (tool 0): taut after the pull (2.2–2.7 s on the script: the scalpel has not
    // touched yet)
    let g = &w[0];
    let window = |a: f64, b: f64| -> Vec<f64> {
        g.iter()
            .filter(|s| at(s) >= a && at(s) <= b)
            .map(|s| -s.force[0])
            .collect()
    };
    let taut = window(scalpel_out - 1.9, scalpel_out - 1.4);
    let tension = taut.iter().sum::<f64>() / taut.len() as f64;
    // E ε A of the flap: 2e4 Pa × (1 cm / 7 cm) × 2 cm² = 0.57 N
    assert!(
        tension > 0.3 && tension < 1.2,
        "tension {tension} N before the cut"
    );
    // the cut completes while the scalpel comes down (2.5–3.75 s on the script) and the scalpel
    // is out of it by ~4.1 s (the cut severs, no kerf: the lips hold the blade until it leaves):
    // the tension drops below a tenth of what it was, and stays down until the grasper lifts the
    // freed part (5 s)
    let (freed_from, freed_to) = (scalpel_out + 0.15, lifted.min(scalpel_out + 1.0) - 0.15);
    let freed = window(freed_from, freed_to);
    let left = freed.iter().fold(0.0f64, |a, f| a.max(f.abs()));
    // the grasper's pull every 0.1 s, to tell a late cut from one that left tissue whole
    let timeline: Vec<String> = (20..55)
        .map(|k| {
            let f = window(k as f64 * 0.1, k as f64 * 0.1 + 0.1);
            let mean = f.iter().sum::<f64>() / f.len().max(1) as f64;
            format!("{:.1} s {mean:.3}", k as f64 * 0.1)
        })
        .collect();
    assert!(
        left < 0.1 * tension,
        "after the cut ({:.2}–{:.2} s: the scalpel out at {scalpel_out:.2} s, the grasper lifting \
         at {lifted:.2} s) the grasper still feels {left} N (taut: {tension} N); its pull by \
         0.1 s: {}; {run}",
        freed_from,
        freed_to,
        timeline.join(", ")
    );
    // the drop at 1 kHz: bounded by the device's force-rate limit, spread over several ticks
    let mut steepest = 0.0f64;
    for p in g.windows(2) {
        let dt = (p[1].stamp_ns - p[0].stamp_ns) as f64 * 1e-9;
        if dt > 0.0 {
            let df = ((p[1].force[0] - p[0].force[0]).powi(2)
                + (p[1].force[1] - p[0].force[1]).powi(2)
                + (p[1].force[2] - p[0].force[2]).powi(2))
            .sqrt();
            steepest = steepest.max(df / dt.max(1e-3));
        }
    }
    assert!(
        steepest <= MAX_FORCE_RATE * 1.001,
        "force rate {steepest} N/s over the limit"
    );
    let falling: Vec<&ToolWrench> = g
        .iter()
        .filter(|s| at(s) > scalpel_out - 1.4 && at(s) < freed_from)
        .filter(|s| -s.force[0] < 0.9 * tension && -s.force[0] > 0.1 * tension)
        .collect();
    assert!(
        falling.len() >= 2,
        "the drop is seen at 1 kHz between its levels ({} ticks)",
        falling.len()
    );
    eprintln!(
        "tension {tension:.3} N → {left:.4} N; steepest {steepest:.0} N/s; {} ticks in the drop; \
         the scalpel out at {scalpel_out:.2} s, the grasper lifting at {lifted:.2} s",
        falling.len()
    );
    // the scalpel (tool 1) pressed while cutting
    assert!(w[1].iter().any(|s| norm(&s.force) > 0.1));
    // and the session replays bit for bit: each device's forces, each tool's contact models
    // (the grasp's state from the recorded gripper)
    let out = Command::new(env!("CARGO_BIN_EXE_incise"))
        .args(["replay", "--lockstep", "--json", bag.to_str().unwrap()])
        .output()
        .unwrap();
    let r: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|_| panic!("{}", String::from_utf8_lossy(&out.stderr)));
    assert!(
        out.status.success() && r["identical"] == true && r["fem"]["identical"] == true,
        "{r}"
    );
    // built from the typed configurations the recording keeps (each device's own limits)
    assert_eq!(r["configured_from"], "haptic_config", "{r}");
    assert_eq!(r["fem"]["configured_from"], "fem_config", "{r}");
    let info = read::info(&bag).unwrap();
    let setup: incise_haptic::HapticSetup =
        serde_json::from_str(&info.metadata["incise"]["haptic_config"]).unwrap();
    assert_eq!(setup.devices.len(), 2, "{setup:?}");
    assert!(r["forces_compared"].as_u64().unwrap() as usize == w[0].len() + w[1].len());
    // the haptic node's stop (its fade-out, 10 ms of time: fewer ticks where the loop missed
    // deadlines) is in the bag for each device, ending at zero, and replays too
    use incise_msgs::shm::wrench_flags::STOPPING;
    let mut faded = 0;
    for (id, forces) in w.iter().enumerate() {
        let fade: Vec<&ToolWrench> = forces.iter().filter(|x| x.flags & STOPPING != 0).collect();
        assert!(fade.len() >= 2, "device {id}: {} faded forces", fade.len());
        assert_eq!(
            fade.last().unwrap().force,
            [0.0; 3],
            "device {id}: the fade ends at zero"
        );
        faded += fade.len();
    }
    assert_eq!(r["forces_faded"].as_u64().unwrap() as usize, faded, "{r}");
}

#[test]
fn killing_one_device_fades_only_its_force() {
    let _one = common::one_graph();
    let mut g = Nodes::new("bimanual-kill");
    let bus = g.bus();
    let mut rec = Recorder::new(&bus);
    // both hands hold still in the flap: the grasper closed on its end, the scalpel's edge
    // pressing 1 mm into the top near the clamp (short of its cutting depth)
    let dir = tempfile::tempdir().unwrap();
    let hold = |name: &str, rows: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, rows).unwrap();
        p.to_str().unwrap().to_string()
    };
    let grasper = hold(
        "g.csv",
        "0, 0.074, 0.01, 0.012, 1\n0.3, 0.074, 0.01, 0.012, 0\n0.8, 0.082, 0.01, 0.012, 0\n",
    );
    let pusher = hold("p.csv", "0, 0.012, 0.01, 0.03\n0.8, 0.012, 0.01, 0.024\n");
    g.spawn(&["fem", "flap"]);
    g.spawn(&["haptic", "--scene", "flap"]);
    g.spawn(&[
        "devsim",
        "--scene",
        "flap",
        "--tool-id",
        "0",
        "--tool-path",
        &grasper,
    ]);
    let right = g.spawn(&[
        "devsim",
        "--scene",
        "flap",
        "--tool-id",
        "1",
        "--tool-path",
        &pusher,
    ]);
    rec.record(Duration::from_secs(3));
    let held = |rec: &Recorder, id: u32| -> Vec<ToolWrench> {
        rec.wrench
            .iter()
            .filter(|w| w.tool_id == id)
            .copied()
            .collect()
    };
    let (l, r) = (held(&rec, 0), held(&rec, 1));
    let (fl, fr) = (
        norm(&l.last().unwrap().force),
        norm(&r.last().unwrap().force),
    );
    assert!(
        fl > 0.1 && fr > 0.05,
        "both hands feel the tissue: {fl} N, {fr} N"
    );
    // the right hand's device dies
    let killed_at = incise_msgs::shm::monotonic_ns();
    let mut dead = g.children.remove(right);
    let _ = dead.kill();
    let _ = dead.wait();
    rec.record(Duration::from_secs(1));
    let (l, r) = (held(&rec, 0), held(&rec, 1));
    let after = |v: &[ToolWrench], ms: u64| -> Vec<ToolWrench> {
        v.iter()
            .filter(|w| w.stamp_ns > killed_at + ms * 1_000_000)
            .copied()
            .collect()
    };
    // the dead device's force is zero within the watchdog (50 ms) + fade (10 ms)…
    let r_late = after(&r, 80);
    assert!(!r_late.is_empty(), "the loop still answers the dead device");
    assert!(
        r_late.iter().all(|w| norm(&w.force) == 0.0),
        "the dead device's force fades to zero"
    );
    assert!(r_late
        .iter()
        .all(|w| w.flags & wrench_flags::DEVICE_SILENT != 0));
    // the live device is undisturbed: its force holds, never flagged silent
    let l_late = after(&l, 0);
    assert!(
        l_late.len() > 800,
        "{} forces of the live device",
        l_late.len()
    );
    assert!(l_late
        .iter()
        .all(|w| w.flags & wrench_flags::DEVICE_SILENT == 0));
    let f_end = norm(&l_late.last().unwrap().force);
    assert!(
        (f_end - fl).abs() < 0.25 * fl,
        "the live device's force {fl} N → {f_end} N"
    );
    g.stop();
}
