//! The real-time side of the loop: absolute-deadline sleeping with a short final spin, and
//! SCHED_FIFO / mlockall / CPU affinity when the process may have them.

use incise_msgs::shm::monotonic_ns;

/// What to ask of the OS.
#[derive(Clone, Copy, Debug)]
pub struct RtSetup {
    /// SCHED_FIFO priority (1–99), if any.
    pub fifo_priority: Option<i32>,
    /// Pin to this CPU, if any.
    pub cpu: Option<usize>,
    pub lock_memory: bool,
}

/// Apply what is permitted; returns one warning per thing that was refused (to log once).
pub fn apply(setup: &RtSetup) -> Vec<String> {
    let mut warnings = Vec::new();
    if setup.lock_memory {
        // SAFETY: mlockall has no memory-safety preconditions.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
            warnings.push(format!(
                "mlockall refused ({}); page faults may delay the loop",
                std::io::Error::last_os_error()
            ));
        }
    }
    if let Some(cpu) = setup.cpu {
        if let Err(w) = pin(&[cpu]) {
            warnings.push(w);
        }
    }
    if let Some(prio) = setup.fifo_priority {
        let param = libc::sched_param {
            sched_priority: prio,
        };
        // SAFETY: param is a valid sched_param for the calling thread.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
            warnings.push(format!(
                "SCHED_FIFO {prio} refused ({}); running at normal priority",
                std::io::Error::last_os_error()
            ));
        }
    }
    warnings
}

/// Give the calling thread, and the threads it starts from now on, this nice value (−20 … 19:
/// a larger share of a contended CPU under the normal scheduler, for a node on the haptic path
/// that must not run at SCHED_FIFO — the bridge, whose DDS threads would starve the driver's).
/// The error says what was refused (a negative value needs CAP_SYS_NICE).
pub fn set_nice(nice: i32) -> Result<(), String> {
    // SAFETY: setpriority has no memory-safety preconditions; on Linux PRIO_PROCESS with 0 is
    // the calling thread, which the threads it creates later inherit.
    if unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) } != 0 {
        return Err(format!(
            "nice {nice} refused ({}); running at the normal weight",
            std::io::Error::last_os_error()
        ));
    }
    Ok(())
}

/// Keep the calling thread, and the threads it starts from now on, on `cpus` (what keeps the
/// fem off the haptic loop's core). The error says what was refused.
pub fn pin(cpus: &[usize]) -> Result<(), String> {
    let most = 8 * std::mem::size_of::<libc::cpu_set_t>();
    if let Some(c) = cpus.iter().find(|&&c| c >= most) {
        return Err(format!(
            "CPU {c} is beyond the {most} an affinity set holds"
        ));
    }
    // SAFETY: a zeroed cpu_set_t is valid; CPU_SET writes inside it (each CPU < its size).
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus {
            libc::CPU_SET(c, &mut set);
        }
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(format!(
                "CPU affinity to {} refused ({})",
                cpu_list(cpus),
                std::io::Error::last_os_error()
            ));
        }
    }
    Ok(())
}

/// The CPUs the calling thread may run on.
pub fn allowed_cpus() -> Vec<usize> {
    // SAFETY: a zeroed cpu_set_t is valid; sched_getaffinity fills it; CPU_ISSET reads inside.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Vec::new();
        }
        (0..8 * std::mem::size_of::<libc::cpu_set_t>())
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect()
    }
}

/// A CPU list as the kernel writes one (`0,2-3`).
pub fn cpu_list(cpus: &[usize]) -> String {
    let mut v = cpus.to_vec();
    v.sort_unstable();
    v.dedup();
    let mut out: Vec<String> = Vec::new();
    let mut i = 0;
    while i < v.len() {
        let mut j = i;
        while j + 1 < v.len() && v[j + 1] == v[j] + 1 {
            j += 1;
        }
        out.push(if j > i {
            format!("{}-{}", v[i], v[j])
        } else {
            v[i].to_string()
        });
        i = j + 1;
    }
    out.join(",")
}

/// Parse a CPU list (`1`, `1-3`, `0,2-3`: the kernel's `Cpus_allowed_list` form).
pub fn parse_cpu_list(s: &str) -> Result<Vec<usize>, String> {
    let mut cpus = Vec::new();
    for part in s.split(',') {
        let bad = || {
            format!("`{part}` in `{s}` is not a CPU or a range A-B (a list like 1 or 1-3 or 0,2-3)")
        };
        let part = part.trim();
        let (a, b) = match part.split_once('-') {
            Some((a, b)) => (a.trim(), b.trim()),
            None => (part, part),
        };
        let (a, b): (usize, usize) = (a.parse().map_err(|_| bad())?, b.parse().map_err(|_| bad())?);
        if a > b {
            return Err(bad());
        }
        if b >= 8 * std::mem::size_of::<libc::cpu_set_t>() {
            return Err(format!(
                "CPU {b} in `{s}` is beyond what an affinity set holds"
            ));
        }
        cpus.extend(a..=b);
    }
    cpus.sort_unstable();
    cpus.dedup();
    Ok(cpus)
}

