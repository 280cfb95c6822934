//! The iceoryx2 vocabulary every node shares: one [`Bus`] per process (an iceoryx2 node), and
//! publish/subscribe ports on the `incise/` services opened with the same settings everywhere
//! (iceoryx2 refuses to open a service whose settings differ).

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use std::fmt::Debug;

pub type Pub<T> = Publisher<ipc::Service, T, ()>;
pub type Sub<T> = Subscriber<ipc::Service, T, ()>;

/// A service or port that could not be opened, with what and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BusError {
    /// `INCISE_DOMAIN` is not a domain name.
    Domain(String),
    /// Not an iceoryx2 node name.
    NodeName { name: String, why: String },
    /// The iceoryx2 node could not be created.
    Node { name: String, why: String },
    /// A service could not be named, opened or created.
    Service { service: String, why: String },
    /// A publisher or subscriber on a service.
    Port {
        port: &'static str,
        service: String,
        why: String,
    },
}

impl std::fmt::Display for BusError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Domain(d) => write!(
                f,
                "{DOMAIN_VAR}=`{d}`: expected letters, digits, `-` or `_`"
            ),
            Self::NodeName { name, why } => write!(f, "node name `{name}`: {why}"),
            Self::Node { name, why } => write!(f, "iceoryx2 node `{name}`: {why}"),
            Self::Service { service, why } => write!(f, "service `{service}`: {why}"),
            Self::Port { port, service, why } => write!(f, "{port} on `{service}`: {why}"),
        }
    }
}

impl std::error::Error for BusError {}

/// One process's connection to the shared-memory services.
pub struct Bus {
    node: Node<ipc::Service>,
    domain: String,
}

/// The environment variable that separates graphs on one host (like `ROS_DOMAIN_ID`): nodes see
/// only services of their own domain. Unset or empty: the default domain.
pub const DOMAIN_VAR: &str = "INCISE_DOMAIN";

impl Bus {
    /// `name` shows in iceoryx2's node list; the domain comes from `INCISE_DOMAIN`. Stale
    /// resources of killed nodes are cleaned up here.
    pub fn new(name: &str) -> Result<Self, BusError> {
        let domain = std::env::var(DOMAIN_VAR).unwrap_or_default();
        Self::in_domain(name, &domain)
    }

