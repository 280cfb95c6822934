//! Spawn the nodes of a graph as processes of the one `incise` binary, watch them, restart the
//! ones that should be, stop them in order (recorders last, so that they hold everything the
//! others sent). A node never outlives its supervisor: each is asked to die with the thread
//! that started it (`PR_SET_PDEATHSIG`), and dropping the supervisor kills what still runs.

use crate::graph::{NodeKind, NodeSpec};
use crate::LaunchError;
use std::ffi::OsString;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// How nodes are started: which binary, with what environment, wrapped in what.
#[derive(Clone, Debug)]
pub struct Launcher {
    exe: PathBuf,
    env: Vec<(OsString, OsString)>,
    /// A command the node runs under (`ip netns exec NS`).
    wrapper: Vec<OsString>,
    quiet: bool,
    /// How long a node has to end after SIGTERM before it is killed.
    pub grace: Duration,
}

impl Launcher {
    /// Nodes of the binary at `exe`.
    pub fn new(exe: impl Into<PathBuf>) -> Self {
        Self {
            exe: exe.into(),
            env: Vec::new(),
            wrapper: Vec::new(),
            quiet: false,
            grace: Duration::from_secs(20),
        }
    }

    /// Nodes of this very binary (`incise run`, the benches).
    pub fn this_binary() -> Result<Self, LaunchError> {
        Ok(Self::new(
            std::env::current_exe().map_err(LaunchError::Exe)?,
        ))
    }

    /// Every node gets this environment variable (a bus domain, `ROS_DOMAIN_ID`).
    pub fn env(mut self, key: impl Into<OsString>, value: impl Into<OsString>) -> Self {
        self.env.push((key.into(), value.into()));
        self
    }

    /// Every node runs under this command (e.g. `["ip", "netns", "exec", "ns"]`).
    pub fn wrapped_in(mut self, wrapper: &[&str]) -> Self {
        self.wrapper = wrapper.iter().map(OsString::from).collect();
        self
    }

    /// Standard output discarded and logs at errors only (unless `RUST_LOG` says otherwise):
    /// the benches' loads make nodes warn as they should.
    pub fn quiet(mut self) -> Self {
        self.quiet = true;
        self
    }

    pub fn exe(&self) -> &Path {
        &self.exe
    }

    fn command(&self, argv: &[String]) -> Command {
        let mut c = match self.wrapper.split_first() {
            None => Command::new(&self.exe),
            Some((w, rest)) => {
                let mut c = Command::new(w);
                c.args(rest).arg(&self.exe);
                c
            }
        };
        c.args(argv).envs(self.env.iter().map(|(k, v)| (k, v)));
        if self.quiet {
            if std::env::var_os("RUST_LOG").is_none() {
                c.env("RUST_LOG", "error");
            }
            c.stdin(Stdio::null()).stdout(Stdio::null());
        }
        // SAFETY: prctl is async-signal-safe and touches only the new process.
        unsafe {
            c.pre_exec(|| {
                // the node dies with the thread that started it, even if that is killed
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
        c
    }

    /// Start `argv` (a subcommand and its arguments) as a process.
    pub fn spawn(&self, argv: &[String]) -> Result<Child, LaunchError> {
        self.command(argv)
            .spawn()
            .map_err(|source| LaunchError::Spawn {
                what: format!("incise {}", argv.join(" ")),
                source,
            })
    }
}

/// A node the supervisor started.
pub struct Running {
    pub name: String,
    /// What it runs: the subcommand and its arguments.
    pub argv: Vec<String>,
    pub kind: Option<NodeKind>,
    pub restart: bool,
    pub restarts: u32,
    pub child: Child,
    /// How it ended, if it did and was not (or no longer) restarted.
    pub ended: Option<ExitStatus>,
    /// Dead, to be started again at this time (the backoff), and how it died.
    waiting: Option<(Instant, ExitStatus)>,
    /// When it was last restarted: the ones within the policy's window count towards giving up.
    recent: std::collections::VecDeque<Instant>,
    /// It kept dying: the supervisor gave up on it.
    pub gave_up: bool,
}

/// How a node that should come back is restarted: after a delay that doubles with each
/// restart in the window (from `first` up to `max`), and not after `limit` restarts within it.
#[derive(Clone, Copy, Debug)]
pub struct RestartPolicy {
    pub first: Duration,
    pub max: Duration,
    pub limit: usize,
    pub window: Duration,
}

impl Default for RestartPolicy {
    /// 0.1 s, 0.2 s, … up to 5 s; given up after 5 restarts within a minute.
    fn default() -> Self {
        Self {
            first: Duration::from_millis(100),
            max: Duration::from_secs(5),
            limit: 5,
            window: Duration::from_secs(60),
        }
    }
}

/// A node that ended while supervised.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Death {
    pub node: String,
    pub status: String,
    /// It will be started again (after the backoff).
    pub restarted: bool,
    /// It died too often within the policy's window: not started again.
    pub gave_up: bool,
}

/// How a node ended when the supervisor stopped it.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Exit {
    pub node: String,
    /// Its exit code (none: a signal ended it).
    pub status: Option<i32>,
    /// It did not end within the grace period of SIGTERM and was killed.
    pub killed: bool,
}

/// The running nodes of one graph.
pub struct Supervisor {
    launcher: Launcher,
    pub nodes: Vec<Running>,
    pub policy: RestartPolicy,
}

impl Supervisor {
    pub fn new(launcher: Launcher) -> Self {
        Self {
            launcher,
            nodes: Vec::new(),
            policy: RestartPolicy::default(),
        }
    }