/// The largest value in each fixed window of time: the loop's jitter over time, for plots.
/// Preallocated: recording never allocates; windows beyond the capacity are not kept.
pub struct WindowMax {
    pub window_ns: u64,
    start_ns: u64,
    current: u64,
    /// One maximum per window, from the first recorded value on (windows with no value: 0).
    pub values: Vec<u64>,
}

impl WindowMax {
    pub fn new(window_ns: u64, capacity: usize) -> Self {
        Self {
            window_ns: window_ns.max(1),
            start_ns: 0,
            current: 0,
            values: Vec::with_capacity(capacity),
        }
    }

    pub fn record(&mut self, now_ns: u64, value: u64) {
        if self.start_ns == 0 {
            self.start_ns = now_ns;
        }
        while now_ns >= self.start_ns + self.window_ns {
            if self.values.len() < self.values.capacity() {
                self.values.push(self.current);
            }
            self.current = 0;
            self.start_ns += self.window_ns;
        }
        self.current = self.current.max(value);
    }

    /// The closed windows and the one in progress.
    pub fn all(&self) -> impl Iterator<Item = u64> + '_ {
        let open = (self.start_ns != 0).then_some(self.current);
        self.values.iter().copied().chain(open)
    }
}

/// The first multiple of `period_ns` of CLOCK_MONOTONIC after now: where a ticker's deadlines
/// begin.
fn next_multiple(period_ns: u64) -> u64 {
    (monotonic_ns() / period_ns + 1) * period_ns
}

/// Periodic wake-ups at absolute deadlines: sleep until `spin` before the deadline, then spin.
pub struct Ticker {
    pub period_ns: u64,
    pub spin_ns: u64,
    next_ns: u64,
    /// Deadlines skipped because a tick ran later than a whole period.
    pub missed: u64,
    /// How late the last sleep woke past its wake-up time, ns (what cyclictest measures);
    /// `None` when the last wait did not sleep (the tick ran into the spin window).
    pub last_sleep_late_ns: Option<u64>,
    /// The longest gap between two clock reads in the last final spin, ns: time the machine took
    /// from this thread while it was running (interrupts, a hypervisor) — latency no loop can
    /// avoid.
    pub last_spin_gap_ns: u64,
}

impl Ticker {
    /// Deadlines fall on multiples of the period of CLOCK_MONOTONIC, so loops of the same period in
    /// different processes (device and haptic loop) tick in phase.
    pub fn new(period_ns: u64, spin_ns: u64) -> Self {
        // a zero period would divide by zero below and spin without end
        let period_ns = period_ns.max(1);
        Self {
            period_ns,
            spin_ns,
            next_ns: next_multiple(period_ns),
            missed: 0,
            last_sleep_late_ns: None,
            last_spin_gap_ns: 0,
        }
    }

    /// Start the deadlines again from now (the next multiple of the period), as [`Ticker::new`]
    /// does: for a loop whose set-up ran between the two, so that the periods that passed before
    /// its first wait are not counted as deadlines it missed.
    pub fn restart(&mut self) {
        self.next_ns = next_multiple(self.period_ns);
    }

    /// The deadline the next `wait` returns for.
    pub fn next_deadline(&self) -> u64 {
        self.next_ns
    }

    /// The deadline the last `wait` returned for.
    pub fn last_deadline(&self) -> u64 {
        self.next_ns - self.period_ns
    }

    /// Move the deadlines after the current one by `delta_ns` (a phase correction; the period
    /// stays). The next deadline never moves before the last one.
    pub fn shift(&mut self, delta_ns: i64) {
        let floor = self.last_deadline() + 1;
        self.next_ns = (self.next_ns as i64 + delta_ns).max(floor as i64) as u64;
    }

    /// The next deadline met before it came (a loop that has done the period's work and need
    /// not wake on it): the deadlines go on from it, none missed.
    pub fn met(&mut self) {
        self.next_ns += self.period_ns;
        self.last_sleep_late_ns = None;
        self.last_spin_gap_ns = 0;
    }

    /// Wait for the next deadline. Returns (now, wake-up latency past the deadline), ns.
    pub fn wait(&mut self) -> (u64, u64) {
        self.wait_warm(|| {})
    }

