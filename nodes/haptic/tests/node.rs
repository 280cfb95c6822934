//! The haptic node's whole period — ticker, shared-memory ports, core — never calls the system
//! allocator once warm (iceoryx2 allocates a small block per loan; the RT cache recycles it),
//! and answers each pose with the force of the newest contact model.

use incise_haptic::rt_alloc::{self, RtAlloc};

#[global_allocator]
static A: RtAlloc = RtAlloc;

use incise_haptic::node::{HapticLoop, LoopConfig, PoseWake};
use incise_haptic::HapticConfig;
use incise_msgs::bus::{latest, publish, Bus, Pub};
use incise_msgs::shm::{monotonic_ns, topic, ContactModel, ContactPoint, ToolPose, ToolWrench};

/// The loop's timing in these tests: poses are published before each tick, so there is
/// nothing to wait for.
fn test_loop(bus: &Bus, cfg: HapticConfig) -> HapticLoop {
    loop_waking(bus, cfg, PoseWake::Spin)
}

fn loop_waking(bus: &Bus, cfg: HapticConfig, wake: PoseWake) -> HapticLoop {
    HapticLoop::new(
        bus,
        cfg,
        LoopConfig {
            period_ns: 1_000_000,
            spin_ns: if wake == PoseWake::Spin { 200_000 } else { 0 },
            pose_window_ns: 0,
            wake,
            warmup_ns: 0,
        },
    )
    .unwrap()
}

/// One contact `depth` deep under tool `tool_id` at the origin, stiffness `k`: k·depth upwards.
fn one_contact(tool_id: u32, seq: u64, depth: f64, k: f64) -> ContactModel {
    let mut m = ContactModel {
        seq,
        stamp_ns: monotonic_ns(),
        tool_id,
        ..Default::default()
    };
    m.set_contacts(&[ContactPoint {
        point: [0.0, 0.0, -0.005],
        normal: [0.0, 0.0, -1.0],
        depth,
        stiffness: k,
    }]);
    m.wrench[2] = k * depth;
    m.penalty_stiffness[2 * 6 + 2] = k;
    m.stiffness[2 * 6 + 2] = k;
    m
}

/// A bus in a domain of this test's own, with the device's and the fem's publishers.
fn ports(name: &str) -> (Bus, Pub<ToolPose>, Pub<ContactModel>) {
    let domain = format!("haptic-{name}-{}", std::process::id());
    let bus = Bus::in_domain(&format!("incise-test-haptic-{name}"), &domain).unwrap();
    let poses = bus.publisher(topic::TOOL_POSE).unwrap();
    let models = bus.publisher(topic::SIM_CONTACT).unwrap();
    (bus, poses, models)
}

/// The loop's deadlines begin at its first tick: set-up after the loop is made (ports, devices,
/// a binary's RT setup — here 20 ms of it) is not a run of missed deadlines.
#[test]
fn set_up_before_the_first_tick_misses_no_deadline() {
    let (bus, _poses, _models) = ports("setup");
    let mut lp = test_loop(&bus, HapticConfig::default());
    std::thread::sleep(std::time::Duration::from_millis(20));
    for _ in 0..3 {
        lp.tick();
    }
    // a stall of a whole period inside these 3 ms would count: rare, and not 20 of them
    assert!(
        lp.ticker.missed < 2,
        "{} deadlines missed",
        lp.ticker.missed
    );
}

#[test]
fn a_warm_period_of_the_loop_never_calls_the_system_allocator() {
    warm_periods_allocate_nothing(PoseWake::Spin);
}

/// Blocked on the poses' event instead of spinning: the wait (ppoll, the listener's drain)
/// allocates nothing either.
#[test]
fn a_warm_period_on_pose_events_never_calls_the_system_allocator() {
    warm_periods_allocate_nothing(PoseWake::Event);
}

