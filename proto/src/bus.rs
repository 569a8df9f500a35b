//! How frames travel: one Zenoh session per process, the run-id handshake, "latest value"
//! queryables for late joiners, heartbeats, and the accounting of rejected frames. The only
//! module of `proto` that does I/O; every process uses it, so the three agree on it.
//!
//! Calls use zenoh's blocking `wait()` from plain threads: zenoh runs its own runtime, and the
//! numeric work (env steps, updates, rebuilds) stays on the callers' threads.

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use zenoh::Wait;
use zenoh::qos::CongestionControl;

use crate::keys;
use crate::telemetry;
use crate::wire::{self, Body, Heartbeat, Role, RunId, WireError};

pub use zenoh::Session;

/// How a process reaches the others.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Link {
    /// Accept connections here (the learner: it is the router, so one host needs no zenohd).
    Listen(Vec<String>),
    /// Dial these endpoints (a learner started with `--listen`, or a zenohd router); redialled
    /// for as long as the process lives.
    Connect(Vec<String>),
}

#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("zenoh config {path}: {msg}")]
    ConfigFile { path: String, msg: String },
    #[error("zenoh config key {key} = {value}: {msg}")]
    Config { key: &'static str, value: String, msg: String },
    #[error("cannot open the zenoh session ({link:?}): {msg}")]
    Open { link: Link, msg: String },
    #[error("cannot declare {what} on {key}: {msg}")]
    Declare { what: &'static str, key: String, msg: String },
    #[error("cannot encode a {kind} frame: {source}")]
    Encode { kind: &'static str, source: WireError },
    #[error("publishing on {key}: {msg}")]
    Put { key: String, msg: String },
    #[error("no learner answered on {key} within {waited_s:.0} s")]
    NoRun { key: String, waited_s: f64 },
    #[error(
        "{path} holds the placeholder password from the repository; run deploy/zenoh/gen-credentials.sh and use the files it writes"
    )]
    Placeholder { path: String },
}

/// What the committed deploy/zenoh/client.json5 holds instead of a password.
pub const PLACEHOLDER_PASSWORD: &str = "GENERATE-ME-WITH-gen-credentials.sh";

/// Refuses a config, or the router's credential file it names, that still holds the
/// repository's placeholder: a committed password is no password.
fn refuse_placeholder(cfg: &zenoh::Config, path: &Path) -> Result<(), BusError> {
    let placeholder = |text: &str| text.contains(PLACEHOLDER_PASSWORD);
    if cfg.get_json("transport/auth/usrpwd/password").is_ok_and(|p| placeholder(&p)) {
        return Err(BusError::Placeholder { path: path.display().to_string() });
    }
    if let Ok(file) = cfg.get_json("transport/auth/usrpwd/dictionary_file") {
        // A JSON string; a path needs no escapes worth decoding here.
        let file = file.trim().trim_matches('"');
        if std::fs::read_to_string(file).is_ok_and(|t| placeholder(&t)) {
            return Err(BusError::Placeholder { path: file.to_string() });
        }
    }
    Ok(())
}

fn set(cfg: &mut zenoh::Config, key: &'static str, value: String) -> Result<(), BusError> {
    cfg.insert_json5(key, &value).map_err(|e| BusError::Config { key, value, msg: e.to_string() })
}

fn json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items.iter().map(|e| format!("{e:?}")).collect();
    format!("[{}]", quoted.join(","))
}

