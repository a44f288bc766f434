//! The only user of iceoryx2: the node of one process, the services of one
//! loop, typed publishers/subscribers, event notifiers/listeners, and the
//! clean-up of resources left behind by dead processes.
//!
//! Every service of loop `L` lives under `stabilizer/L/` (see
//! [`crate::protocol::ServiceNames`]), so loops with different names never
//! see each other's samples. Each data service allows exactly one publisher:
//! a second plant, controller or estimator on the same loop is refused.

use std::time::Duration;

use iceoryx2::node::NodeWaitFailure;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;

use crate::protocol::{
    GainHead, GainMsg, InputHead, InputMsg, LegacyInputMsg, LegacyStateMsg, LimitsHead, LimitsMsg,
    ProtocolError, SIZED_VERSION, ServiceNames, StateHead, StateMsg, StatusMsg, TelemetryMsg,
};

/// The iceoryx2 service flavour used everywhere (inter-process, ports are
/// used from the thread that created them).
pub type Svc = ipc::Service;

/// A received sample, read in place from shared memory (derefs to the payload).
pub type Sample<T> = iceoryx2::sample::Sample<Svc, T, ()>;
/// A received version 3 sample: user header `H`, `f64` values.
pub type SliceSample<H> = iceoryx2::sample::Sample<Svc, [f64], H>;

/// Values a sized publisher's samples hold before its segment first grows
/// (iceoryx2 doubles it on the first larger loan, once).
pub const DEFAULT_SLICE_HINT: usize = 16;

/// Subscriber buffer of the state service: the estimator may fall this many
/// samples behind before the oldest are overwritten (and counted as lost):
/// 1.02 s at 1 kHz, five times the longest fit measured (a 64-state
/// commit, about 200 ms). Not more: the plant's publisher pays for the
/// service's whole sample pool (8 subscribers x this buffer) in its own
/// step whenever a subscriber connects or dies. At 8192 an estimator's
/// death stalled the SCHED_FIFO plant for 47-105 ms (user-space clean-up
/// of the dead connection inside `send`, then 13 ms to map and lock the
/// new one); at 1024, 1.6-8 ms (the hand loop of tests/faults.rs, 200 Hz,
/// the estimator killed and restarted: BENCHMARKS.md).
pub const STATE_BUFFER: usize = 1024;
/// Telemetry samples a subscriber keeps (the estimator polls every
/// millisecond; 4096 cover seconds of a stalled estimator at 1 kHz).
pub const TELEMETRY_BUFFER: usize = 4096;
/// Gains kept for late or restarted controllers.
pub const GAIN_HISTORY: usize = 8;
/// Buffer of the estimator's status service (history 1: a monitor that
/// attaches late gets the newest at once).
pub const STATUS_BUFFER: usize = 16;

/// Errors of the transport layer.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    #[error(
        "cannot create the iceoryx2 node `{name}` (iceoryx2 directory {root}, file prefix `{prefix}`): {source}; {hint}"
    )]
    Node {
        name: String,
        root: String,
        prefix: String,
        /// What [`diagnose`] found in the way.
        hint: String,
        #[source]
        source: Source,
    },
    #[error("iceoryx2 domain: {0}")]
    Domain(String),
    /// A file of this user's iceoryx2 space that belongs to someone else.
    #[error("{0}")]
    Foreign(String),
    #[error("cannot open service `{service}`: {source}")]
    Service {
        service: String,
        #[source]
        source: Source,
    },
    #[error(
        "cannot open service `{service}`: {source} (a process of another stabilizer version may hold it with other settings; stop it, or use another --loop name)"
    )]
    ServiceSettings {
        service: String,
        #[source]
        source: Source,
    },
    #[error(
        "another {role} is already running on loop `{loop_name}` (service `{service}` allows one publisher); stop it first or use another --loop name"
    )]
    AlreadyRunning {
        role: &'static str,
        loop_name: String,
        service: String,
    },
    #[error("cannot create a {what} on `{service}`: {source}; {hint}")]
    Port {
        what: &'static str,
        service: String,
        /// What [`diagnose_port`] found in the way.
        hint: String,
        #[source]
        source: Source,
    },
    #[error("cannot send on `{service}`: {source}")]
    Send {
        service: String,
        #[source]
        source: Source,
    },
    #[error("cannot receive on `{service}`: {source}")]
    Receive {
        service: String,
        #[source]
        source: Source,
    },
}

/// Which process this is (for node names and messages).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Plant,
    Controller,
    Estimator,
}

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Role::Plant => "plant",
            Role::Controller => "controller",
            Role::Estimator => "estimator",
        }
    }
}

type PubSub<T> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, T, ()>;
type SlicePubSub<H> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [f64], H>;
type EventService = iceoryx2::service::port_factory::event::PortFactory<Svc>;

/// One process's view of one loop.
pub struct Transport {
    node: Node<Svc>,
    loop_name: String,
    role: &'static str,
    names: ServiceNames,
    state: SlicePubSub<StateHead>,
    input: SlicePubSub<InputHead>,
    gain: SlicePubSub<GainHead>,
    limits: SlicePubSub<LimitsHead>,
    legacy_state: PubSub<LegacyStateMsg>,
    legacy_input: PubSub<LegacyInputMsg>,
    telemetry: PubSub<TelemetryMsg>,
    status: PubSub<StatusMsg>,
    state_event: EventService,
    input_event: EventService,
    cleaned: u64,
}

/// Sets iceoryx2's log level from `IOX2_LOG_LEVEL`, default: errors only
/// (iceoryx2 otherwise warns on every start that no config file exists).
pub fn init_logging() {
    set_log_level_from_env_or(LogLevel::Error);
}

/// The iceoryx2 configuration of this process's domain (below), set once.
static DOMAIN: std::sync::OnceLock<(Option<String>, Config)> = std::sync::OnceLock::new();

/// Checks a domain name: 1 to 32 characters from `A-Z a-z 0-9 -` (no `_`
/// and no `.`, so that no domain's file prefix is a prefix of another's),
/// and not `iox2` (the name of the default domain's prefix).
pub fn validate_domain(name: &str) -> Result<(), TransportError> {
    let ok_chars = name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-');
    if name.is_empty() || name.len() > 32 || !ok_chars {
        return Err(TransportError::Domain(format!(
            "`{name}` is not a valid domain name: use 1 to 32 characters from A-Z a-z 0-9 -"
        )));
    }
    if name == "iox2" {
        return Err(TransportError::Domain(
            "`iox2` names the default domain (prefix `iox2.uUID_`); omit --domain to use it".into(),
        ));
    }
    Ok(())
}