fn warm_periods_allocate_nothing(wake: PoseWake) {
    let name = format!("node-{wake:?}");
    let (bus, _, models) = ports(&name);
    // the device's poses wake the loop's listener (a plain publisher would not)
    let poses = bus.waking_publisher(topic::TOOL_POSE).unwrap();
    let wrenches = bus.subscriber(topic::TOOL_WRENCH).unwrap();
    let mut lp = loop_waking(&bus, HapticConfig::default(), wake);
    // one contact 1 mm deep under the tool at the origin, 200 N/m: 0.2 N upwards
    let model = |seq: u64| one_contact(0, seq, 0.001, 200.0);
    let mut total = 0;
    // the cache warms on its first loans
    rt_alloc::enable_for_this_thread();
    let mut last = ToolWrench::default();
    for i in 1..=600u64 {
        poses
            .publish(ToolPose {
                seq: i,
                stamp_ns: monotonic_ns(),
                ..Default::default()
            })
            .unwrap();
        if i % 25 == 1 {
            publish(&models, model(i)).unwrap();
        }
        let before = rt_alloc::system_allocations_here();
        last = lp.tick();
        if i > 50 {
            total += rt_alloc::system_allocations_here() - before;
        }
    }
    assert_eq!(
        total, 0,
        "system-allocator calls in 550 warm periods of the loop"
    );
    assert!(
        (last.force[2] - 0.2).abs() < 1e-9,
        "the force of the contact model: {:?}",
        last.force
    );
    assert_eq!(last.pose_seq, 600, "the newest pose answered");
    let seen = latest(&wrenches).expect("the wrench went out over shared memory");
    assert_eq!(seen.seq, last.seq);
    assert_eq!(lp.device(0).unwrap().core.counters.ticks, 600);
    assert!(lp.pose_to_force.len() == 600 && lp.wakeup.len() == 600);
}

/// Two devices on one loop: each gets a force per period with its tool's id, from its own
/// tool's contact model; a device is taken on by its tool's first model, before any pose; a
/// device whose poses stop fades alone.
#[test]
fn the_loop_serves_each_device_from_its_own_model() {
    let (bus, poses, models) = ports("two");
    let wrenches = bus.recording_subscriber(topic::TOOL_WRENCH).unwrap();
    let cfg = HapticConfig {
        pose_stale_after: 0.02,
        passivity: false,
        ..Default::default()
    };
    let mut lp = test_loop(&bus, cfg);
    // tool 5 presses 2 mm into a 300 N/m contact (0.6 N), tool 0 1 mm into a 200 N/m one
    let model = |tool_id: u32, depth: f64, k: f64| one_contact(tool_id, 1, depth, k);
    publish(&models, model(5, 0.002, 300.0)).unwrap();
    lp.tick();
    assert!(lp.device(5).is_some(), "the model took its device on");
    publish(&models, model(0, 0.001, 200.0)).unwrap();
    let mut got: Vec<ToolWrench> = Vec::new();
    for i in 1..=200u64 {
        // the fem's models at ~40 Hz (older than 35 ms they would go stale)
        if i % 20 == 0 {
            publish(&models, model(0, 0.001, 200.0)).unwrap();
            publish(&models, model(5, 0.002, 300.0)).unwrap();
        }
        for id in [0u32, 5] {
            // tool 5's device stops after 100 periods
            if id == 0 || i <= 100 {
                publish(
                    &poses,
                    ToolPose {
                        seq: i,
                        stamp_ns: monotonic_ns(),
                        tool_id: id,
                        ..Default::default()
                    },
                )
                .unwrap();
            }
        }
        lp.tick();
        incise_msgs::bus::drain(&wrenches, |w| got.push(w));
    }
    let of = |id: u32, from: usize, to: usize| -> Vec<ToolWrench> {
        let v: Vec<ToolWrench> = got.iter().filter(|w| w.tool_id == id).copied().collect();
        v[from.min(v.len())..to.min(v.len())].to_vec()
    };
    let (a, b) = (of(0, 80, 100), of(5, 80, 100));
    assert!(
        a.iter().all(|w| (w.force[2] - 0.2).abs() < 1e-9),
        "{:?}",
        a[0].force
    );
    assert!(
        b.iter().all(|w| (w.force[2] - 0.6).abs() < 1e-9),
        "{:?}",
        b[0].force
    );
    // 100 periods later: tool 5's device has been silent for ~100 ms, tool 0 streams on
    let (a, b) = (of(0, 180, 200), of(5, 180, 200));
    assert!(a
        .iter()
        .all(|w| (w.force[2] - 0.2).abs() < 1e-9 && w.flags == 0));
    assert!(
        b.iter()
            .all(|w| w.force[2] == 0.0
                && w.flags & incise_msgs::shm::wrench_flags::DEVICE_SILENT != 0)
    );
    assert_eq!(lp.devices.len(), 2);
}