    /// A bus in the named domain (letters, digits, `-` and `_`; empty: the default domain).
    pub fn in_domain(name: &str, domain: &str) -> Result<Self, BusError> {
        if !domain
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(BusError::Domain(domain.to_string()));
        }
        // iceoryx2 would warn on every start that no config file exists: defaults are intended
        set_log_level(LogLevel::Error);
        let node_name = NodeName::new(name).map_err(|e| BusError::NodeName {
            name: name.into(),
            why: format!("{e:?}"),
        })?;
        let node = NodeBuilder::new()
            .name(&node_name)
            // the nodes handle SIGINT/SIGTERM themselves
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| BusError::Node {
                name: name.into(),
                why: format!("{e:?}"),
            })?;
        // processes killed with -9 leave their ports behind: remove them before we open ours
        let _ = Node::<ipc::Service>::list(node.config(), |state| {
            if let NodeState::Dead(dead) = state {
                let _ = dead.try_remove_stale_resources();
            }
            CallbackProgression::Continue
        });
        Ok(Self {
            node,
            domain: domain.to_string(),
        })
    }

    /// The iceoryx2 service name of `service` in this bus's domain.
    pub fn service_name(&self, service: &str) -> String {
        if self.domain.is_empty() {
            service.to_string()
        } else {
            format!("{}/{service}", self.domain)
        }
    }

    /// `service`'s iceoryx2 name in this domain (as text too, for errors), or why it is none.
    fn checked_name(&self, service: &str) -> Result<(String, ServiceName), BusError> {
        let full = self.service_name(service);
        let name = ServiceName::new(&full).map_err(|e| BusError::Service {
            service: full.clone(),
            why: format!("{e:?}"),
        })?;
        Ok((full, name))
    }

    fn service<T: Debug + ZeroCopySend + 'static>(
        &self,
        service: &str,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>,
        BusError,
    > {
        let (_, name) = self.checked_name(service)?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .max_publishers(4)
            .max_subscribers(8)
            .history_size(1)
            .subscriber_max_buffer_size(recording_buffer::<T>())
            .open_or_create()
            .map_err(|e| BusError::Service {
                service: service.to_string(),
                why: format!("{e:?}"),
            })
    }

    /// The event service beside `topic`'s samples (`<topic>/sent`): its publishers notify it
    /// after each sample, so that a reader can block until one is out instead of polling.
    fn sent_event(
        &self,
        service: &str,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, BusError> {
        let (full, name) = self.checked_name(&format!("{service}/sent"))?;
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(4)
            .max_listeners(8)
            .open_or_create()
            .map_err(|e| BusError::Service {
                service: full,
                why: format!("{e:?}"),
            })
    }

    /// A publisher that also wakes `topic`'s [`Bus::sent_listener`]s after each sample: for the
    /// poses, which the haptic loop may wait for blocked (`--pose-wake event`) rather than
    /// spinning. Without a listener a notification costs a look at an empty list.
    pub fn waking_publisher<T: Debug + ZeroCopySend + 'static>(
        &self,
        topic: crate::shm::Topic<T>,
    ) -> Result<WakingPub<T>, BusError> {
        let sent = self
            .sent_event(topic.name)?
            .notifier_builder()
            .create()
            .map_err(sent_port_error("notifier", topic.name))?;
        Ok(WakingPub {
            port: self.publisher(topic)?,
            sent,
        })
    }

    /// Woken each time a [`WakingPub`] has sent a sample on `topic`.
    pub fn sent_listener<T>(&self, topic: crate::shm::Topic<T>) -> Result<SentListener, BusError> {
        let listener = self
            .sent_event(topic.name)?
            .listener_builder()
            .create()
            .map_err(sent_port_error("listener", topic.name))?;
        // SAFETY: the descriptor is only polled, and lives as long as the listener beside it
        let fd = unsafe { listener.file_descriptor().native_handle() };
        Ok(SentListener { listener, fd })
    }

    pub fn publisher<T: Debug + ZeroCopySend + 'static>(
        &self,
        topic: crate::shm::Topic<T>,
    ) -> Result<Pub<T>, BusError> {
        let service = topic.name;
        self.service::<T>(service)?
            .publisher_builder()
            .create()
            .map_err(|e| BusError::Port {
                port: "publisher",
                service: service.to_string(),
                why: format!("{e:?}"),
            })
    }

    /// A subscriber that holds up to [`recording_buffer`] samples (a recorder that drains
    /// every millisecond or so then loses nothing even when the machine stalls it for a while).
    pub fn recording_subscriber<T: Debug + ZeroCopySend + 'static>(
        &self,
        topic: crate::shm::Topic<T>,
    ) -> Result<Sub<T>, BusError> {
        let service = topic.name;
        self.service::<T>(service)?
            .subscriber_builder()
            .buffer_size(recording_buffer::<T>())
            .create()
            .map_err(|e| BusError::Port {
                port: "subscriber",
                service: service.to_string(),
                why: format!("{e:?}"),
            })
    }

    pub fn subscriber<T: Debug + ZeroCopySend + 'static>(
        &self,
        topic: crate::shm::Topic<T>,
    ) -> Result<Sub<T>, BusError> {
        let service = topic.name;
        self.service::<T>(service)?
            .subscriber_builder()
            .buffer_size(16)
            .create()
            .map_err(|e| BusError::Port {
                port: "subscriber",
                service: service.to_string(),
                why: format!("{e:?}"),
            })
    }
}