/// iceoryx2's `global.prefix` of domain `name` for user `uid`:
/// `NAME.uUID_` (the default domain, no `--domain`: `iox2.uUID_`).
///
/// The user id is part of every name because `/dev/shm`, where iceoryx2
/// keeps the loop's shared memory, is one flat directory for all users:
/// two users' loops of the same name would otherwise want the same files.
/// A domain name holds neither `.` nor `_`, so the prefixes of two
/// (domain, user) pairs are never equal and never one a prefix of the other.
pub fn domain_prefix(name: Option<&str>, uid: u32) -> String {
    format!("{}.u{uid}_", name.unwrap_or("iox2"))
}

/// The directory of this user's iceoryx2 files (node and service
/// descriptions, event sockets): `iceoryx2/` in the user's private
/// directory ([`crate::files::private_dir`]: `$XDG_RUNTIME_DIR/stabilizer`,
/// else `$TMPDIR/stabilizer-UID`), created with mode 0700. Another user can
/// neither read nor block it, as they could iceoryx2's shared default
/// `/tmp/iceoryx2`.
pub fn iceoryx2_root() -> Result<std::path::PathBuf, TransportError> {
    let private = crate::files::private_dir().map_err(|e| {
        TransportError::Domain(format!(
            "cannot prepare this user's iceoryx2 directory: {e}"
        ))
    })?;
    let root = private.join("iceoryx2");
    crate::files::ensure_private_dir(&root).map_err(|e| {
        TransportError::Domain(format!(
            "cannot prepare this user's iceoryx2 directory: {e}"
        ))
    })?;
    Ok(root)
}

/// The iceoryx2 configuration of domain `name` for this user: iceoryx2's
/// defaults (or its config file, if one is found), with the root path
/// [`iceoryx2_root`] and the prefix [`domain_prefix`]. Every process of a
/// loop must use the same two values; `stabilizer ipc-config` prints them
/// as an iceoryx2 config file for plants in other languages.
pub fn user_config(name: Option<&str>) -> Result<Config, TransportError> {
    init_logging();
    if let Some(n) = name {
        validate_domain(n)?;
    }
    let root = iceoryx2_root()?;
    let mut root_str = root.display().to_string();
    root_str.push('/');
    let mut config = Config::global_config().clone();
    let path = Path::new(root_str.as_bytes()).map_err(|e| {
        TransportError::Domain(format!(
            "this user's iceoryx2 directory {root_str} is not a path iceoryx2 accepts ({e:?}; at most 255 bytes): set XDG_RUNTIME_DIR or TMPDIR to a shorter directory"
        ))
    })?;
    config.global.set_root_path(&path);
    let prefix = domain_prefix(name, crate::files::current_uid());
    // Validated above: only characters a file name allows.
    config.global.prefix = FileName::new(prefix.as_bytes())
        .map_err(|e| TransportError::Domain(format!("prefix `{prefix}`: {e:?}")))?;
    Ok(config)
}

/// [`user_config`] as an iceoryx2 config file (TOML), for a plant in
/// another language: `Config::from_file` (C, C++, Rust) or
/// `iceoryx2.config.from_file` (Python) puts it in the same place.
pub fn user_config_toml(name: Option<&str>) -> Result<String, TransportError> {
    let config = user_config(name)?;
    toml::to_string(&config).map_err(|e| {
        TransportError::Domain(format!("cannot write the iceoryx2 config as TOML: {e}"))
    })
}

/// Puts this process in iceoryx2 domain `name` (`None`: the default one)
/// of this user: every node, service and clean-up of this process then
/// uses [`user_config`], so processes of different domains, or of
/// different users, share no resources and never see each other. Call it
/// once, before the first [`Transport::open`] (which otherwise joins the
/// default domain); calling it again with another domain is an error.
pub fn set_domain(name: Option<&str>) -> Result<(), TransportError> {
    init_logging();
    let want = name.map(str::to_string);
    if DOMAIN.get().is_none() {
        let config = user_config(name)?;
        // A racing first call of another thread wins; checked below.
        let _ = DOMAIN.set((want.clone(), config));
    }
    let (have, _) = DOMAIN
        .get()
        .ok_or_else(|| TransportError::Domain("the domain was not set".into()))?;
    if *have != want {
        return Err(TransportError::Domain(format!(
            "this process is already in domain {:?}, cannot switch to {:?}",
            have, want
        )));
    }
    Ok(())
}

/// The domain this process is in (`None`: the default domain).
pub fn domain() -> Option<&'static str> {
    DOMAIN.get().and_then(|(n, _)| n.as_deref())
}

/// The iceoryx2 configuration of this process's domain; the default
/// domain's ([`set_domain`] with `None`) if none was set.
pub fn domain_config() -> Result<&'static Config, TransportError> {
    if DOMAIN.get().is_none() {
        set_domain(None)?;
    }
    DOMAIN
        .get()
        .map(|(_, c)| c)
        .ok_or_else(|| TransportError::Domain("the domain was not set".into()))
}

/// `/dev/shm`, where iceoryx2 keeps the shared memory of every user.
pub const SHM_DIR: &str = "/dev/shm";

/// iceoryx2's management segment of this process's domain (a node
/// counter) is created readable and writable by everyone (mode 0666), so
/// that users could share a domain. Domains here are per user, so no one
/// else has a reason to open it: one that another user owns is refused
/// (whoever owns it can change it), and this user's own is made 0600.
fn guard_management_segments(config: &Config, fix: bool) -> Result<(), TransportError> {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let prefix = config.global.prefix.to_string();
    let suffix = config.global.node.global_mgmt_suffix.to_string();
    let Ok(dir) = std::fs::read_dir(SHM_DIR) else {
        return Ok(());
    };
    let me = crate::files::current_uid();
    for entry in dir.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if !(name.starts_with(&prefix) && name.ends_with(&suffix)) {
            continue;
        }
        let Ok(meta) = std::fs::symlink_metadata(entry.path()) else {
            continue;
        };
        if meta.uid() != me {
            return Err(TransportError::Foreign(format!(
                "{}/{name}, iceoryx2's management segment of this user's domain, belongs to uid {} (mode {:04o}), not to this user (uid {me}): that user can change it; ask them (or root) to remove it, or use another --domain",
                SHM_DIR,
                meta.uid(),
                meta.mode() & 0o7777
            )));
        }
        if fix && meta.mode() & 0o077 != 0 {
            let _ = std::fs::set_permissions(entry.path(), std::fs::Permissions::from_mode(0o600));
        }
    }
    Ok(())
}

/// What is in the way when iceoryx2 cannot create a node or a port: the
/// user's iceoryx2 directory, the free space of `/dev/shm`. One sentence
/// for an error message.
pub fn diagnose(config: &Config) -> String {
    let root = config.global.root_path().to_string();
    let root_path = std::path::Path::new(&root);
    let mut out = Vec::new();
    if let Err(e) = crate::files::verify_private_dir(root_path) {
        out.push(format!("the iceoryx2 directory is not usable: {e}"));
    }
    match shm_free_bytes() {
        Some(free) if free < 64 << 20 => out.push(format!(
            "{SHM_DIR} has only {:.1} MiB free (the loop needs about 20 MiB per process): remove stale files there or enlarge it (`mount -o remount,size=... {SHM_DIR}`)",
            free as f64 / (1 << 20) as f64
        )),
        Some(_) => {}
        None => out.push(format!("{SHM_DIR} cannot be inspected: is it mounted?")),
    }
    if out.is_empty() {
        format!(
            "the iceoryx2 directory {root} is this user's and {SHM_DIR} has room; run with IOX2_LOG_LEVEL=Debug to see iceoryx2's own account"
        )
    } else {
        out.join("; ")
    }
}