    pub fn launcher(&self) -> &Launcher {
        &self.launcher
    }

    /// Start a graph's node; its index.
    pub fn start(&mut self, name: &str, spec: &NodeSpec) -> Result<usize, LaunchError> {
        let mut argv = vec![spec.kind.name().to_string()];
        argv.extend(spec.argv().map_err(|(key, why)| LaunchError::Spawn {
            what: format!("{name}: option `{key}`"),
            source: std::io::Error::new(std::io::ErrorKind::InvalidInput, why),
        })?);
        self.start_command(name, Some(spec.kind), argv, spec.restart)
    }

    /// Start `incise <argv>` (not restarted); its index.
    pub fn start_argv(&mut self, argv: &[&str]) -> Result<usize, LaunchError> {
        let argv: Vec<String> = argv.iter().map(|s| s.to_string()).collect();
        let name = argv.first().cloned().unwrap_or_default();
        self.start_command(&name, None, argv, false)
    }

    /// Start the binary with `argv` as node `name` (of `kind`: recorders stop last).
    pub fn start_command(
        &mut self,
        name: &str,
        kind: Option<NodeKind>,
        argv: Vec<String>,
        restart: bool,
    ) -> Result<usize, LaunchError> {
        let child = self.launcher.spawn(&argv)?;
        self.nodes.push(Running {
            name: name.to_string(),
            argv,
            kind,
            restart,
            restarts: 0,
            child,
            ended: None,
            waiting: None,
            recent: std::collections::VecDeque::new(),
            gave_up: false,
        });
        Ok(self.nodes.len() - 1)
    }

    pub fn pid(&self, i: usize) -> u32 {
        self.nodes[i].child.id()
    }

    /// The nodes that ended since the last poll, each reported once; those marked `restart`
    /// are started again after the policy's backoff, until they die too often.
    pub fn poll(&mut self) -> Result<Vec<Death>, LaunchError> {
        let now = Instant::now();
        let policy = self.policy;
        let mut deaths = Vec::new();
        for n in self.nodes.iter_mut().filter(|n| n.ended.is_none()) {
            if let Some((at, _)) = n.waiting {
                if now >= at {
                    n.child = self.launcher.spawn(&n.argv)?;
                    n.waiting = None;
                    n.restarts += 1;
                    n.recent.push_back(now);
                }
                continue;
            }
            let Ok(Some(status)) = n.child.try_wait() else {
                continue;
            };
            while n.recent.front().is_some_and(|t| now - *t > policy.window) {
                n.recent.pop_front();
            }
            let gave_up = n.restart && n.recent.len() >= policy.limit;
            let restarted = n.restart && !gave_up;
            if restarted {
                let delay = policy
                    .first
                    .saturating_mul(1 << n.recent.len().min(16))
                    .min(policy.max);
                n.waiting = Some((now + delay, status));
                tracing::warn!(
                    "node `{}` exited: {status}; restarting in {delay:?}",
                    n.name
                );
            } else {
                n.ended = Some(status);
                n.gave_up = gave_up;
                if gave_up {
                    tracing::error!(
                        "node `{}` exited: {status}, its {} restart(s) within {:?} too: given up",
                        n.name,
                        n.recent.len(),
                        policy.window
                    );
                } else {
                    tracing::warn!("node `{}` exited: {status}", n.name);
                }
            }
            deaths.push(Death {
                node: n.name.clone(),
                status: status.to_string(),
                restarted,
                gave_up,
            });
        }
        Ok(deaths)
    }