/// Opens the session. `config_file` (a zenoh JSON5 config: TLS, credentials, several hosts) is
/// the base; the link given on the command line and the settings this system relies on (no
/// multicast scouting, redial forever, fast retries) are applied on top of it.
pub fn open(link: &Link, config_file: Option<&Path>) -> Result<Session, BusError> {
    let mut cfg = match config_file {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|e| BusError::ConfigFile { path: path.display().to_string(), msg: e.to_string() })
            .and_then(|cfg| refuse_placeholder(&cfg, path).map(|_| cfg))?,
        None => zenoh::Config::default(),
    };
    // Processes find each other through the endpoints they are given, never by multicast:
    // two runs on one LAN must not merge.
    set(&mut cfg, "scouting/multicast/enabled", "false".into())?;
    match link {
        Link::Listen(endpoints) => {
            set(&mut cfg, "mode", r#""router""#.into())?;
            set(&mut cfg, "listen/endpoints", json_list(endpoints))?;
        }
        Link::Connect(endpoints) => {
            set(&mut cfg, "mode", r#""client""#.into())?;
            set(&mut cfg, "connect/endpoints", json_list(endpoints))?;
            // Start without the learner and redial it whenever it goes away: the actors of a
            // restarted learner must come back on their own.
            set(&mut cfg, "connect/timeout_ms", "0".into())?;
            set(&mut cfg, "connect/exit_on_failure", "false".into())?;
            set(&mut cfg, "connect/retry", "{period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2}".into())?;
        }
    }
    // A client's first connection must succeed for `open` to return; processes may start in
    // any order, so keep trying (once connected, zenoh itself redials after a loss).
    let mut told = false;
    loop {
        match zenoh::open(cfg.clone()).wait() {
            Ok(session) => return Ok(session),
            Err(e) if matches!(link, Link::Connect(_)) => {
                if !told {
                    tracing::info!(link = ?link, "waiting for the endpoint to come up: {e}");
                    told = true;
                }
                std::thread::sleep(Duration::from_millis(200));
            }
            Err(e) => return Err(BusError::Open { link: link.clone(), msg: e.to_string() }),
        }
    }
}

/// Publishes frames of one run on one key; blocks rather than drops when the link is congested,
/// so back-pressure reaches the producer instead of silently losing data.
pub struct Sender {
    session: Session,
    run: RunId,
    key: String,
}

impl Sender {
    pub fn new(session: &Session, run: RunId, key: String) -> Self {
        Self { session: session.clone(), run, key }
    }

    /// Encodes and publishes; returns the frame size.
    pub fn send(&self, body: &Body) -> Result<usize, BusError> {
        let frame = wire::encode(self.run, body).map_err(|source| BusError::Encode { kind: body.kind(), source })?;
        let n = frame.len();
        self.put_raw(frame)?;
        Ok(n)
    }

    pub fn put_raw(&self, frame: Vec<u8>) -> Result<(), BusError> {
        metrics::counter!(telemetry::BYTES_SENT, "kind" => crate::keys::kind_of(&self.key)).increment(frame.len() as u64);
        self.session
            .put(&self.key, frame)
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| BusError::Put { key: self.key.clone(), msg: e.to_string() })
    }
}

/// A subscriber that queues up to `capacity` samples and then blocks zenoh's delivery, so a
/// slow reader back-pressures the senders instead of losing frames.
pub type Queue = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

pub fn queue(session: &Session, key: &str, capacity: usize) -> Result<Queue, BusError> {
    session.declare_subscriber(key).with(zenoh::handlers::FifoChannel::new(capacity)).wait().map_err(|e| BusError::Declare {
        what: "subscriber",
        key: key.into(),
        msg: e.to_string(),
    })
}

/// A subscriber that hands its callback every frame on `key` that decodes as a `kind` body of
/// run `run` (the rest is counted and dropped by [`accept`]); dropping it unsubscribes.
pub type Subscription = zenoh::pubsub::Subscriber<()>;

pub fn subscribe(
    session: &Session,
    key: &str,
    kind: &'static str,
    run: RunId,
    f: impl Fn(Body) + Send + Sync + 'static,
) -> Result<Subscription, BusError> {
    session
        .declare_subscriber(key)
        .callback(move |sample| {
            if let Some(body) = accept(kind, &payload(&sample), run) {
                f(body)
            }
        })
        .wait()
        .map_err(|e| BusError::Declare { what: "subscriber", key: key.into(), msg: e.to_string() })
}

/// Decodes a frame that arrived on `key`, expecting a body of `kind`. Anything else — foreign,
/// old, truncated, oversized, another run, another kind — is counted in
/// `ss_messages_rejected_total{key, reason}`, logged (sparsely) and dropped.
pub fn accept(kind: &'static str, payload: &[u8], run: RunId) -> Option<Body> {
    let (label, reason) = match wire::decode(payload, Some(run)) {
        Ok((_, body)) if body.kind() == kind => return Some(body),
        Ok((_, body)) => ("unexpected_kind", format!("a {} frame", body.kind())),
        Err(e) => (reason_label(&e), e.to_string()),
    };
    telemetry::rejected(kind, label, &reason);
    None
}

fn reason_label(e: &WireError) -> &'static str {
    match e {
        WireError::Truncated(_) => "truncated",
        WireError::Foreign(_) => "foreign",
        WireError::Schema { .. } => "schema",
        WireError::Oversized { .. } => "oversized",
        WireError::ForeignRun { .. } => "foreign_run",
        WireError::Malformed(_) => "malformed",
        WireError::Trailing(_) => "trailing",
        WireError::Encode(_) => "encode",
    }
}