/// What may keep iceoryx2 from creating a port's data segment: locked
/// memory under a limit, the free space of `/dev/shm`.
pub fn diagnose_port() -> String {
    let mut out = Vec::new();
    let mem = crate::clock::MemoryStatus::read();
    if mem.locked_bytes > 0 && !mem.lock_unlimited() {
        out.push(format!(
            "this process holds {:.1} MiB of locked memory under a memlock limit of {:.1} MiB (`ulimit -l`): if it locks future mappings too, every new segment must fit in that limit; raise it, run with CAP_IPC_LOCK, or lock after the ports are created (as `--rt on` does)",
            mem.locked_bytes as f64 / (1 << 20) as f64,
            mem.limit_bytes.unwrap_or(0) as f64 / (1 << 20) as f64
        ));
    }
    if let Some(free) = shm_free_bytes() {
        out.push(format!(
            "{SHM_DIR} has {:.1} MiB free (a state publisher's segment is about 16 MiB)",
            free as f64 / (1 << 20) as f64
        ));
    }
    out.join("; ")
}

/// Free bytes of `/dev/shm` for this user (`None` if it cannot be read).
pub fn shm_free_bytes() -> Option<u64> {
    let path = std::ffi::CString::new(SHM_DIR).ok()?;
    // SAFETY: a zeroed statvfs is a valid out-parameter; the path is a
    // NUL-terminated string.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    if unsafe { libc::statvfs(path.as_ptr(), &mut st) } != 0 {
        return None;
    }
    Some(st.f_bavail as u64 * st.f_frsize as u64)
}

/// Removes the resources of every dead iceoryx2 node on this machine
/// (processes killed with SIGKILL leave them behind); returns how many.
pub fn cleanup_dead_nodes() -> u64 {
    let Ok(config) = domain_config() else {
        return 0;
    };
    let mut cleaned = 0;
    let _ = Node::<Svc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            if view.try_remove_stale_resources().is_ok() {
                cleaned += 1;
            }
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// The iceoryx2 (or OS) error behind a [`TransportError`], kept as its source.
pub type Source = Box<dyn std::error::Error + Send + Sync + 'static>;

fn boxed<E: std::error::Error + Send + Sync + 'static>(e: E) -> Source {
    Box::new(e)
}

fn service_err(service: &str) -> impl Fn(Source) -> TransportError + '_ {
    move |source| TransportError::Service {
        service: service.to_string(),
        source,
    }
}

/// `true` once SIGINT or SIGTERM asked this process to stop (no syscall).
/// It reports each request once: iceoryx2 consumes the signal it reports.
fn termination_requested(node: &Node<Svc>) -> bool {
    matches!(
        node.wait(Duration::ZERO),
        Err(NodeWaitFailure::TerminationRequest)
    )
}

/// A publish-subscribe open cut short by a signal (tried again).
fn open_interrupted(
    e: &iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError,
) -> bool {
    use iceoryx2::service::builder::publish_subscribe::{
        PublishSubscribeCreateError as C, PublishSubscribeOpenError as O,
        PublishSubscribeOpenOrCreateError as E,
    };
    matches!(
        e,
        E::PublishSubscribeOpenError(O::Interrupt) | E::PublishSubscribeCreateError(C::Interrupt)
    )
}

/// How often opening a service is tried again after a signal cut it short.
const OPEN_RETRIES: usize = 20;

/// Runs `open` again while it fails only because a signal interrupted one
/// of its waits (`interrupted`): SIGCONT after a SIGSTOP during startup
/// (Ctrl-Z and `fg`, a debugger) is no reason to fail. A SIGINT or SIGTERM
/// ends the retries with the error.
fn retry_interrupted<T, E>(
    node: &Node<Svc>,
    mut open: impl FnMut() -> Result<T, E>,
    interrupted: impl Fn(&E) -> bool,
) -> Result<T, E> {
    let mut tries = 0;
    loop {
        match open() {
            Err(e) if interrupted(&e) && tries < OPEN_RETRIES && !termination_requested(node) => {
                tries += 1;
            }
            r => return r,
        }
    }
}

impl Transport {
    /// Creates this process's node and opens (or creates) every service of
    /// loop `loop_name`, after removing stale resources of dead nodes.
    pub fn open(loop_name: &str, role: Role) -> Result<Self, TransportError> {
        Self::open_as(loop_name, role.name())
    }

    /// [`Transport::open`] for a process that is none of the three roles
    /// (`stabilizer bridge`): its node is named `stabilizer-LOOP-ROLE`.
    pub fn open_as(loop_name: &str, role: &'static str) -> Result<Self, TransportError> {
        init_logging();
        let names = ServiceNames::new(loop_name)?;
        let config = domain_config()?;
        guard_management_segments(config, false)?;
        let cleaned = cleanup_dead_nodes();
        let node_name = format!("stabilizer-{loop_name}-{role}");
        let node = NodeName::new(&node_name)
            .map_err(boxed)
            .and_then(|n| {
                NodeBuilder::new()
                    .name(&n)
                    .config(config)
                    .create::<Svc>()
                    .map_err(boxed)
            })
            .map_err(|source| TransportError::Node {
                name: node_name.clone(),
                root: config.global.root_path().to_string(),
                prefix: config.global.prefix.to_string(),
                hint: diagnose(config),
                source,
            })?;
        // Made by the node just now, mode 0666: this user's own from here on.
        guard_management_segments(config, true)?;
        // Install the signal handler now (iceoryx2 does it on the first wait):
        // a SIGTERM from here on is a clean termination request.
        let _ = node.wait(Duration::ZERO);

        let state = Self::slice_pubsub::<StateHead>(&node, &names.state, STATE_BUFFER, 0)?;
        let input = Self::slice_pubsub::<InputHead>(&node, &names.input, 64, 0)?;
        let gain = Self::slice_pubsub::<GainHead>(&node, &names.gain, 64, GAIN_HISTORY)?;
        let limits = Self::slice_pubsub::<LimitsHead>(&node, &names.limits, 4, 1)?;
        let legacy_state =
            Self::pubsub::<LegacyStateMsg>(&node, &names.legacy_state, STATE_BUFFER, 0)?;
        let legacy_input = Self::pubsub::<LegacyInputMsg>(&node, &names.legacy_input, 64, 0)?;
        let telemetry = Self::pubsub::<TelemetryMsg>(&node, &names.telemetry, TELEMETRY_BUFFER, 0)?;
        let status = Self::pubsub::<StatusMsg>(&node, &names.status, STATUS_BUFFER, 1)?;
        let state_event = Self::event(&node, &names.state_event)?;
        let input_event = Self::event(&node, &names.input_event)?;
        Ok(Transport {
            node,
            loop_name: loop_name.to_string(),
            role,
            names,
            state,
            input,
            gain,
            limits,
            legacy_state,
            legacy_input,
            telemetry,
            status,
            state_event,
            input_event,
            cleaned,
        })
    }

