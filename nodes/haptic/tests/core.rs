//! The haptic core against the properties a device needs: unilateral contact, no allocation in
//! the tick, bounded force steps across model switches, watchdog fade, passivity, rejection of bad
//! input — and that extrapolating the contact model beats a zero-order hold against the fem run
//! at 1 kHz as ground truth.

use incise_haptic::{Extrapolation, HapticConfig, HapticCore};
use incise_msgs::shm::{ContactModel, ContactPoint, ToolPose};
mod common;

const MS: u64 = 1_000_000;

fn pose(seq: u64, z: f64) -> ToolPose {
    ToolPose {
        seq,
        stamp_ns: seq * MS,
        position: [0.0, 0.0, z],
        ..Default::default()
    }
}

/// A flat contact patch under the tool at z = 0: `n` contacts of stiffness k at depth d (normal
/// +z pushes the tissue down... out of the tool, i.e. −z), wrench consistent with them.
fn plane_model(seq: u64, stamp_ns: u64, depth: f64, k: f64, compliance: f64) -> ContactModel {
    let mut m = ContactModel {
        seq,
        stamp_ns,
        ..Default::default()
    };
    let pts: Vec<ContactPoint> = (0..4)
        .map(|i| ContactPoint {
            point: [0.01 * (i as f64 - 1.5), 0.0, -0.005],
            normal: [0.0, 0.0, -1.0],
            depth,
            stiffness: k,
        })
        .collect();
    m.set_contacts(&pts);
    m.position = [0.0, 0.0, 0.0];
    let fz = 4.0 * k * depth; // on the tool, upwards
    m.wrench = [0.0, 0.0, fz, 0.0, 0.0, 0.0];
    m.penalty_stiffness[2 * 6 + 2] = 4.0 * k;
    m.stiffness[2 * 6 + 2] = 4.0 * k * compliance;
    m
}

#[test]
fn moving_away_releases_the_contact_and_pressing_in_stiffens_it() {
    let mut h = HapticCore::new(HapticConfig {
        passivity: false,
        ..Default::default()
    });
    h.offer_model(&plane_model(1, 0, 0.001, 100.0, 0.5), 0);
    let mut t = 0;
    let mut at = |h: &mut HapticCore, z: f64| {
        t += 100 * MS;
        h.offer_pose(&pose(t / MS, z));
        h.config.stale_after = 1e9;
        // settle the rate limiter
        let mut w = h.tick(t);
        for i in 1..50 {
            w = h.tick(t + i * MS);
        }
        t += 50 * MS;
        w.force[2]
    };
    let f0 = at(&mut h, 0.0);
    assert!(
        (f0 - 0.4).abs() < 1e-9,
        "the model's own force at its pose: {f0}"
    );
    // 1 mm down (into the tissue) with compliance 0.5: penetration +0.5 mm per contact
    let f1 = at(&mut h, -0.001);
    assert!((f1 - 0.6).abs() < 1e-9, "stiffer when pressing: {f1}");
    // 2 mm up: the contacts release entirely, no pulling force
    let f2 = at(&mut h, 0.002);
    assert_eq!(f2, 0.0, "unilateral");
}

#[test]
fn the_tick_does_not_allocate() {
    let mut h = HapticCore::new(HapticConfig::default());
    let models: Vec<ContactModel> = (1..=50)
        .map(|i| plane_model(i, i * 25 * MS, 0.001 * (i % 3) as f64, 200.0, 0.7))
        .collect();
    let poses: Vec<ToolPose> = (1..=2000)
        .map(|i| pose(i, -0.0005 * ((i as f64) * 0.01).sin()))
        .collect();
    let (allocations, ()) = common::allocations_in(|| {
        for (i, p) in poses.iter().enumerate() {
            let now = (i as u64 + 1) * MS;
            if i % 25 == 0 {
                h.offer_model(&models[i / 40], now);
            }
            h.offer_pose(p);
            std::hint::black_box(h.tick(now));
        }
    });
    assert_eq!(allocations, 0, "heap allocations inside the loop");
}