/// The most samples a subscriber of `T` may hold: ~1 MiB of them, 16 … 1024 (1 s of a 1 kHz
/// stream; a ContactModel at 40 Hz gets ~200, 5 s). Other subscribers ask for 16.
pub fn recording_buffer<T>() -> usize {
    ((1 << 20) / std::mem::size_of::<T>().max(1)).clamp(16, 1024)
}

/// Surface publisher and subscriber: slices of triangles with a header.
pub type SurfacePub =
    Publisher<ipc::Service, [crate::shm::SurfaceTriangle], crate::shm::SurfaceHeader>;
pub type SurfaceSub =
    Subscriber<ipc::Service, [crate::shm::SurfaceTriangle], crate::shm::SurfaceHeader>;

impl Bus {
    fn surface_service(
        &self,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<
            ipc::Service,
            [crate::shm::SurfaceTriangle],
            crate::shm::SurfaceHeader,
        >,
        BusError,
    > {
        let service = &self.service_name(crate::shm::service::SIM_SURFACE);
        let name = ServiceName::new(service).map_err(|e| BusError::Service {
            service: service.to_string(),
            why: format!("{e:?}"),
        })?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<[crate::shm::SurfaceTriangle]>()
            .user_header::<crate::shm::SurfaceHeader>()
            .max_publishers(2)
            .max_subscribers(8)
            .history_size(1)
            .subscriber_max_buffer_size(2)
            .open_or_create()
            .map_err(|e| BusError::Service {
                service: service.to_string(),
                why: format!("{e:?}"),
            })
    }

    /// The surface publisher (its shared memory grows as the surface does).
    pub fn surface_publisher(&self, initial_triangles: usize) -> Result<SurfacePub, BusError> {
        self.surface_service()?
            .publisher_builder()
            .initial_max_slice_len(initial_triangles.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| BusError::Port {
                port: "publisher",
                service: crate::shm::service::SIM_SURFACE.to_string(),
                why: format!("{e:?}"),
            })
    }

    pub fn surface_subscriber(&self) -> Result<SurfaceSub, BusError> {
        self.surface_service()?
            .subscriber_builder()
            .create()
            .map_err(|e| BusError::Port {
                port: "subscriber",
                service: crate::shm::service::SIM_SURFACE.to_string(),
                why: format!("{e:?}"),
            })
    }
}

/// Why a sample did not go out. Small and `Copy`: the 1 kHz loop counts these without
/// allocating; the caller knows the topic and says it when it reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SendError {
    /// No sample to loan: the publisher's samples are all held by slow subscribers.
    Loan,
    /// The sample was written but could not be delivered.
    Deliver,
}

impl std::fmt::Display for SendError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Loan => "no sample to loan (every sample is held by a subscriber)",
            Self::Deliver => "the sample could not be delivered",
        })
    }
}

impl std::error::Error for SendError {}

/// Publish a surface: `n` triangles from `tri(i)`.
pub fn publish_surface(
    p: &SurfacePub,
    header: crate::shm::SurfaceHeader,
    n: usize,
    tri: impl FnMut(usize) -> crate::shm::SurfaceTriangle,
) -> Result<(), SendError> {
    let mut s = p.loan_slice_uninit(n).map_err(|_| SendError::Loan)?;
    *s.user_header_mut() = header;
    s.write_from_fn(tri)
        .send()
        .map(|_| ())
        .map_err(|_| SendError::Deliver)
}

/// A notifier or listener on `service`'s sent event that could not be made.
fn sent_port_error<E: Debug>(port: &'static str, service: &str) -> impl FnOnce(E) -> BusError {
    let service = format!("{service}/sent");
    move |e| BusError::Port {
        port,
        service,
        why: format!("{e:?}"),
    }
}

/// A publisher whose every sample also wakes the topic's listeners ([`Bus::waking_publisher`]).
pub struct WakingPub<T: Debug + ZeroCopySend + 'static> {
    pub port: Pub<T>,
    sent: iceoryx2::port::notifier::Notifier<ipc::Service>,
}