    /// A fixed-size service (telemetry, the version 1/2 layouts).
    fn pubsub<T: ZeroCopySend + std::fmt::Debug + 'static>(
        node: &Node<Svc>,
        name: &str,
        buffer: usize,
        history: usize,
    ) -> Result<PubSub<T>, TransportError> {
        let err = service_err(name);
        let sname = ServiceName::new(name).map_err(|e| err(boxed(e)))?;
        let open = || {
            node.service_builder(&sname)
                .publish_subscribe::<T>()
                .max_publishers(1)
                .max_subscribers(8)
                .max_nodes(16)
                .subscriber_max_buffer_size(buffer)
                .history_size(history)
                .open_or_create()
        };
        retry_interrupted(node, open, open_interrupted).map_err(|e| {
            TransportError::ServiceSettings {
                service: name.to_string(),
                source: boxed(e),
            }
        })
    }

    /// A version 3 service: user header `H`, then `f64` values.
    fn slice_pubsub<H: ZeroCopySend + std::fmt::Debug + Default + 'static>(
        node: &Node<Svc>,
        name: &str,
        buffer: usize,
        history: usize,
    ) -> Result<SlicePubSub<H>, TransportError> {
        let err = service_err(name);
        let sname = ServiceName::new(name).map_err(|e| err(boxed(e)))?;
        let open = || {
            node.service_builder(&sname)
                .publish_subscribe::<[f64]>()
                .user_header::<H>()
                .max_publishers(1)
                .max_subscribers(8)
                .max_nodes(16)
                .subscriber_max_buffer_size(buffer)
                .history_size(history)
                .open_or_create()
        };
        retry_interrupted(node, open, open_interrupted).map_err(|e| {
            TransportError::ServiceSettings {
                service: name.to_string(),
                source: boxed(e),
            }
        })
    }

    fn event(node: &Node<Svc>, name: &str) -> Result<EventService, TransportError> {
        let err = service_err(name);
        let sname = ServiceName::new(name).map_err(|e| err(boxed(e)))?;
        let open = || node.service_builder(&sname).event().open_or_create();
        retry_interrupted(node, open, |e| {
            use iceoryx2::service::builder::event::{
                EventCreateError as C, EventOpenError as O, EventOpenOrCreateError as E,
            };
            matches!(
                e,
                E::EventOpenError(O::Interrupt) | E::EventCreateError(C::Interrupt)
            )
        })
        .map_err(|e| err(boxed(e)))
    }

    /// Dead nodes whose resources were removed when this transport opened.
    pub fn cleaned_dead_nodes(&self) -> u64 {
        self.cleaned
    }

    /// Removes stale resources of dead nodes now (e.g. after a peer vanished).
    pub fn cleanup_dead_nodes(&self) -> u64 {
        self.node.try_cleanup_dead_nodes().cleanups
    }

    /// Sleeps up to `d`; `false` once SIGINT or SIGTERM asked this process
    /// to stop. Any other signal only cuts the sleep short: SIGCONT after a
    /// SIGSTOP (Ctrl-Z and `fg`, a debugger, a cgroup freezer) wakes the
    /// sleep with EINTR, and that is no request to stop.
    pub fn sleep(&self, d: Duration) -> bool {
        match self.node.wait(d) {
            Ok(()) => true,
            Err(NodeWaitFailure::TerminationRequest) => false,
            Err(NodeWaitFailure::Interrupt) => !self.stop_requested(),
        }
    }

    /// `true` once SIGINT or SIGTERM asked this process to stop (no
    /// syscall). It reports each request once: iceoryx2 consumes the
    /// signal it reports.
    pub fn stop_requested(&self) -> bool {
        termination_requested(&self.node)
    }

    fn publisher_error(
        &self,
        service: &str,
        e: iceoryx2::port::publisher::PublisherCreateError,
    ) -> TransportError {
        match e {
            iceoryx2::port::publisher::PublisherCreateError::ExceedsMaxSupportedPublishers => {
                TransportError::AlreadyRunning {
                    role: self.role,
                    loop_name: self.loop_name.clone(),
                    service: service.to_string(),
                }
            }
            e => TransportError::Port {
                hint: diagnose_port(),
                what: "publisher",
                service: service.to_string(),
                source: boxed(e),
            },
        }
    }

    fn subscriber_error<E: std::error::Error + Send + Sync + 'static>(
        service: &str,
        e: E,
    ) -> TransportError {
        TransportError::Port {
            hint: diagnose_port(),
            what: "subscriber",
            service: service.to_string(),
            source: boxed(e),
        }
    }

    fn publisher<T: ZeroCopySend + std::fmt::Debug + 'static>(
        &self,
        svc: &PubSub<T>,
        service: &str,
    ) -> Result<Publisher<T>, TransportError> {
        match svc.publisher_builder().create() {
            Ok(p) => Ok(Publisher {
                ahead: std::cell::RefCell::new(None),
                inner: p,
                service: service.to_string(),
            }),
            Err(e) => Err(self.publisher_error(service, e)),
        }
    }

    fn subscriber<T: ZeroCopySend + std::fmt::Debug + 'static>(
        &self,
        svc: &PubSub<T>,
        service: &str,
        buffer: usize,
    ) -> Result<Subscriber<T>, TransportError> {
        svc.subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map(|s| Subscriber {
                inner: s,
                service: service.to_string(),
            })
            .map_err(|e| Self::subscriber_error(service, e))
    }

    /// A version 3 publisher whose samples hold `hint` values before the
    /// segment first grows (a larger loan grows it once, by doubling).
    fn slice_publisher<H: ZeroCopySend + std::fmt::Debug + Copy + Default + 'static>(
        &self,
        svc: &SlicePubSub<H>,
        service: &str,
        hint: usize,
    ) -> Result<SlicePublisher<H>, TransportError> {
        match svc
            .publisher_builder()
            .initial_max_slice_len(hint.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
        {
            Ok(p) => Ok(SlicePublisher {
                ahead: std::cell::RefCell::new(None),
                inner: p,
                service: service.to_string(),
            }),
            Err(e) => Err(self.publisher_error(service, e)),
        }
    }

    fn slice_subscriber<H: ZeroCopySend + std::fmt::Debug + 'static>(
        &self,
        svc: &SlicePubSub<H>,
        service: &str,
        buffer: usize,
    ) -> Result<SliceSubscriber<H>, TransportError> {
        svc.subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map(|s| SliceSubscriber {
                inner: s,
                service: service.to_string(),
            })
            .map_err(|e| Self::subscriber_error(service, e))
    }

    /// The plant's state publisher for protocol `version` (`p` states).
    pub fn state_publisher(&self, version: u32, p: usize) -> Result<StateWriter, TransportError> {
        Ok(if version >= SIZED_VERSION {
            StateWriter {
                sized: Some(self.slice_publisher(&self.state, &self.names.state, p)?),
                legacy: None,
            }
        } else {
            StateWriter {
                sized: None,
                legacy: Some(self.publisher(&self.legacy_state, &self.names.legacy_state)?),
            }
        })
    }

    /// A state publisher of every version (the bridge publishes what the
    /// remote plant speaks): the state services of both layouts.
    pub fn state_publisher_any(&self, hint: usize) -> Result<StateWriter, TransportError> {
        Ok(StateWriter {
            sized: Some(self.slice_publisher(&self.state, &self.names.state, hint)?),
            legacy: Some(self.publisher(&self.legacy_state, &self.names.legacy_state)?),
        })
    }

    /// The states of a plant of any version. `buffer`: samples kept before
    /// the oldest is overwritten.
    pub fn state_subscriber(&self, buffer: usize) -> Result<StateReader, TransportError> {
        let buffer = buffer.min(STATE_BUFFER);
        Ok(StateReader {
            sized: self.slice_subscriber(&self.state, &self.names.state, buffer)?,
            legacy: self.subscriber(&self.legacy_state, &self.names.legacy_state, buffer)?,
        })
    }

    /// The controller's input publisher: answers each plant in its own
    /// version's layout. `hint`: the inputs expected (the segment grows
    /// once if there are more).
    pub fn input_publisher(&self, hint: usize) -> Result<InputWriter, TransportError> {
        Ok(InputWriter {
            sized: self.slice_publisher(&self.input, &self.names.input, hint)?,
            legacy: self.publisher(&self.legacy_input, &self.names.legacy_input)?,
        })
    }

    /// The plant's input subscriber for protocol `version`; `None`: both
    /// layouts (the bridge, for a remote plant of any version).
    pub fn input_subscriber(&self, version: Option<u32>) -> Result<InputReader, TransportError> {
        let sized = version.is_none_or(|v| v >= SIZED_VERSION);
        let legacy = version.is_none_or(|v| v < SIZED_VERSION);
        Ok(InputReader {
            sized: if sized {
                Some(self.slice_subscriber(&self.input, &self.names.input, 64)?)
            } else {
                None
            },
            legacy: if legacy {
                Some(self.subscriber(&self.legacy_input, &self.names.legacy_input, 64)?)
            } else {
                None
            },
        })
    }

    /// `hint`: the gain values expected (`r p + r`; the segment grows once
    /// if there are more).
    pub fn gain_publisher(&self, hint: usize) -> Result<GainWriter, TransportError> {
        Ok(GainWriter(self.slice_publisher(
            &self.gain,
            &self.names.gain,
            hint,
        )?))
    }

    /// The plant's limits publisher (`n` = p + r values).
    pub fn limits_publisher(&self, n: usize) -> Result<LimitsWriter, TransportError> {
        Ok(LimitsWriter(self.slice_publisher(
            &self.limits,
            &self.names.limits,
            n,
        )?))
    }

    pub fn limits_subscriber(&self) -> Result<LimitsReader, TransportError> {
        Ok(LimitsReader(self.slice_subscriber(
            &self.limits,
            &self.names.limits,
            4,
        )?))
    }

    pub fn telemetry_publisher(&self) -> Result<Publisher<TelemetryMsg>, TransportError> {
        self.publisher(&self.telemetry, &self.names.telemetry)
    }

    pub fn telemetry_subscriber(&self) -> Result<Subscriber<TelemetryMsg>, TransportError> {
        self.subscriber(&self.telemetry, &self.names.telemetry, TELEMETRY_BUFFER)
    }

    /// The estimator's status publisher (for monitors).
    pub fn status_publisher(&self) -> Result<Publisher<StatusMsg>, TransportError> {
        self.publisher(&self.status, &self.names.status)
    }

    pub fn status_subscriber(&self) -> Result<Subscriber<StatusMsg>, TransportError> {
        self.subscriber(&self.status, &self.names.status, STATUS_BUFFER)
    }

    /// A monitor's subscriber of the inputs (version 3) with its own
    /// `buffer`: a monitor that falls behind loses its own oldest samples
    /// (safe overflow), never the loop's.
    pub fn input_watcher(&self, buffer: usize) -> Result<InputReader, TransportError> {
        Ok(InputReader {
            sized: Some(self.slice_subscriber(&self.input, &self.names.input, buffer.min(64))?),
            legacy: None,
        })
    }

    pub fn gain_subscriber(&self) -> Result<GainReader, TransportError> {
        Ok(GainReader(self.slice_subscriber(
            &self.gain,
            &self.names.gain,
            64,
        )?))
    }

    pub fn state_notifier(&self) -> Result<Notifier, TransportError> {
        Notifier::new(&self.state_event, &self.names.state_event)
    }

    pub fn state_listener(&self) -> Result<Listener, TransportError> {
        Listener::new(&self.state_event, &self.names.state_event)
    }

    pub fn input_notifier(&self) -> Result<Notifier, TransportError> {
        Notifier::new(&self.input_event, &self.names.input_event)
    }

    pub fn input_listener(&self) -> Result<Listener, TransportError> {
        Listener::new(&self.input_event, &self.names.input_event)
    }

    /// Publishers currently connected to the state services (0 or 1 per layout).
    pub fn state_publishers(&self) -> usize {
        self.state.dynamic_config().number_of_publishers()
            + self.legacy_state.dynamic_config().number_of_publishers()
    }

    /// Subscribers currently connected to the state service of protocol
    /// `version` (every reader subscribes to both layouts).
    pub fn state_subscribers_of(&self, version: u32) -> usize {
        if version >= SIZED_VERSION {
            self.state.dynamic_config().number_of_subscribers()
        } else {
            self.legacy_state.dynamic_config().number_of_subscribers()
        }
    }

    /// Subscribers currently connected to the version 3 state service.
    pub fn state_subscribers(&self) -> usize {
        self.state_subscribers_of(SIZED_VERSION)
    }

    /// Publishers currently connected to the input service of protocol
    /// `version` (0 or 1).
    pub fn input_publishers_of(&self, version: u32) -> usize {
        if version >= SIZED_VERSION {
            self.input.dynamic_config().number_of_publishers()
        } else {
            self.legacy_input.dynamic_config().number_of_publishers()
        }
    }

    /// Publishers currently connected to the version 3 input service.
    pub fn input_publishers(&self) -> usize {
        self.input_publishers_of(SIZED_VERSION)
    }

    /// Publishers currently connected to the gain service (0 or 1).
    pub fn gain_publishers(&self) -> usize {
        self.gain.dynamic_config().number_of_publishers()
    }
}

