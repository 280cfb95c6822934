//! The haptic node's whole period — ticker, shared-memory ports, core — never calls the system
//! allocator once warm (iceoryx2 allocates a small block per loan; the RT cache recycles it),
//! and answers each pose with the force of the newest contact model.

use incise_haptic::rt_alloc::{self, RtAlloc};

#[global_allocator]
static A: RtAlloc = RtAlloc;

use incise_haptic::node::{HapticLoop, LoopConfig};
use incise_haptic::HapticConfig;
use incise_msgs::bus::{latest, publish, Bus};
use incise_msgs::shm::{monotonic_ns, service, ContactModel, ContactPoint, ToolPose, ToolWrench};

#[test]
fn a_warm_period_of_the_loop_never_calls_the_system_allocator() {
    let domain = format!("haptic-node-{}", std::process::id());
    let bus = Bus::in_domain("incise-test-haptic-node", &domain).unwrap();
    let poses = bus.publisher::<ToolPose>(service::TOOL_POSE).unwrap();
    let models = bus.publisher::<ContactModel>(service::SIM_CONTACT).unwrap();
    let wrenches = bus.subscriber::<ToolWrench>(service::TOOL_WRENCH).unwrap();
    let mut lp = HapticLoop::new(
        &bus,
        HapticConfig::default(),
        LoopConfig {
            period_ns: 1_000_000,
            spin_ns: 200_000,
            // the pose is published before the tick here, so there is nothing to wait for
            pose_window_ns: 0,
            warmup_ns: 0,
        },
    )
    .unwrap();
    // one contact 1 mm deep under the tool at the origin, 200 N/m: 0.2 N upwards
    let model = |seq: u64| {
        let mut m = ContactModel {
            seq,
            stamp_ns: monotonic_ns(),
            ..Default::default()
        };
        m.set_contacts(&[ContactPoint {
            point: [0.0, 0.0, -0.005],
            normal: [0.0, 0.0, -1.0],
            depth: 0.001,
            stiffness: 200.0,
        }]);
        m.wrench[2] = 0.2;
        m.penalty_stiffness[2 * 6 + 2] = 200.0;
        m.stiffness[2 * 6 + 2] = 200.0;
        m
    };
    let mut total = 0;
    // the cache warms on its first loans
    rt_alloc::enable_for_this_thread();
    let mut last = ToolWrench::default();
    for i in 1..=600u64 {
        publish(
            &poses,
            ToolPose {
                seq: i,
                stamp_ns: monotonic_ns(),
                ..Default::default()
            },
        );
        if i % 25 == 1 {
            publish(&models, model(i));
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