impl<T: Debug + ZeroCopySend + Copy + 'static> WakingPub<T> {
    /// [`publish`], then wake the listeners. A wake-up that fails loses nothing: the sample is
    /// out, and a listener waits with a timeout (the loop's deadline) and reads it then.
    pub fn publish(&self, value: T) -> Result<(), SendError> {
        publish(&self.port, value)?;
        let _ = self.sent.notify();
        Ok(())
    }
}

/// Woken when a sample is out on a topic ([`Bus::sent_listener`]).
pub struct SentListener {
    listener: iceoryx2::port::listener::Listener<ipc::Service>,
    fd: i32,
}

impl SentListener {
    /// Block until a sample is sent or CLOCK_MONOTONIC reaches `until_ns`, whichever is first;
    /// true if woken by a sample (every notification waiting is taken). The timeout is the
    /// kernel's high-resolution one (`ppoll`): iceoryx2's own timed wait sets SO_RCVTIMEO,
    /// which the kernel rounds up to whole jiffies — a 200 µs wait took 1–4 ms. No allocation.
    pub fn wait_until(&self, until_ns: u64) -> bool {
        let left = until_ns.saturating_sub(crate::shm::monotonic_ns());
        let ts = libc::timespec {
            tv_sec: (left / 1_000_000_000) as libc::time_t,
            tv_nsec: (left % 1_000_000_000) as libc::c_long,
        };
        let mut pfd = libc::pollfd {
            fd: self.fd,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd, a valid relative timeout, no signal mask.
        let n = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
        if n > 0 {
            let _ = self.listener.try_wait(|_| {});
            true
        } else {
            false
        }
    }
}

/// Send a copy of `value` (fixed-size payloads are small: one memcpy into shared memory).
pub fn publish<T: Debug + ZeroCopySend + Copy + 'static>(
    p: &Pub<T>,
    value: T,
) -> Result<(), SendError> {
    let s = p.loan_uninit().map_err(|_| SendError::Loan)?;
    s.write_payload(value)
        .send()
        .map(|_| ())
        .map_err(|_| SendError::Deliver)
}

/// Samples that did not go out on one topic: counted, the first failure logged with its topic.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SendFailures {
    pub count: u64,
    pub last: Option<SendError>,
}

impl SendFailures {
    /// Count `r`'s failure, if any; true on the first (the caller logs it, naming the topic).
    pub fn note(&mut self, r: Result<(), SendError>) -> bool {
        match r {
            Ok(()) => false,
            Err(e) => {
                self.count += 1;
                self.last = Some(e);
                self.count == 1
            }
        }
    }
}

/// Touch a publisher's shared memory without sending (loan a sample and give it back), so that
/// the next real send finds it in cache.
pub fn warm_publisher<T: Debug + ZeroCopySend + 'static>(p: &Pub<T>) {
    drop(p.loan_uninit());
}

/// Touch a subscriber's queue without taking anything from it.
pub fn warm_subscriber<T: Debug + ZeroCopySend + 'static>(s: &Sub<T>) {
    let _ = s.has_samples();
}

/// Drain the subscriber and return the newest sample, without blocking.
pub fn latest<T: Debug + ZeroCopySend + Copy + 'static>(s: &Sub<T>) -> Option<T> {
    let mut newest = None;
    drain(s, |v| newest = Some(v));
    newest
}

/// Hand every waiting sample, oldest first, to `each` (recorders; the subscriber buffer holds
/// 16, so drain more often than every 16 publisher periods to lose none). Returns the count.
pub fn drain<T: Debug + ZeroCopySend + Copy + 'static>(
    s: &Sub<T>,
    mut each: impl FnMut(T),
) -> usize {
    let mut n = 0;
    while let Ok(Some(sample)) = s.receive() {
        each(*sample.payload());
        n += 1;
    }
    n
}