type Loaned<T> = iceoryx2::sample_mut_uninit::SampleMutUninit<Svc, std::mem::MaybeUninit<T>, ()>;

/// A typed publisher; samples are written straight into shared memory.
///
/// The next sample is loaned right after each send, off the critical path
/// (the plant then waits for u(t), the controller for x(t+1)), so that the
/// next `send` only writes and delivers.
pub struct Publisher<T: ZeroCopySend + std::fmt::Debug + 'static> {
    // Declared first: a loaned sample goes back before its publisher.
    ahead: std::cell::RefCell<Option<Loaned<T>>>,
    inner: iceoryx2::port::publisher::Publisher<Svc, T, ()>,
    service: String,
}

impl<T: ZeroCopySend + std::fmt::Debug + Copy + 'static> Publisher<T> {
    /// Writes `msg` into a loaned sample and delivers it; returns the
    /// number of subscribers reached.
    pub fn send(&self, msg: &T) -> Result<usize, TransportError> {
        let err = |source: Source| TransportError::Send {
            service: self.service.clone(),
            source,
        };
        let loaned = self.ahead.borrow_mut().take();
        let sample = match loaned {
            Some(s) => s,
            None => self.inner.loan_uninit().map_err(|e| err(boxed(e)))?,
        };
        let reached = sample
            .write_payload(*msg)
            .send()
            .map_err(|e| err(boxed(e)))?;
        // A failed loan ahead is not an error: the next send loans again
        // and reports it then.
        *self.ahead.borrow_mut() = self.inner.loan_uninit().ok();
        Ok(reached)
    }

    /// Delivers the history to subscribers that connected since the last send.
    pub fn update_connections(&self) {
        let _ = self.inner.update_connections();
    }
}