/// Payload bytes of a sample (contiguous, copied only when zenoh holds them in fragments).
pub fn payload(sample: &zenoh::sample::Sample) -> Vec<u8> {
    sample.payload().to_bytes().into_owned()
}

/// The run this process joins: `given`, or the first learner that answers on
/// [`keys::ANY_HELLO`], asking again until `wait` has passed.
pub fn discover_run(session: &Session, given: Option<RunId>, wait: Duration) -> Result<RunId, BusError> {
    if let Some(run) = given {
        return Ok(run);
    }
    let start = Instant::now();
    let mut told = false;
    loop {
        if let Some((run, _)) = fetch(session, keys::ANY_HELLO, None, Duration::from_millis(500)) {
            return Ok(run);
        }
        if start.elapsed() > wait {
            return Err(BusError::NoRun { key: keys::ANY_HELLO.into(), waited_s: start.elapsed().as_secs_f64() });
        }
        if !told {
            tracing::info!(key = keys::ANY_HELLO, "waiting for a learner to answer");
            told = true;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// The env and network shapes the learner of `run` announces, asking again until `wait` has
/// passed (a learner answers its hello key from its first moment).
pub fn announced(session: &Session, run: RunId, wait: Duration) -> Result<wire::Hello, BusError> {
    let key = keys::hello(run);
    let start = Instant::now();
    loop {
        if let Some((_, Body::Hello(hello))) = fetch(session, &key, Some(run), Duration::from_millis(500)) {
            return Ok(hello);
        }
        if start.elapsed() > wait {
            return Err(BusError::NoRun { key, waited_s: start.elapsed().as_secs_f64() });
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Asks the queryables on `key` and returns the first reply that decodes (of run `run`, when
/// given). Undecodable replies are counted like any rejected frame.
pub fn fetch(session: &Session, key: &str, run: Option<RunId>, timeout: Duration) -> Option<(RunId, Body)> {
    let replies = session.get(key).timeout(timeout).wait().ok()?;
    while let Ok(reply) = replies.recv() {
        let Ok(sample) = reply.result() else { continue };
        match wire::decode(&payload(sample), run) {
            Ok(found) => return Some(found),
            Err(e) => telemetry::rejected("reply", reason_label(&e), &e.to_string()),
        }
    }
    None
}

/// The newest frame on a key, served to late joiners from a queryable.
pub struct Latest {
    frame: Arc<Mutex<Option<Vec<u8>>>>,
    _queryable: zenoh::query::Queryable<()>,
}

impl Latest {
    pub fn serve(session: &Session, key: String) -> Result<Self, BusError> {
        let frame: Arc<Mutex<Option<Vec<u8>>>> = Arc::new(Mutex::new(None));
        let shared = Arc::clone(&frame);
        let reply_key = key.clone();
        let queryable = session
            .declare_queryable(&key)
            .callback(move |query| {
                let current = shared.lock().ok().and_then(|f| f.clone());
                if let Some(bytes) = current {
                    if let Err(e) = query.reply(&reply_key, bytes).wait() {
                        tracing::debug!(key = %reply_key, "reply failed: {e}");
                    }
                }
            })
            .wait()
            .map_err(|e| BusError::Declare { what: "queryable", key, msg: e.to_string() })?;
        Ok(Self { frame, _queryable: queryable })
    }

    pub fn set(&self, frame: Vec<u8>) {
        if let Ok(mut f) = self.frame.lock() {
            *f = Some(frame);
        }
    }
}

/// Publishes a heartbeat every second until the returned guard is dropped.
pub struct HeartbeatGuard {
    stop: Arc<std::sync::atomic::AtomicBool>,
}

impl Drop for HeartbeatGuard {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

pub fn heartbeat(session: &Session, run: RunId, role: Role, id: u32) -> HeartbeatGuard {
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = Arc::clone(&stop);
    let sender = Sender::new(session, run, keys::heartbeat(run, role, id));
    let start = Instant::now();
    std::thread::spawn(move || {
        while !flag.load(std::sync::atomic::Ordering::Relaxed) {
            let body = Body::Heartbeat(Heartbeat { role, id, uptime_s: start.elapsed().as_secs_f64() });
            if let Err(e) = sender.send(&body) {
                tracing::debug!("heartbeat: {e}");
            }
            std::thread::sleep(Duration::from_secs(1));
        }
    });
    HeartbeatGuard { stop }
}