/// A device on its own thread and bus in `domain`: 400 poses on a waking publisher, each
/// `jitter(seq)` ns after its 1 ms deadline (shifted by `shift_ns`) — slept, not spun: the tests
/// beside it keep their CPU.
fn waking_device(
    domain: String,
    shift_ns: i64,
    jitter: impl Fn(u64) -> u64 + Send + 'static,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let bus = Bus::in_domain("incise-test-haptic-device", &domain).unwrap();
        let poses = bus.waking_publisher(topic::TOOL_POSE).unwrap();
        let mut t = incise_haptic::rt::Ticker::new(1_000_000, 0);
        t.shift(shift_ns);
        for seq in 1..=400u64 {
            let (woke, _) = t.wait();
            std::thread::sleep(std::time::Duration::from_nanos(
                (woke + jitter(seq)).saturating_sub(monotonic_ns()),
            ));
            let _ = poses.publish(ToolPose {
                seq,
                stamp_ns: monotonic_ns(),
                ..Default::default()
            });
        }
    })
}

/// On events the loop answers each pose when it comes, not at a set time: a device whose poses
/// jitter over 600 µs of each period, as a ROS 2 driver's do (a thread here, with its own bus),
/// gets each force a wake-up after its pose, and the loop's deadlines lock half a period after
/// the arrivals' mean. A loop that looked only at set times (the expected arrival, the deadline)
/// would keep the later half of the poses waiting for hundreds of µs.
#[test]
fn on_pose_events_each_pose_is_answered_when_it_comes() {
    let (bus, _, _) = ports("event-phase");
    let domain = format!("haptic-event-phase-{}", std::process::id());
    let mut lp = loop_waking(&bus, HapticConfig::default(), PoseWake::Event);
    // 300 µs off the loop's (unlocked) deadlines to begin with, then a spread of 0–600 µs, the
    // same every run
    let device = waking_device(domain, 300_000, |seq| (seq * 7919) % 600 * 1000);
    let start = monotonic_ns();
    while !device.is_finished() && monotonic_ns() - start < 5_000_000_000 {
        lp.tick();
    }
    device.join().unwrap();
    let answered = lp.pose_to_force.len();
    assert!(answered >= 360, "{answered} of 400 poses answered");
    let p90 = lp.pose_to_force.value_at_quantile(0.9);
    assert!(p90 < 250_000, "pose → force p90 {p90} ns");
    let phase = lp.device_phase_ns;
    assert!(
        (-800_000.0..=-200_000.0).contains(&phase),
        "the arrivals {:.0} µs from the deadline, not half a period before it",
        phase * 1e-3
    );
}

/// On events, a period whose device has been answered ends then: its deadline (half a period
/// after the arrival) is met without a wake-up on it, so the loop wakes once a period, as
/// cyclictest does, not twice. A punctual device (poses on its own 1 ms deadlines, each slept
/// to): after the phase has locked, nearly every tick returns before the deadline it closed.
#[test]
fn on_pose_events_an_answered_period_ends_before_its_deadline() {
    let (bus, _, _) = ports("event-early");
    let domain = format!("haptic-event-early-{}", std::process::id());
    let mut lp = loop_waking(&bus, HapticConfig::default(), PoseWake::Event);
    let device = waking_device(domain, 0, |_| 0);
    let (mut ticks, mut early) = (0u32, 0u32);
    let start = monotonic_ns();
    while !device.is_finished() && monotonic_ns() - start < 5_000_000_000 {
        lp.tick();
        // the first 100 ms: the phase locking on
        if monotonic_ns() - start > 100_000_000 {
            ticks += 1;
            early += u32::from(monotonic_ns() < lp.ticker.last_deadline());
        }
    }
    device.join().unwrap();
    assert!(ticks >= 250, "{ticks} ticks");
    assert!(
        early as f64 >= 0.8 * ticks as f64,
        "{early} of {ticks} periods ended before their deadline"
    );
    // and each of them was met: the loop ran one period for each of the device's
    assert!(
        lp.ticker.missed < 10,
        "{} deadlines missed",
        lp.ticker.missed
    );
}