/// A typed subscriber.
pub struct Subscriber<T: ZeroCopySend + std::fmt::Debug + 'static> {
    inner: iceoryx2::port::subscriber::Subscriber<Svc, T, ()>,
    service: String,
}

impl<T: ZeroCopySend + std::fmt::Debug + 'static> Subscriber<T> {
    /// The oldest unread sample, if any (non-blocking).
    pub fn receive(&self) -> Result<Option<Sample<T>>, TransportError> {
        self.inner.receive().map_err(|e| TransportError::Receive {
            service: self.service.clone(),
            source: boxed(e),
        })
    }
}

type LoanedSlice<H> =
    iceoryx2::sample_mut_uninit::SampleMutUninit<Svc, [std::mem::MaybeUninit<f64>], H>;

/// A version 3 publisher: user header `H`, then `f64` values written
/// straight into shared memory. Like [`Publisher`], it loans its next
/// sample ahead, of the length just sent.
pub struct SlicePublisher<H: ZeroCopySend + std::fmt::Debug + 'static> {
    // Declared first: a loaned sample goes back before its publisher.
    ahead: std::cell::RefCell<Option<LoanedSlice<H>>>,
    inner: iceoryx2::port::publisher::Publisher<Svc, [f64], H>,
    service: String,
}

impl<H: ZeroCopySend + std::fmt::Debug + Copy + Default + 'static> SlicePublisher<H> {
    /// Sends `head` with the values of `parts`, one after the other;
    /// returns the number of subscribers reached.
    pub fn send(&self, head: &H, parts: &[&[f64]]) -> Result<usize, TransportError> {
        let err = |source: Source| TransportError::Send {
            service: self.service.clone(),
            source,
        };
        let n: usize = parts.iter().map(|p| p.len()).sum();
        let loaned = self.ahead.borrow_mut().take();
        let mut sample = match loaned {
            Some(s) if s.payload().len() == n => s,
            _ => self.inner.loan_slice_uninit(n).map_err(|e| err(boxed(e)))?,
        };
        *sample.user_header_mut() = *head;
        let out = sample.payload_mut();
        let mut at = 0;
        for part in parts {
            for (slot, v) in out[at..at + part.len()].iter_mut().zip(part.iter()) {
                slot.write(*v);
            }
            at += part.len();
        }
        // SAFETY: every one of the n values was written just above.
        let sample = unsafe { sample.assume_init() };
        let reached = sample.send().map_err(|e| err(boxed(e)))?;
        // A failed loan ahead is not an error: the next send loans again
        // and reports it then.
        *self.ahead.borrow_mut() = self.inner.loan_slice_uninit(n).ok();
        Ok(reached)
    }

    /// Delivers the history to subscribers that connected since the last send.
    pub fn update_connections(&self) {
        let _ = self.inner.update_connections();
    }

    /// Touches the sample loaned ahead (its header and payload), so the
    /// next send finds its cache lines in this core's cache.
    pub fn warm(&self) {
        if let Some(s) = self.ahead.borrow_mut().as_mut() {
            *s.user_header_mut() = H::default();
            for slot in s.payload_mut().iter_mut() {
                slot.write(0.0);
            }
        }
    }
}

/// A version 3 subscriber.
pub struct SliceSubscriber<H: ZeroCopySend + std::fmt::Debug + 'static> {
    inner: iceoryx2::port::subscriber::Subscriber<Svc, [f64], H>,
    service: String,
}

impl<H: ZeroCopySend + std::fmt::Debug + 'static> SliceSubscriber<H> {
    /// Whether a sample waits, without taking it (reads the queue's
    /// state: warms its cache lines).
    pub fn has_samples(&self) -> bool {
        self.inner.has_samples().unwrap_or(false)
    }

    /// The oldest unread sample, if any (non-blocking).
    pub fn receive(&self) -> Result<Option<SliceSample<H>>, TransportError> {
        self.inner.receive().map_err(|e| TransportError::Receive {
            service: self.service.clone(),
            source: boxed(e),
        })
    }
}

/// Publishes the plant's states in its protocol version's layout.
pub struct StateWriter {
    sized: Option<SlicePublisher<StateHead>>,
    legacy: Option<Publisher<LegacyStateMsg>>,
}

impl StateWriter {
    /// Sends `msg` on the services of its header's version; returns the
    /// number of subscribers reached.
    pub fn send(&self, msg: &StateMsg) -> Result<usize, TransportError> {
        match (&self.sized, &self.legacy) {
            (_, Some(l)) if msg.header.is_legacy() => l.send(&msg.to_legacy()),
            (Some(s), _) if !msg.header.is_legacy() => s.send(&msg.head(), &[&msg.x]),
            _ => Err(TransportError::Protocol(ProtocolError::Version {
                got: msg.header.version,
            })),
        }
    }

    /// Delivers the history to subscribers that connected since the last send.
    pub fn update_connections(&self) {
        if let Some(s) = &self.sized {
            s.update_connections();
        }
        if let Some(l) = &self.legacy {
            l.update_connections();
        }
    }

