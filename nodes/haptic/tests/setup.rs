//! The haptic node's resolved configuration as a recording keeps it (JSON metadata): it must
//! come back bit for bit, a device watchdog that never fires (infinite) included, and a
//! misspelt key must be refused rather than silently defaulted.

use incise_haptic::{Extrapolation, HapticConfig, HapticSetup};

#[test]
fn a_setup_round_trips_through_json_bit_for_bit() {
    let mut omni = HapticConfig::default();
    omni.device.max_force = 3.3;
    omni.pose_stale_after = 0.05;
    let mut fd = HapticConfig {
        extrapolation: Extrapolation::Hold,
        blend: 1.0 / 3.0,
        ..HapticConfig::default()
    };
    fd.device.max_force = 12.0;
    let setup = HapticSetup {
        base: HapticConfig::default(),
        devices: vec![(0, omni), (7, fd)],
    };
    assert!(setup.base.pose_stale_after.is_infinite());
    let text = serde_json::to_string(&setup).unwrap();
    assert!(text.contains("\"pose_stale_after\":null"), "{text}");
    let back: HapticSetup = serde_json::from_str(&text).unwrap();
    assert_eq!(back, setup);
    assert_eq!(back.for_tool(7).blend.to_bits(), (1.0f64 / 3.0).to_bits());
    assert_eq!(back.for_tool(7).extrapolation, Extrapolation::Hold);
    assert_eq!(back.for_tool(3), setup.base);
    // a key the core does not have is an error, not a default
    let bad = text.replacen("\"blend\"", "\"blnd\"", 1);
    let e = serde_json::from_str::<HapticSetup>(&bad)
        .unwrap_err()
        .to_string();
    assert!(e.contains("blnd"), "{e}");
}