#[test]
fn force_steps_are_bounded_across_model_switches() {
    // a model switch from 0 N to 3 N (a jump) is blended and rate-limited
    let cfg = HapticConfig {
        passivity: false,
        stale_after: 10.0,
        ..Default::default()
    };
    let mut h = HapticCore::new(cfg);
    h.offer_pose(&pose(1, 0.0));
    h.offer_model(&plane_model(1, 0, 0.0, 100.0, 1.0), 0);
    let mut last = 0.0f64;
    let mut worst = 0.0f64;
    for i in 1..200u64 {
        let now = i * MS;
        if i == 50 {
            h.offer_model(&plane_model(2, now, 0.0075, 100.0, 1.0), now); // 3 N
        }
        let f = h.tick(now).force[2];
        worst = worst.max((f - last).abs());
        last = f;
    }
    assert!((last - 3.0).abs() < 1e-9 && last <= cfg.device.max_force);
    let bound = cfg.device.max_force_rate * 1e-3; // 0.5 N per ms
    assert!(
        worst <= bound + 1e-12,
        "largest step {worst} N/ms > {bound}"
    );
}

#[test]
fn a_stale_model_fades_to_zero_within_50_ms() {
    let cfg = HapticConfig {
        passivity: false,
        ..Default::default()
    };
    let mut h = HapticCore::new(cfg);
    h.offer_pose(&pose(1, 0.0));
    h.offer_model(&plane_model(1, 0, 0.005, 100.0, 1.0), 0);
    let mut zero_at = None;
    for i in 1..200u64 {
        let w = h.tick(i * MS);
        if i < 20 {
            assert!((w.force[2] - 2.0).abs() < 0.5 || i < 5);
        }
        if w.force[2] == 0.0 && zero_at.is_none() {
            zero_at = Some(i);
        }
    }
    let t = zero_at.expect("the force reaches zero");
    assert!(t <= 50, "zero after {t} ms");
    assert!(
        t as f64 >= 1e3 * cfg.stale_after,
        "and not before the model is stale ({t} ms)"
    );
    assert!(h.counters.stale_ticks > 0);
}

/// Issue 12, item 5: after a stale period (the fem stopped, e.g. kill -STOP) the force stepped
/// from 0 to its full value when the fem came back. The blend starts from the force as it was
/// being sent — faded to zero — so the new model's force fades in over the blend time.
#[test]
fn after_a_stale_period_the_force_fades_back_in() {
    let cfg = HapticConfig {
        passivity: false,
        ..Default::default()
    };
    let mut h = HapticCore::new(cfg);
    h.offer_model(&plane_model(1, 0, 0.005, 100.0, 1.0), 0);
    let mut last = 0.0;
    for i in 1..=100u64 {
        h.offer_pose(&pose(i, 0.0));
        last = h.tick(i * MS).force[2];
    }
    assert_eq!(last, 0.0, "stale: faded out");
    // the fem is back at 100 ms with the same contact
    let blend_ms = (cfg.blend * 1e3).round() as u64;
    h.offer_model(&plane_model(2, 100 * MS, 0.005, 100.0, 1.0), 100 * MS);
    let mut forces = Vec::new();
    for i in 101..=100 + 2 * blend_ms {
        h.offer_pose(&pose(i, 0.0));
        forces.push(h.tick(i * MS).force[2]);
    }
    let full = 4.0 * 100.0 * 0.005;
    // rising over the blend time, not at the rate limit: each tick adds about full / blend
    for (k, f) in forces.iter().enumerate().take(blend_ms as usize) {
        let expect = full * (k + 1) as f64 / blend_ms as f64;
        assert!(
            (f - expect).abs() < 0.05 * full,
            "tick {k}: {f} N, expected {expect} N"
        );
    }
    assert!((forces.last().unwrap() - full).abs() < 1e-9, "{forces:?}");
}

#[test]
fn passivity_removes_energy_an_active_model_would_inject() {
    // an "active" environment: the force follows the tool outwards (a model stamped fresh every
    // tick whose penetration grows as the tool leaves) — the observer must keep E ≥ 0
    let mut h = HapticCore::new(HapticConfig {
        max_damping: 1e4,
        ..Default::default()
    });
    let mut min_e = 0.0f64;
    for i in 1..400u64 {
        let now = i * MS;
        let z = 0.00002 * i as f64; // moving up, away
        h.offer_pose(&pose(i, z));
        let mut m = plane_model(i, now, 0.002 + z, 100.0, 1.0);
        m.position = [0.0, 0.0, z];
        h.offer_model(&m, now);
        h.tick(now);
        min_e = min_e.min(h.observed_energy());
    }
    assert!(h.counters.passivity_ticks > 0, "the controller acted");
    assert!(min_e >= -1e-9, "energy stays non-negative ({min_e})");
}