    /// [`SlicePublisher::warm`] of the version 3 service.
    pub fn warm(&self) {
        if let Some(s) = &self.sized {
            s.warm();
        }
    }
}

/// Receives the states of a plant of any version (the version 3 service
/// first, then the version 1/2 one: a loop has one plant).
pub struct StateReader {
    sized: SliceSubscriber<StateHead>,
    legacy: Subscriber<LegacyStateMsg>,
}

impl StateReader {
    /// Copies the oldest unread state into `msg` (its buffers are reused);
    /// `false` when there is none.
    pub fn receive_into(&self, msg: &mut StateMsg) -> Result<bool, TransportError> {
        if let Some(s) = self.sized.receive()? {
            msg.fill(s.user_header(), s.payload());
            return Ok(true);
        }
        if let Some(s) = self.legacy.receive()? {
            msg.fill_legacy(&s);
            return Ok(true);
        }
        Ok(false)
    }

    /// The oldest unread state, if any.
    pub fn receive(&self) -> Result<Option<StateMsg>, TransportError> {
        let mut m = StateMsg::default();
        Ok(self.receive_into(&mut m)?.then_some(m))
    }
}

/// The controller's inputs, in the layout of each plant's version.
pub struct InputWriter {
    sized: SlicePublisher<InputHead>,
    legacy: Publisher<LegacyInputMsg>,
}

impl InputWriter {
    /// Sends input `(head, u)` on the services of its header's version.
    pub fn send_parts(&self, head: &InputHead, u: &[f64]) -> Result<usize, TransportError> {
        if head.header.is_legacy() {
            self.legacy.send(&crate::protocol::legacy_input(head, u))
        } else {
            self.sized.send(head, &[u])
        }
    }

    pub fn send(&self, msg: &InputMsg) -> Result<usize, TransportError> {
        self.send_parts(&msg.head(), &msg.u)
    }
}

/// The plant's inputs (of its version, or of both layouts for the bridge).
pub struct InputReader {
    sized: Option<SliceSubscriber<InputHead>>,
    legacy: Option<Subscriber<LegacyInputMsg>>,
}

impl InputReader {
    /// Reads the version 3 queue's state without taking a sample.
    pub fn warm(&self) -> bool {
        self.sized
            .as_ref()
            .is_some_and(SliceSubscriber::has_samples)
    }

