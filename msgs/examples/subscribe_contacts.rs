//! Subscribe to the fem's contact models on the shared-memory bus (`cargo run -p incise-msgs
//! --example subscribe_contacts [seconds]`, beside `incise run`): what a custom haptic loop or
//! logger would read.

use incise_msgs::bus::{drain, Bus};
use incise_msgs::shm::{monotonic_ns, topic};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let secs: f64 = std::env::args().nth(1).map_or(Ok(1.0), |s| s.parse())?;
    let bus = Bus::new("example-subscriber")?;
    let models = bus.subscriber(topic::SIM_CONTACT)?;
    let end = monotonic_ns() + (secs * 1e9) as u64;
    let mut n = 0u64;
    while monotonic_ns() < end {
        drain(&models, |m| {
            n += 1;
            println!(
                "model {} of tool {}: {} contacts, force {:?} N",
                m.seq,
                m.tool_id,
                m.n_contacts,
                &m.wrench[..3]
            );
        });
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    println!("{n} contact models in {secs} s");
    Ok(())
}