    /// The nodes the supervisor gave up on.
    pub fn given_up(&self) -> Vec<&str> {
        self.nodes
            .iter()
            .filter(|n| n.gave_up)
            .map(|n| n.name.as_str())
            .collect()
    }

    /// Whether node `i` still runs.
    pub fn alive(&mut self, i: usize) -> bool {
        let n = &mut self.nodes[i];
        if n.waiting.is_some() {
            return false;
        }
        if n.ended.is_none() {
            if let Ok(Some(s)) = n.child.try_wait() {
                n.ended = Some(s);
            }
        }
        n.ended.is_none()
    }

    /// SIGTERM node `i` (it ends its loop and writes its summary), wait for it, kill it after
    /// the grace period.
    pub fn terminate(&mut self, i: usize) -> Exit {
        signal(&self.nodes[i], libc::SIGTERM);
        let grace = self.launcher.grace;
        finish(&mut self.nodes[i], grace)
    }

    /// Stop every node: all but the recorders first, then the recorders.
    pub fn stop(&mut self) -> Vec<Exit> {
        let grace = self.launcher.grace;
        let mut exits = Vec::new();
        for recorders in [false, true] {
            let group = |n: &Running| (n.kind == Some(NodeKind::Record)) == recorders;
            for n in self.nodes.iter().filter(|n| group(n)) {
                signal(n, libc::SIGTERM);
            }
            for n in self.nodes.iter_mut().filter(|n| group(n)) {
                exits.push(finish(n, grace));
            }
        }
        self.nodes.clear();
        exits
    }
}

fn signal(n: &Running, sig: libc::c_int) {
    // a reaped child's pid may belong to another process by now
    if n.ended.is_none() && n.waiting.is_none() {
        // SAFETY: a signal to our own child, not yet reaped
        unsafe { libc::kill(n.child.id() as i32, sig) };
    }
}

fn finish(n: &mut Running, grace: Duration) -> Exit {
    let (status, killed) = match (n.ended, n.waiting) {
        (Some(s), _) | (None, Some((_, s))) => (Some(s), false),
        (None, None) => wait_or_kill(&mut n.child, grace, &n.name),
    };
    Exit {
        node: n.name.clone(),
        status: status.and_then(|s| s.code()),
        killed,
    }
}

/// Wait for a child told to stop; killed after `grace`. Its status, and whether it was killed.
fn wait_or_kill(c: &mut Child, grace: Duration, name: &str) -> (Option<ExitStatus>, bool) {
    let t = Instant::now();
    loop {
        match c.try_wait() {
            Ok(Some(s)) => return (Some(s), false),
            Ok(None) if t.elapsed() < grace => std::thread::sleep(Duration::from_millis(5)),
            Ok(None) => {
                tracing::warn!("node `{name}` did not end within {grace:?} of SIGTERM: killed");
                let _ = c.kill();
                return (c.wait().ok(), true);
            }
            Err(_) => return (None, false),
        }
    }
}

/// SIGTERM a node started by [`Launcher::spawn`] (not yet waited for) and wait for it to end,
/// killing it after `grace`: its status, and whether it had to be killed.
pub fn terminate(c: &mut Child, grace: Duration) -> (Option<ExitStatus>, bool) {
    if let Ok(Some(s)) = c.try_wait() {
        return (Some(s), false);
    }
    // SAFETY: a signal to our own child, not yet reaped (try_wait just said so)
    unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
    let name = c.id().to_string();
    wait_or_kill(c, grace, &name)
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        for n in &mut self.nodes {
            let _ = n.child.kill();
            let _ = n.child.wait();
        }
    }
}