#[test]
fn bad_input_is_rejected_counted_and_the_output_stays_safe() {
    let cfg = HapticConfig::default();
    let mut h = HapticCore::new(cfg);
    h.offer_pose(&pose(1, 0.0));
    h.offer_model(&plane_model(1, 0, 0.001, 100.0, 1.0), 0);
    let mut bad = pose(2, 0.0);
    for (i, p) in [
        [f64::NAN, 0.0, 0.0],
        [0.0, f64::INFINITY, 0.0],
        [1e9, 0.0, 0.0],
    ]
    .iter()
    .enumerate()
    {
        bad.position = *p;
        bad.seq = 10 + i as u64;
        assert!(!h.offer_pose(&bad));
    }
    let mut q = pose(20, 0.0);
    q.orientation = [0.0, 0.0, 0.0, 0.0];
    assert!(!h.offer_pose(&q));
    assert_eq!(h.counters.bad_poses, 4);
    // corrupt models
    let mut m = plane_model(2, MS, 0.001, 100.0, 1.0);
    m.stiffness[0] = f64::NAN;
    assert!(!h.offer_model(&m, MS));
    let mut m = plane_model(3, MS, 0.001, 100.0, 1.0);
    m.n_contacts = 9999;
    assert!(!h.offer_model(&m, MS));
    let mut m = plane_model(4, MS, 0.001, 100.0, 1.0);
    m.contacts[0].stiffness = 1e300; // absurd: the force would be huge
    m.wrench[2] = 1e300;
    assert!(!h.offer_model(&m, MS));
    assert_eq!(h.counters.bad_models, 3);
    // an absurdly stiff but valid model: output within the device limits, finite
    let m = plane_model(5, 2 * MS, 0.01, 1e4, 1.0);
    assert!(h.offer_model(&m, 2 * MS));
    for i in 3..100 {
        let w = h.tick(i * MS);
        let f = (w.force[0].powi(2) + w.force[1].powi(2) + w.force[2].powi(2)).sqrt();
        assert!(w.force.iter().all(|c| c.is_finite()) && f <= cfg.device.max_force + 1e-12);
    }
    assert!(h.counters.limited_ticks > 0);
}

/// The fem stepped at 1 kHz is the ground truth of a slow press; the coupled run sees its contact
/// model only every 25 ms (40 Hz) and the haptic core extrapolates in between at 1 kHz. The same fem
/// run feeds both, so the difference is the extrapolation alone.
#[test]
fn extrapolation_beats_zero_order_hold_on_a_slow_press() {
    use incise_fem::tissue::Tissue;
    use incise_fem::tool::{Pose, Tool};
    use nalgebra::Vector3;
    let mut scene = incise_fem::Scene::load("sphere").unwrap();
    scene.solver.dt = 0.001;
    scene.solver.gravity = Vector3::zeros();
    scene.solver.rayleigh_mass = 20.0;
    let mut fem = Tissue::new(
        scene.simulation(&mut |_, _| {}).unwrap(),
        Tool::sphere(0.01, 0.0, 1e7),
    );
    // press the ball probe into the top of the sphere phantom (top at z = 0.08) at 1 cm/s
    let top = 0.08;
    let path = |t: f64| Pose::at(Vector3::new(0.04, 0.04, top + 0.0102 - 0.01 * t));
    let n = 600;
    let modes = [Extrapolation::Model, Extrapolation::Hold];
    let mut cores: Vec<HapticCore> = modes
        .iter()
        .map(|&m| {
            let cfg = HapticConfig {
                extrapolation: m,
                passivity: false,
                stale_after: 1.0,
                ..HapticConfig::default()
            };
            HapticCore::new(HapticConfig {
                device: incise_haptic::DeviceProfile {
                    max_force: 100.0,
                    max_force_rate: 1e6,
                    ..cfg.device
                },
                ..cfg
            })
        })
        .collect();
    let (mut err2, mut ref2) = ([0.0; 2], 0.0);
    for i in 1..=n {
        let now = i as u64 * MS;
        let pose = path(i as f64 * 1e-3);
        fem.step(pose).unwrap();
        let truth = fem.model().wrench[2];
        let msg = fem.model().to_msg(i as u64, now, 0, fem.sim.steps);
        for (k, core) in cores.iter_mut().enumerate() {
            if i % 25 == 1 {
                core.offer_model(&msg, now);
            }
            let p = pose.position;
            core.offer_pose(&ToolPose {
                seq: i as u64,
                stamp_ns: now,
                position: [p.x, p.y, p.z],
                ..Default::default()
            });
            let f = core.tick(now).force[2];
            if i > 100 {
                err2[k] += (f - truth).powi(2);
            }
        }
        if i > 100 {
            ref2 += truth * truth;
        }
    }
    let errors = [(err2[0] / ref2).sqrt(), (err2[1] / ref2).sqrt()];
    eprintln!("relative RMS force error vs the model at 1 kHz: extrapolation {:.4}, zero-order hold {:.4}", errors[0], errors[1]);
    assert!(
        errors[0] < 0.5 * errors[1],
        "extrapolation must clearly beat the hold"
    );
    assert!(
        errors[0] < 0.03,
        "stated bound: within 3 % RMS of the 1 kHz ground truth"
    );
}