    /// Copies the oldest unread input into `msg`; `false` when there is none.
    pub fn receive_into(&self, msg: &mut InputMsg) -> Result<bool, TransportError> {
        if let Some(sub) = &self.sized {
            if let Some(s) = sub.receive()? {
                msg.fill(s.user_header(), s.payload());
                return Ok(true);
            }
        }
        if let Some(sub) = &self.legacy {
            if let Some(s) = sub.receive()? {
                msg.fill_legacy(&s);
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// The oldest unread input, if any.
    pub fn receive(&self) -> Result<Option<InputMsg>, TransportError> {
        let mut m = InputMsg::default();
        Ok(self.receive_into(&mut m)?.then_some(m))
    }
}

/// The estimator's gains.
pub struct GainWriter(SlicePublisher<GainHead>);

impl GainWriter {
    pub fn send(&self, msg: &GainMsg) -> Result<usize, TransportError> {
        self.0.send(&msg.head(), &[&msg.l, &msg.dither_std])
    }

    /// Delivers the history to subscribers that connected since the last send.
    pub fn update_connections(&self) {
        self.0.update_connections();
    }
}

/// The plant's limits.
pub struct LimitsWriter(SlicePublisher<LimitsHead>);

impl LimitsWriter {
    pub fn send(&self, msg: &LimitsMsg) -> Result<usize, TransportError> {
        self.0.send(&msg.head(), &[&msg.state, &msg.input])
    }
}

/// The limits the plant announced.
pub struct LimitsReader(SliceSubscriber<LimitsHead>);

impl LimitsReader {
    /// The newest limits received since the last call, if any.
    pub fn latest(&self) -> Result<Option<LimitsMsg>, TransportError> {
        let mut out = None;
        while let Some(s) = self.0.receive()? {
            let mut m = LimitsMsg::default();
            m.fill(s.user_header(), s.payload());
            out = Some(m);
        }
        Ok(out)
    }
}

/// The controller's view of the gains.
pub struct GainReader(SliceSubscriber<GainHead>);

impl GainReader {
    /// The oldest unread gain, if any.
    pub fn receive(&self) -> Result<Option<GainMsg>, TransportError> {
        Ok(self.0.receive()?.map(|s| {
            let mut m = GainMsg::default();
            m.fill(s.user_header(), s.payload());
            m
        }))
    }
}

/// Wakes the listeners of one event service.
pub struct Notifier {
    inner: iceoryx2::port::notifier::Notifier<Svc>,
    service: String,
}

impl Notifier {
    fn new(svc: &EventService, service: &str) -> Result<Self, TransportError> {
        svc.notifier_builder()
            .create()
            .map(|n| Notifier {
                inner: n,
                service: service.to_string(),
            })
            .map_err(|e| TransportError::Port {
                hint: diagnose_port(),
                what: "notifier",
                service: service.to_string(),
                source: boxed(e),
            })
    }

    pub fn notify(&self) -> Result<(), TransportError> {
        self.inner
            .notify()
            .map(|_| ())
            .map_err(|e| TransportError::Send {
                service: self.service.clone(),
                source: boxed(e),
            })
    }
}

/// Waits on an iceoryx2 listener until CLOCK_MONOTONIC `deadline_ns` at
/// most, then consumes its pending notifications; `Ok(true)` if one came.
///
/// iceoryx2's own `timed_wait` cannot be used for a deadline: on Linux its
/// timeout is a socket receive timeout counted in scheduler ticks, and a
/// 10 us wait measured here returned after 8 ms (any timeout up to 3 ms
/// did). This waits on the listener's file descriptor with `ppoll`, whose
/// timeout is a high-resolution timer (subject to the timer slack: set it
/// to 1 ns, [`crate::clock::set_timer_slack_ns`]), overshooting by
/// 25-60 us on this VM. Public for plants written directly on iceoryx2
/// (examples/external_plant.rs).
pub fn wait_listener_until(
    listener: &iceoryx2::port::listener::Listener<Svc>,
    deadline_ns: u64,
) -> Result<bool, Source> {
    use iceoryx2_bb_posix::file_descriptor::FileDescriptorBased;
    let left = deadline_ns.saturating_sub(crate::clock::now_ns());
    if left > 0 {
        // SAFETY: the descriptor stays open while the listener lives; ppoll
        // only reads it.
        let fd = unsafe { listener.file_descriptor().native_handle() };
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        let ts = libc::timespec {
            tv_sec: (left / 1_000_000_000) as libc::time_t,
            tv_nsec: (left % 1_000_000_000) as libc::c_long,
        };
        // SAFETY: one valid pollfd, a valid timespec, no signal mask.
        let rc = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
        if rc < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() != std::io::ErrorKind::Interrupted {
                return Err(Box::new(e));
            }
        }
    }
    listener.try_wait(|_| {}).map(|n| n > 0).map_err(boxed)
}

/// Blocks until a notifier of its event service fires.
pub struct Listener {
    inner: iceoryx2::port::listener::Listener<Svc>,
    service: String,
}

impl Listener {
    fn new(svc: &EventService, service: &str) -> Result<Self, TransportError> {
        svc.listener_builder()
            .create()
            .map(|l| Listener {
                inner: l,
                service: service.to_string(),
            })
            .map_err(|e| TransportError::Port {
                hint: diagnose_port(),
                what: "listener",
                service: service.to_string(),
                source: boxed(e),
            })
    }

    /// Waits up to `timeout` for a notification (consuming all pending
    /// ones); `Ok(true)` if one came, `Ok(false)` on timeout or signal.
    pub fn wait(&self, timeout: Duration) -> Result<bool, TransportError> {
        match self.inner.timed_wait(|_| {}, timeout) {
            Ok(n) => Ok(n > 0),
            Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(false),
            Err(e) => Err(TransportError::Receive {
                service: self.service.clone(),
                source: boxed(e),
            }),
        }
    }

    /// Waits until CLOCK_MONOTONIC `deadline_ns` at most for a notification
    /// (consuming all pending ones); `Ok(true)` if one came. See
    /// [`wait_listener_until`].
    pub fn wait_until(&self, deadline_ns: u64) -> Result<bool, TransportError> {
        wait_listener_until(&self.inner, deadline_ns).map_err(|source| TransportError::Receive {
            service: self.service.clone(),
            source,
        })
    }
}

/// The live iceoryx2 nodes of loop `loop_name` in this process's domain
/// (by node name, `stabilizer-LOOP-ROLE`).
pub fn live_nodes(loop_name: &str) -> Vec<String> {
    use iceoryx2::node::NodeView;
    let prefix = format!("stabilizer-{loop_name}-");
    let mut out = Vec::new();
    let Ok(config) = domain_config() else {
        return Vec::new();
    };
    let _ = Node::<Svc>::list(config, |state| {
        if let NodeState::Alive(view) = state {
            if let Some(d) = view.details() {
                let name = d.name().to_string();
                if name.starts_with(&prefix) {
                    out.push(name);
                }
            }
        }
        CallbackProgression::Continue
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::{Header, PROTOCOL_VERSION, StateMsg};

    /// No two (domain, user) pairs share a prefix, and none is a prefix of
    /// another's (iceoryx2 lists its files by prefix).
    #[test]
    fn prefixes_of_domains_and_users_never_overlap() {
        let domains = [
            None,
            Some("a"),
            Some("a-u1"),
            Some("a-u10"),
            Some("u1"),
            Some("lab"),
        ];
        let uids = [0, 1, 10, 1001, 100];
        let mut all = Vec::new();
        for d in domains {
            for u in uids {
                all.push(domain_prefix(d, u));
            }
        }
        for (i, a) in all.iter().enumerate() {
            for (j, b) in all.iter().enumerate() {
                if i != j {
                    assert!(!b.starts_with(a.as_str()), "{a} is a prefix of {b}");
                }
            }
        }
        assert_eq!(domain_prefix(None, 1001), "iox2.u1001_");
        assert_eq!(domain_prefix(Some("lab"), 0), "lab.u0_");
        for bad in ["", "a_b", "a.b", "iox2", &"x".repeat(33)] {
            assert!(validate_domain(bad).is_err(), "{bad}");
        }
    }

    /// The user's config: root path in the private directory, prefix with
    /// the user id, as `ipc-config --toml` writes it for other languages.
    #[test]
    fn the_user_config_is_private_and_round_trips_as_toml() {
        let c = user_config(Some("lab")).unwrap();
        let root = c.global.root_path().to_string();
        assert!(root.ends_with("/iceoryx2/"), "{root}");
        crate::files::verify_private_dir(std::path::Path::new(&root)).unwrap();
        let uid = crate::files::current_uid();
        assert_eq!(c.global.prefix.to_string(), format!("lab.u{uid}_"));
        let text = user_config_toml(Some("lab")).unwrap();
        let back: Config = toml::from_str(&text).unwrap();
        assert_eq!(back.global.root_path().to_string(), root);
        assert_eq!(back.global.prefix.to_string(), format!("lab.u{uid}_"));
    }

    /// An open cut short by a signal is tried again; any other failure is
    /// returned at once, and the retries are bounded.
    #[test]
    fn an_interrupted_open_is_tried_again_and_other_errors_are_not() {
        let name = format!("unit-retry-{}", std::process::id());
        let t = Transport::open(&name, Role::Plant).unwrap();
        let interrupted = |e: &&str| *e == "interrupt";
        let mut calls = 0;
        let r = retry_interrupted(
            &t.node,
            || {
                calls += 1;
                if calls < 3 {
                    Err("interrupt")
                } else {
                    Ok(calls)
                }
            },
            interrupted,
        );
        assert_eq!(r, Ok(3));
        let mut calls = 0;
        let r: Result<(), _> = retry_interrupted(
            &t.node,
            || {
                calls += 1;
                Err("denied")
            },
            interrupted,
        );
        assert_eq!((r, calls), (Err("denied"), 1));
        let mut calls = 0;
        let r: Result<(), _> = retry_interrupted(
            &t.node,
            || {
                calls += 1;
                Err("interrupt")
            },
            interrupted,
        );
        assert_eq!((r, calls), (Err("interrupt"), OPEN_RETRIES + 1));
    }

    /// The publisher loans its next sample ahead of time: every message
    /// still arrives once, in order, with its own contents.
    #[test]
    fn samples_loaned_ahead_arrive_in_order_with_their_contents() {
        let name = format!("unit-loan-{}", std::process::id());
        let plant = Transport::open(&name, Role::Plant).unwrap();
        let controller = Transport::open(&name, Role::Controller).unwrap();
        let sub = controller.state_subscriber(256).unwrap();
        let publisher = plant.state_publisher(PROTOCOL_VERSION, 3).unwrap();
        for step in 0..200_u64 {
            let x = [step as f64, -(step as f64), 0.5];
            let msg = StateMsg::new(Header::new(3, 3, step, step + 1, 0), 1_000_000, 0, 7, &x);
            assert_eq!(publisher.send(&msg).unwrap(), 1);
            if step % 50 == 49 {
                for want in step - 49..=step {
                    let got: StateMsg = sub.receive().unwrap().expect("a sample per send");
                    assert_eq!(got.header.step, want);
                    assert_eq!(got.x[0], want as f64);
                    assert_eq!(got.x[1], -(want as f64));
                    assert_eq!(got.session, 7);
                }
                assert!(sub.receive().unwrap().is_none(), "nothing sent twice");
            }
        }
    }
}