    /// [`Ticker::wait`], calling `warm` over and over during the final spin: after a sleep the
    /// shared-memory path is cold (caches, TLB — on a virtual machine a first publish costs
    /// ~7 µs, a warm one ~0.2 µs), so touching it just before the deadline takes that cost off
    /// the pose → force path. `warm` must not allocate or block.
    pub fn wait_warm(&mut self, mut warm: impl FnMut()) -> (u64, u64) {
        let deadline = self.next_ns;
        let sleep_to = deadline.saturating_sub(self.spin_ns);
        self.last_sleep_late_ns = None;
        if monotonic_ns() < sleep_to {
            let ts = libc::timespec {
                tv_sec: (sleep_to / 1_000_000_000) as libc::time_t,
                tv_nsec: (sleep_to % 1_000_000_000) as libc::c_long,
            };
            // SAFETY: ts is a valid absolute CLOCK_MONOTONIC time; a null remainder is allowed.
            unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &ts,
                    std::ptr::null_mut(),
                )
            };
            self.last_sleep_late_ns = Some(monotonic_ns().saturating_sub(sleep_to));
        }
        let mut now = monotonic_ns();
        let mut gap = 0;
        while now < deadline {
            warm();
            std::hint::spin_loop();
            let t = monotonic_ns();
            gap = gap.max(t - now);
            now = t;
        }
        self.last_spin_gap_ns = gap;
        self.next_ns += self.period_ns;
        // a late tick computes with the real elapsed time; deadlines it overran are skipped
        while self.next_ns <= now {
            self.next_ns += self.period_ns;
            self.missed += 1;
        }
        (now, now - deadline)
    }
}

#[cfg(test)]
mod tests {
    use super::{Ticker, WindowMax};

    /// Periods that passed between the ticker's making and the loop's first wait are deadlines
    /// missed only if nothing says the loop began later: `restart` does.
    #[test]
    fn a_restarted_ticker_counts_no_deadline_from_before_it() {
        let (mut kept, mut restarted) = (Ticker::new(1_000_000, 0), Ticker::new(1_000_000, 0));
        std::thread::sleep(std::time::Duration::from_millis(5));
        kept.wait();
        restarted.restart();
        restarted.wait();
        // the 5 ms sleep passed at least 4 whole deadlines (a later wake-up only adds)
        assert!(kept.missed >= 4, "{}", kept.missed);
        assert_eq!(restarted.missed, 0);
    }

    #[test]
    fn window_max_keeps_each_windows_maximum_and_never_grows() {
        let mut w = WindowMax::new(100, 3);
        // window 1: 1000..1100, window 2 empty (a stall), window 3: 1200..1300, then 1300..
        for (t, v) in [(1000, 5), (1050, 9), (1099, 2), (1250, 4), (1310, 7)] {
            w.record(t, v);
        }
        assert_eq!(w.values, vec![9, 0, 4]);
        assert_eq!(w.all().collect::<Vec<_>>(), vec![9, 0, 4, 7]);
        // past the capacity nothing is pushed (the loop must not allocate)
        w.record(5000, 1);
        assert_eq!(w.values.len(), 3);
        assert_eq!(w.values.capacity(), 3);
    }
}

#[cfg(test)]
mod cpu_tests {
    use super::*;

    /// The nice value is the calling thread's and the threads it starts later inherit it (what
    /// the bridge relies on for its DDS threads); the rest of the process keeps its own. 5, not
    /// a negative value: raising it needs no privilege.
    #[test]
    fn a_nice_value_is_the_threads_and_passes_to_the_threads_it_starts() {
        // SAFETY (each): getpriority reads the calling thread's nice value (errno is not
        // needed: the values compared are in range)
        let mine = unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) };
        let (set, child) = std::thread::spawn(|| {
            set_nice(5).unwrap();
            let set = unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) };
            let child = std::thread::spawn(|| unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) })
                .join()
                .unwrap();
            (set, child)
        })
        .join()
        .unwrap();
        assert_eq!((set, child), (5, 5));
        assert_eq!(unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) }, mine);
    }

    #[test]
    fn cpu_lists_parse_and_print_as_the_kernel_writes_them() {
        assert_eq!(parse_cpu_list("1").unwrap(), vec![1]);
        assert_eq!(parse_cpu_list("0,2-3").unwrap(), vec![0, 2, 3]);
        assert_eq!(parse_cpu_list("3-3, 1").unwrap(), vec![1, 3]);
        assert_eq!(cpu_list(&[3, 0, 2, 1, 5]), "0-3,5");
        assert_eq!(cpu_list(&[4]), "4");
        for bad in ["", "a", "1-", "3-1", "1,,2", "-2"] {
            let e = parse_cpu_list(bad).unwrap_err();
            assert!(e.contains(&format!("`{bad}`")), "{bad}: {e}");
        }
        assert!(parse_cpu_list("100000").unwrap_err().contains("beyond"));
        assert!(pin(&[100000]).unwrap_err().contains("beyond"));
    }
}