/// Cut-through: a blade slices a bar; the fem's own contact force drops abruptly when the bar
/// separates, the haptic output may change by at most the rate limit per ms.
#[test]
fn force_stays_continuous_through_a_cut() {
    use incise_fem::grid::{BranchedGrid, Material, Materials};
    use incise_fem::tissue::Tissue;
    use incise_fem::tool::{Pose, Tool};
    use incise_fem::{phantom, Frame, Simulation, SolverParams};
    use nalgebra::Vector3;
    let vol = phantom::build("box", [32, 8, 8], [0.0025; 3]).unwrap();
    let m = Materials::uniform(Material {
        name: "gel".into(),
        young_modulus: 1e6,
        poisson_ratio: 0.3,
        density: 1000.0,
    });
    let grid = BranchedGrid::build(&vol, 1, &m, &mut |_, _| {});
    let fixed = (0..grid.nodes())
        .map(|i| grid.node_rest(i).x < 1e-9)
        .collect();
    let params = SolverParams {
        dt: 0.001,
        gravity: Vector3::zeros(),
        rayleigh_mass: 2.0,
        ..Default::default()
    };
    let mut fem = Tissue::new(
        Simulation::new(grid, Frame::identity(), params, fixed),
        Tool::blade(0.04, 0.03, 0.006, 0.002, 2e7),
    );
    fem.compliance_every = 5;
    let cfg = HapticConfig::default();
    let mut core = HapticCore::new(cfg);
    let (mut raw_jump, mut out_jump) = (0.0f64, 0.0f64);
    let (mut last_raw, mut last_out) = (0.0, 0.0);
    let mut cut = 0;
    for i in 1..=1400u64 {
        let now = i * MS;
        let z = 0.02 + 0.0151 - 0.05 * i as f64 * 1e-3; // 5 cm/s down through the bar
        let pose = Pose::at(Vector3::new(0.0501, 0.01, z));
        fem.step(pose).unwrap();
        core.offer_model(&fem.model().to_msg(i, now, 0, fem.sim.steps), now);
        core.offer_pose(&ToolPose {
            seq: i,
            stamp_ns: now,
            position: [0.0501, 0.01, z],
            ..Default::default()
        });
        let out = core.tick(now).force[2];
        let raw = fem.model().wrench[2];
        raw_jump = raw_jump.max((raw - last_raw).abs());
        out_jump = out_jump.max((out - last_out).abs());
        last_raw = raw;
        last_out = out;
        // severed faces (the default `separate` mode) or removed voxels
        cut = fem.removed_voxels + fem.severed_faces;
    }
    eprintln!("cut {cut} (faces severed + voxels removed); largest change per ms: fem contact force {raw_jump:.3} N, haptic output {out_jump:.3} N");
    assert!(cut > 0, "the blade cut");
    assert!(
        out_jump <= cfg.device.max_force_rate * 1e-3 + 1e-12,
        "output step {out_jump} N in 1 ms"
    );
}

