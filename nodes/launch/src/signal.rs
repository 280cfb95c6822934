//! SIGINT / SIGTERM as a flag the nodes' loops poll: a node stops between two periods, writes
//! its summary and exits cleanly (what the supervisor's `stop` relies on).

use incise_msgs::shm::monotonic_ns;
use std::sync::atomic::{AtomicBool, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// SIGINT / SIGTERM end the process's loops cleanly (see [`stopped`]).
pub fn install_stop_handler() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

/// A stop was asked for (a signal since [`install_stop_handler`]).
pub fn stopped() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// "Time to stop": a signal came, or `duration` seconds (from now) have passed.
pub fn until(duration: Option<f64>) -> impl Fn() -> bool {
    let end = duration.map(|d| monotonic_ns() + (d * 1e9) as u64);
    move || stopped() || end.is_some_and(|e| monotonic_ns() >= e)
}