/// The device watchdog's fade-in: a device whose poses stopped (its force faded out) and came
/// back gets the force back over the blend time, from zero — not a step taken at the force-rate
/// limit (0.5 N per tick here, against 0.15 N per tick of a 20 ms blend).
#[test]
fn after_a_device_silence_the_force_fades_back_in() {
    let cfg = HapticConfig {
        passivity: false,
        pose_stale_after: 0.02,
        blend: 0.020,
        ..Default::default()
    };
    let mut h = HapticCore::new(cfg);
    let full = 4.0 * 150.0 * 0.005;
    let tick = |h: &mut HapticCore, i: u64, with_pose: bool| {
        if with_pose {
            h.offer_pose(&pose(i, 0.0));
        }
        // the fem is alive throughout: a fresh model every tick
        h.offer_model(&plane_model(i, i * MS, 0.005, 150.0, 1.0), i * MS);
        h.tick(i * MS)
    };
    let mut last = 0.0;
    for i in 1..=100u64 {
        last = tick(&mut h, i, true).force[2];
    }
    assert!((last - full).abs() < 1e-9, "pressing: {last} N");
    // the device goes quiet for 60 ms: the force fades out (20 ms + the 10 ms fade)
    for i in 101..=160u64 {
        let w = tick(&mut h, i, false);
        last = w.force[2];
    }
    assert_eq!(last, 0.0, "silent: faded out");
    let blend_ms = 20;
    let forces: Vec<f64> = (161..=160 + 2 * blend_ms)
        .map(|i| tick(&mut h, i, true).force[2])
        .collect();
    for (k, f) in forces.iter().enumerate().take(blend_ms as usize) {
        let expect = full * k as f64 / blend_ms as f64;
        assert!(
            (f - expect).abs() < 0.02 * full,
            "tick {k}: {f} N, expected {expect} N (over the blend, not a step): {forces:?}"
        );
    }
    assert!((forces.last().unwrap() - full).abs() < 1e-9, "{forces:?}");
}

/// Issue 17: a tick whose pose is late evaluates the model where the device has moved on to
/// (`pose_prediction`), not where it was: on a press at 5 cm/s with every fourth pose lost, the
/// force of those ticks against a core that got every pose, predicted vs held; and the
/// prediction is bounded, so a device that falls silent is not driven on through the tissue.
#[test]
fn a_late_pose_is_predicted_not_held() {
    let config = |pose_prediction: f64| HapticConfig {
        passivity: false,
        stale_after: 1e9,
        pose_prediction,
        ..Default::default()
    };
    let (mut truth, mut held, mut predicted) = (
        HapticCore::new(config(0.0)),
        HapticCore::new(config(0.0)),
        HapticCore::new(config(0.002)),
    );
    for h in [&mut truth, &mut held, &mut predicted] {
        h.offer_model(&plane_model(1, 0, 0.001, 300.0, 0.5), 0);
    }
    let z = |k: u64| -0.05 * k as f64 * 1e-3; // 5 cm/s down
    let (mut e_held, mut e_pred, mut n) = (0.0f64, 0.0f64, 0);
    for k in 1..200u64 {
        let p = pose(k, z(k));
        truth.offer_pose(&p);
        let lost = k % 4 == 0;
        if !lost {
            held.offer_pose(&p);
            predicted.offer_pose(&p);
        }
        // each tick 20 µs after the pose's stamp
        let now = k * MS + 20_000;
        let (t, h, q) = (
            truth.tick(now).force[2],
            held.tick(now).force[2],
            predicted.tick(now).force[2],
        );
        if lost && k > 8 {
            e_held = e_held.max((h - t).abs());
            e_pred = e_pred.max((q - t).abs());
            n += 1;
        } else if !lost {
            assert!(
                (q - h).abs() < 1e-12,
                "an on-time pose is not predicted ({q} vs {h})"
            );
        }
    }
    assert!(n > 40);
    eprintln!("late ticks: worst force error held {e_held:.2e} N, predicted {e_pred:.2e} N");
    assert!(e_held > 1e-3, "the press moves the force: {e_held}");
    assert!(
        e_pred < 0.05 * e_held,
        "predicted {e_pred} vs held {e_held}"
    );

    // the device falls silent: the prediction stops 2 ms on
    let last = pose(200, z(200));
    predicted.offer_pose(&last);
    let f2 = predicted.tick(200 * MS + 2 * MS).force[2];
    let f50 = predicted.tick(200 * MS + 50 * MS).force[2];
    assert!(
        (f50 - f2).abs() < 1e-9,
        "bounded: 2 ms {f2} N, 50 ms {f50} N"
    );
}
