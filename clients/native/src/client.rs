//! The client side of protocol/SPEC.md: one trainee of one session (the Rust twin of
//! `clients/sdk.py`'s `TraineeClient`).
//!
//! `Client::open` opens a Zenoh session (client mode, multicast scouting off, connecting to the
//! given endpoints; or as a JSON5 config says, so usrpwd / TLS / mTLS work), declares the
//! subscribers on the trainee's wrench key, the session's state and error keys, the pose
//! publisher, and then (last, SPEC §7) the presence token. Received messages are decoded in
//! Zenoh's threads and kept latest-wins behind a mutex: nothing calls back into the user.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use prost::Message;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::{Config, Session, Wait};

use crate::pb;

/// Schema version every message carries (SPEC §4).
pub const SCHEMA_VERSION: u32 = 1;
/// The embedded server's default endpoint (SPEC §1).
pub const DEFAULT_CONNECT: &str = "tcp/127.0.0.1:7447";
/// Largest server output this client accepts (SPEC §8: clients should accept up to 64 KiB).
pub const MAX_OUTPUT_BYTES: usize = 64 * 1024;
/// Errors kept until read (oldest dropped first).
const ERROR_HISTORY: usize = 256;
/// Round trips kept for the latency figures.
const LATENCY_HISTORY: usize = 8192;
/// At most one automatic re-join per this interval.
const REJOIN_INTERVAL: Duration = Duration::from_millis(500);

/// What went wrong, with a message that says what to do.
#[derive(Debug, Clone, PartialEq)]
pub enum ClientError {
    /// A bad argument: a name outside SPEC §2, a pose that fails the server's checks, a bad config.
    InvalidArgument(String),
    /// Zenoh could not open the session (nothing listens, refused credentials or certificates).
    Connect(String),
    /// No server answered in time.
    Timeout(String),
    /// The server refused (a Join with `accepted = false`).
    Refused(String),
    /// The server answered with something this client cannot decode, or a Zenoh error reply.
    Protocol(String),
    /// The client is closed.
    Closed(String),
    /// Zenoh failed after the session was open.
    Zenoh(String),
}

impl std::fmt::Display for ClientError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (ClientError::InvalidArgument(m)
        | ClientError::Connect(m)
        | ClientError::Timeout(m)
        | ClientError::Refused(m)
        | ClientError::Protocol(m)
        | ClientError::Closed(m)
        | ClientError::Zenoh(m)) = self;
        f.write_str(m)
    }
}

impl std::error::Error for ClientError {}

pub type Result<T> = std::result::Result<T, ClientError>;

/// How to open a client.
#[derive(Debug, Clone)]
pub struct Options {
    pub session: String,
    pub trainee: String,
    /// Endpoints of the server or of a zenohd router; empty: the config's, or [`DEFAULT_CONNECT`].
    pub connect: Vec<String>,
    /// A Zenoh JSON5 config: a file path, or the JSON5 text itself (starts with `{`).
    pub zenoh_config: Option<String>,
    /// "client" (default) or "peer".
    pub mode: Option<String>,
    /// Sent in the Join.
    pub client_name: String,
    /// Congestion control DROP (live VR) instead of BLOCK (scripted clients, tests). SPEC §1.
    pub drop_when_congested: bool,
    /// Re-join by itself when the server answers STALE_SEQUENCE (SPEC §6): a restart of the
    /// server, another client of the same trainee or a jumped seq locked this trainee out.
    pub auto_rejoin: bool,
    /// Periodic WrenchOuts per second asked for in every Join (`Join.wrench_rate_hz`, SPEC §4):
    /// 0 = the session's default (`runtime.wrench_every_ticks`); else the server grants the nearest
    /// whole number of ticks within [1 / (1000 dt), 1 / dt] Hz and refuses a Join outside it.
    /// Must be finite and >= 0 (checked by `open` and [`Client::set_wrench_rate_hz`]).
    pub wrench_rate_hz: f64,
    /// Subscribe to the session's SessionState (default true: a headset draws the payload from it).
    /// Without it the client gets no states (`latest_state` stays empty) and, when nothing else
    /// subscribes or records, the server builds none for the session (SPEC §4 SessionState).
    pub subscribe_state: bool,
}

impl Options {
    pub fn new(session: &str, trainee: &str) -> Self {
        Options {
            session: session.to_string(),
            trainee: trainee.to_string(),
            connect: Vec::new(),
            zenoh_config: None,
            mode: None,
            client_name: "cocarry-native".to_string(),
            drop_when_congested: false,
            auto_rejoin: true,
            wrench_rate_hz: 0.0,
            subscribe_state: true,
        }
    }
}

/// A name of SPEC §2: 1-64 characters of `[A-Za-z0-9_.-]`, starting with a letter or a digit.
pub fn check_name(name: &str, what: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && name.chars().next().is_some_and(|c| c.is_ascii_alphanumeric())
        && name.chars().all(|c| c.is_ascii_alphanumeric() || "_.-".contains(c));
    if ok {
        Ok(())
    } else {
        Err(ClientError::InvalidArgument(format!(
            "{what} name {name:?} is not valid: use 1-64 characters of A-Z a-z 0-9 _ . - starting with a letter or a digit"
        )))
    }
}

/// A periodic WrenchOut rate a Join may ask for: finite and >= 0 (0 = the session's default). The
/// upper bound (1 / dt) is the server's to check: it depends on the session's physics step.
pub fn check_wrench_rate(hz: f64) -> Result<()> {
    if hz.is_finite() && hz >= 0.0 {
        Ok(())
    } else {
        Err(ClientError::InvalidArgument(format!(
            "wrench rate {hz} Hz is not valid: it must be finite and >= 0 (0 = the session's default; \
             the server grants at most 1 / dt, 1000 Hz at dt = 1 ms)"
        )))
    }
}

/// Key expressions of SPEC §2.
pub mod keys {
    pub fn handle(session: &str, trainee: &str) -> String {
        format!("cocarry/v1/{session}/{trainee}/handle")
    }
    pub fn wrench(session: &str, trainee: &str) -> String {
        format!("cocarry/v1/{session}/{trainee}/wrench")
    }
    pub fn join(session: &str, trainee: &str) -> String {
        format!("cocarry/v1/{session}/{trainee}/join")
    }
    pub fn state(session: &str) -> String {
        format!("cocarry/v1/{session}/state")
    }
    pub fn error(session: &str) -> String {
        format!("cocarry/v1/{session}/error")
    }
    pub fn status(session: &str) -> String {
        format!("cocarry/v1/{session}/status")
    }
    pub fn config(session: &str) -> String {
        format!("cocarry/v1/{session}/config")
    }
    pub fn presence(session: &str, trainee: &str) -> String {
        format!("cocarry/v1/@presence/{session}/{trainee}")
    }
    pub fn servers_of(session: &str) -> String {
        format!("cocarry/v1/@servers/*/{session}")
    }
}

/// Unix-epoch nanoseconds on a steady clock: the wall clock read once at start, plus a
/// monotonic elapsed time (SPEC §5's recommendation), so it never goes backwards.
pub fn now_ns() -> i64 {
    use std::sync::OnceLock;
    static ANCHOR: OnceLock<(Instant, i64)> = OnceLock::new();
    let (t0, wall0) = ANCHOR.get_or_init(|| {
        let wall = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as i64).unwrap_or(0);
        (Instant::now(), wall)
    });
    wall0 + t0.elapsed().as_nanos() as i64
}

/// A handle pose in the station frame (SPEC §3): position in m, unit quaternion (w, x, y, z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandPose {
    pub position: [f64; 3],
    pub orientation_wxyz: [f64; 4],
    pub tracking_valid: bool,
}

/// The server's own checks of a HandlePose's numbers (SPEC §4, §8), run before sending so a bad
/// pose is caught at the source. Returns the ErrorCode the server would answer and its message.
pub fn validate_pose(pose: &HandPose) -> std::result::Result<(), (pb::ErrorCode, String)> {
    let all = pose.position.iter().chain(pose.orientation_wxyz.iter());
    if all.clone().any(|v| !v.is_finite()) {
        return Err((
            pb::ErrorCode::ErrorNotFinite,
            "the pose has a NaN or an infinite number: when tracking is lost, send the last good pose with tracking_valid = false".into(),
        ));
    }
    let norm = pose.orientation_wxyz.iter().map(|v| v * v).sum::<f64>().sqrt();
    if (norm - 1.0).abs() > 1e-3 {
        return Err((
            pb::ErrorCode::ErrorNonUnitQuaternion,
            format!("the orientation's norm is {norm:.6}, not 1 (within 1e-3): normalize it and check the (w, x, y, z) order"),
        ));
    }
    let r = pose.position.iter().map(|v| v * v).sum::<f64>().sqrt();
    if r > 100.0 {
        return Err((
            pb::ErrorCode::ErrorOutOfRange,
            format!("the position is {r:.3} m from the station origin (at most 100 m): send metres in the station frame"),
        ));
    }
    Ok(())
}

/// Round-trip figures (pose sent -> first WrenchOut answering it, on this client's clock).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Latency {
    pub count: u64,
    pub last_ms: f64,
    pub mean_ms: f64,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

/// Counters of what this client sent and received.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Counters {
    pub poses_sent: u64,
    pub wrenches_received: u64,
    pub states_received: u64,
    pub errors_received: u64,
    pub undecodable: u64,
    pub rejoins: u64,
    pub last_seq: u64,
}

#[derive(Default)]
struct Shared {
    latest_wrench: Option<(pb::WrenchOut, Instant)>,
    latest_state: Option<(pb::SessionState, Instant)>,
    errors: VecDeque<pb::Error>,
    round_trips_ns: VecDeque<i64>,
    last_answered_seq: Option<u64>,
    answers_total: u64,
    wrenches: u64,
    states: u64,
    errors_total: u64,
    undecodable: u64,
    join_reply: Option<pb::JoinReply>,
}

struct Inner {
    session: String,
    trainee: String,
    role: pb::Role,
    client_name: String,
    created_ns: i64,
    shared: Mutex<Shared>,
    changed: Condvar,
    rejoins: AtomicU64,
    rejoin_running: AtomicBool,
    last_rejoin_ns: AtomicI64,
    auto_rejoin: bool,
    /// The rate every Join asks for (f64 bits; the re-join thread reads it too).
    wrench_rate_bits: AtomicU64,
}

impl Inner {
    fn lock(&self) -> MutexGuard<'_, Shared> {
        // a poisoned lock only means a panic in another thread while holding it; the data is plain
        self.shared.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// One trainee's connection to one cocarry session.
pub struct Client {
    inner: Arc<Inner>,
    zenoh: Option<Session>,
    publisher: Option<Publisher<'static>>,
    subscribers: Vec<Subscriber<()>>,
    token: Option<zenoh::liveliness::LivelinessToken>,
    seq: u64,
    sent: u64,
    connect: Vec<String>,
}

/// The Zenoh config of a cocarry client (mirrors `clients/sdk.py`'s `client_config`).
pub fn client_config(connect: &[String], mode: Option<&str>, zenoh_config: Option<&str>) -> Result<Config> {
    if let Some(m) = mode {
        if m != "client" && m != "peer" {
            return Err(ClientError::InvalidArgument(format!("mode must be \"client\" or \"peer\", got {m:?}")));
        }
    }
    let bad = |what: &str, e: zenoh::Error| ClientError::InvalidArgument(format!("zenoh config {what}: {e}"));
    let mut conf = match zenoh_config {
        Some(text) if text.trim_start().starts_with('{') => {
            let c = Config::from_json5(text).map_err(|e| bad("(JSON5 text)", e))?;
            check_file_mode(&c, mode, "(JSON5 text)")?;
            c
        }
        Some(path) => {
            let c = Config::from_file(path).map_err(|e| bad(path, e))?;
            check_file_mode(&c, mode, path)?;
            c
        }
        None => {
            let mut c = Config::default();
            c.insert_json5("scouting/multicast/enabled", "false").map_err(|e| bad("scouting", e))?;
            c.insert_json5("mode", "\"client\"").map_err(|e| bad("mode", e))?;
            let default = vec![DEFAULT_CONNECT.to_string()];
            let eps = if connect.is_empty() { &default } else { connect };
            c.insert_json5("connect/endpoints", &json_list(eps)).map_err(|e| bad("connect", e))?;
            c
        }
    };
    if let Some(m) = mode {
        conf.insert_json5("mode", &format!("\"{m}\"")).map_err(|e| bad("mode", e))?;
    }
    if zenoh_config.is_some() && !connect.is_empty() {
        conf.insert_json5("connect/endpoints", &json_list(connect)).map_err(|e| bad("connect", e))?;
    }
    Ok(conf)
}

fn check_file_mode(c: &Config, mode: Option<&str>, what: &str) -> Result<()> {
    if mode.is_some() {
        return Ok(());
    }
    let file_mode = c.get_json("mode").unwrap_or_default();
    let m = file_mode.trim().trim_matches('"');
    if m == "client" || m == "peer" {
        Ok(())
    } else {
        Err(ClientError::InvalidArgument(format!(
            "zenoh config {what}: mode {file_mode} is not a client mode (set mode to \"client\" or \"peer\")"
        )))
    }
}

fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).unwrap_or_else(|_| "[]".into())
}

fn config_endpoints(conf: &Config) -> Vec<String> {
    let Ok(text) = conf.get_json("connect/endpoints") else { return vec![] };
    match serde_json::from_str::<serde_json::Value>(&text) {
        Ok(serde_json::Value::Array(a)) => a.iter().filter_map(|v| v.as_str().map(String::from)).collect(),
        Ok(serde_json::Value::Object(o)) => o
            .values()
            .filter_map(|v| v.as_array())
            .flatten()
            .filter_map(|v| v.as_str().map(String::from))
            .collect(),
        _ => vec![],
    }
}

fn decode<M: Message + Default>(bytes: &[u8]) -> Option<M> {
    if bytes.is_empty() || bytes.len() > MAX_OUTPUT_BYTES {
        return None;
    }
    M::decode(bytes).ok()
}

impl Client {
    /// Open the Zenoh session and declare everything (SPEC §7 order: subscriptions, publisher,
    /// then the presence token).
    pub fn open(opts: &Options) -> Result<Client> {
        check_name(&opts.session, "session")?;
        check_name(&opts.trainee, "trainee")?;
        check_wrench_rate(opts.wrench_rate_hz)?;
        let conf = client_config(&opts.connect, opts.mode.as_deref(), opts.zenoh_config.as_deref())?;
        let connect = config_endpoints(&conf);
        let z = zenoh::open(conf).wait().map_err(|e| {
            let hint = match &opts.zenoh_config {
                Some(c) if !c.trim_start().starts_with('{') => {
                    format!("; check the credentials and certificates in {c} against the router's")
                }
                _ => "; a secured router needs this trainee's client config (zenoh_config)".to_string(),
            };
            ClientError::Connect(format!(
                "cannot connect to {connect:?}: {e}; start the server (`cocarry serve`) or a router there, or pass the right endpoint{hint}"
            ))
        })?;
        let inner = Arc::new(Inner {
            session: opts.session.clone(),
            trainee: opts.trainee.clone(),
            role: pb::Role::VrHandle,
            client_name: opts.client_name.clone(),
            created_ns: now_ns(),
            shared: Mutex::new(Shared::default()),
            changed: Condvar::new(),
            rejoins: AtomicU64::new(0),
            rejoin_running: AtomicBool::new(false),
            last_rejoin_ns: AtomicI64::new(0),
            auto_rejoin: opts.auto_rejoin,
            wrench_rate_bits: AtomicU64::new(opts.wrench_rate_hz.to_bits()),
        });
        let mut client = Client {
            inner: inner.clone(),
            zenoh: Some(z.clone()),
            publisher: None,
            subscribers: Vec::new(),
            token: None,
            seq: 0,
            sent: 0,
            connect,
        };
        let zerr = |what: &str, e: zenoh::Error| ClientError::Zenoh(format!("declaring the {what}: {e}"));
        let (s, t) = (opts.session.clone(), opts.trainee.clone());

        let i = inner.clone();
        let sub = z
            .declare_subscriber(keys::wrench(&s, &t))
            .callback(move |sample| on_wrench(&i, &sample.payload().to_bytes()))
            .wait()
            .map_err(|e| zerr("wrench subscriber", e))?;
        client.subscribers.push(sub);
        if opts.subscribe_state {
            let i = inner.clone();
            let sub = z
                .declare_subscriber(keys::state(&s))
                .callback(move |sample| on_state(&i, &sample.payload().to_bytes()))
                .wait()
                .map_err(|e| zerr("state subscriber", e))?;
            client.subscribers.push(sub);
        }
        let i = inner.clone();
        let zz = z.clone();
        let sub = z
            .declare_subscriber(keys::error(&s))
            .callback(move |sample| on_error(&i, &zz, &sample.payload().to_bytes()))
            .wait()
            .map_err(|e| zerr("error subscriber", e))?;
        client.subscribers.push(sub);
        let congestion = if opts.drop_when_congested { CongestionControl::Drop } else { CongestionControl::Block };
        let publisher = z
            .declare_publisher(keys::handle(&s, &t))
            .congestion_control(congestion)
            .priority(Priority::InteractiveHigh)
            .express(true)
            .wait()
            .map_err(|e| zerr("pose publisher", e))?;
        client.publisher = Some(publisher);
        // last: once the server sees us, our subscriptions already exist
        let token = z.liveliness().declare_token(keys::presence(&s, &t)).wait().map_err(|e| zerr("presence token", e))?;
        client.token = Some(token);
        Ok(client)
    }

    pub fn session_name(&self) -> &str {
        &self.inner.session
    }

    pub fn trainee_name(&self) -> &str {
        &self.inner.trainee
    }

    /// The endpoints this client connects to.
    pub fn endpoints(&self) -> &[String] {
        &self.connect
    }

    fn zenoh(&self) -> Result<&Session> {
        self.zenoh.as_ref().ok_or_else(|| ClientError::Closed("the client is closed".into()))
    }

    /// Server ids owning this session (liveliness `cocarry/v1/@servers/*/<session>`), SPEC §2.
    pub fn discover(&self, timeout: Duration) -> Result<Vec<String>> {
        let z = self.zenoh()?;
        let replies = z
            .liveliness()
            .get(keys::servers_of(&self.inner.session))
            .timeout(timeout)
            .wait()
            .map_err(|e| ClientError::Zenoh(format!("liveliness query: {e}")))?;
        let mut out = Vec::new();
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                let key = sample.key_expr().as_str();
                // cocarry/v1/@servers/<server_id>/<session>
                if let Some(id) = key.split('/').nth(3) {
                    out.push(id.to_string());
                }
            }
        }
        out.sort();
        out.dedup();
        Ok(out)
    }

    /// Ask to join (SPEC §4 Join): `Ok(reply)` when accepted, `Err(Refused(reason))` when not.
    pub fn join(&self, timeout: Duration) -> Result<pb::JoinReply> {
        let z = self.zenoh()?;
        join_query(&self.inner, z, timeout)
    }

    /// Ask for `hz` periodic WrenchOuts per second in the next Join (and in every automatic re-join):
    /// 0 = the session's default. Refused here (`InvalidArgument`, nothing changes) when not finite
    /// or negative; a rate above 1 / dt (1000 Hz at 1 ms) or below 1 / (1000 dt) is refused by the
    /// server's Join (`Refused`, its reason names the bound). Takes effect at the next Join.
    pub fn set_wrench_rate_hz(&self, hz: f64) -> Result<()> {
        check_wrench_rate(hz)?;
        self.inner.wrench_rate_bits.store(hz.to_bits(), Ordering::Relaxed);
        Ok(())
    }

    /// The rate the next Join asks for (0 = the session's default).
    pub fn wrench_rate_hz(&self) -> f64 {
        f64::from_bits(self.inner.wrench_rate_bits.load(Ordering::Relaxed))
    }

    /// What the latest accepted Join granted: (`wrench_rate_hz`, `wrench_every_ticks`), a WrenchOut
    /// on every tick that is a multiple of `wrench_every_ticks` besides the prompt answers. None
    /// before an accepted Join, or when the server did not say (one older than the negotiated rate).
    pub fn granted_wrench_rate(&self) -> Option<(f64, u32)> {
        self.inner.lock().join_reply.as_ref().filter(|r| r.wrench_every_ticks > 0).map(|r| (r.wrench_rate_hz, r.wrench_every_ticks))
    }

    /// The JoinReply of the latest accepted Join (its `config_toml` is the running config).
    pub fn join_reply(&self) -> Option<pb::JoinReply> {
        self.inner.lock().join_reply.clone()
    }

    /// The running session config (TOML) without joining (SPEC §9).
    pub fn query_config(&self, timeout: Duration) -> Result<String> {
        let z = self.zenoh()?;
        let reply: pb::JoinReply = query(z, &keys::config(&self.inner.session), None, timeout, &self.inner.session)?;
        Ok(reply.config_toml)
    }

    /// The server's Status (SPEC §4 Status).
    pub fn query_status(&self, timeout: Duration) -> Result<pb::Status> {
        let z = self.zenoh()?;
        query(z, &keys::status(&self.inner.session), None, timeout, &self.inner.session)
    }

    /// The seq the next pose will carry.
    pub fn next_seq(&self) -> u64 {
        self.seq + 1
    }

    /// Publish one HandlePose (station frame). With `check`, the server's own checks run first
    /// and a failing pose is not sent (`InvalidArgument` naming the ErrorCode); seq advances only
    /// once a pose is sent. Returns the seq sent.
    pub fn publish_pose(&mut self, pose: &HandPose, check: bool) -> Result<u64> {
        if check {
            if let Err((code, msg)) = validate_pose(pose) {
                return Err(ClientError::InvalidArgument(format!("{}: {msg}", code.as_str_name())));
            }
        }
        let seq = self.seq + 1;
        let [px, py, pz] = pose.position;
        let [w, x, y, z] = pose.orientation_wxyz;
        let msg = pb::HandlePose {
            schema_version: SCHEMA_VERSION,
            session: self.inner.session.clone(),
            trainee: self.inner.trainee.clone(),
            seq,
            client_time_ns: now_ns(),
            pose: Some(pb::Pose {
                position: Some(pb::Vec3 { x: px, y: py, z: pz }),
                orientation: Some(pb::Quaternion { w, x, y, z }),
            }),
            tracking_valid: pose.tracking_valid,
        };
        self.put(msg.encode_to_vec())?;
        self.seq = seq;
        self.sent += 1;
        Ok(seq)
    }

    /// Put raw bytes on the handle key (to test the server's rejections).
    pub fn publish_raw(&self, payload: Vec<u8>) -> Result<()> {
        self.put(payload)
    }

    fn put(&self, payload: Vec<u8>) -> Result<()> {
        let p = self.publisher.as_ref().ok_or_else(|| ClientError::Closed("the client is closed".into()))?;
        p.put(payload).wait().map_err(|e| ClientError::Zenoh(format!("publishing the pose: {e}")))
    }

    /// The newest WrenchOut and its age (non-blocking).
    pub fn latest_wrench(&self) -> Option<(pb::WrenchOut, Duration)> {
        self.inner.lock().latest_wrench.as_ref().map(|(w, t)| (w.clone(), t.elapsed()))
    }

    /// The newest WrenchOut, its age and the WrenchOuts received so far counting it (one read).
    pub fn latest_wrench_counted(&self) -> Option<(pb::WrenchOut, Duration, u64)> {
        let g = self.inner.lock();
        g.latest_wrench.as_ref().map(|(w, t)| (w.clone(), t.elapsed(), g.wrenches))
    }

    /// The newest SessionState and its age (non-blocking).
    pub fn latest_state(&self) -> Option<(pb::SessionState, Duration)> {
        self.inner.lock().latest_state.as_ref().map(|(s, t)| (s.clone(), t.elapsed()))
    }

    /// The oldest Error concerning this trainee (or the whole session) not read yet; reading clears it.
    pub fn take_error(&self) -> Option<pb::Error> {
        self.inner.lock().errors.pop_front()
    }

    /// Block until a WrenchOut answering a seq >= `answering_seq` (from this client) has arrived.
    pub fn wait_for_wrench(&self, answering_seq: u64, timeout: Duration) -> Result<pb::WrenchOut> {
        let deadline = Instant::now() + timeout;
        let created = self.inner.created_ns;
        let mut g = self.inner.lock();
        loop {
            if let Some((w, _)) = &g.latest_wrench {
                if w.answers_seq >= answering_seq && w.answers_client_time_ns >= created {
                    return Ok(w.clone());
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(ClientError::Timeout(format!(
                    "no WrenchOut answering seq {answering_seq} for trainee {:?} of session {:?} within {:.3} s; is the server running on {:?} and does its config list this trainee?",
                    self.inner.trainee, self.inner.session, timeout.as_secs_f64(), self.connect
                )));
            }
            g = self.inner.changed.wait_timeout(g, deadline - now).unwrap_or_else(|e| e.into_inner()).0;
        }
    }

    /// Round-trip figures so far.
    pub fn latency(&self) -> Latency {
        let g = self.inner.lock();
        latency_of(&g.round_trips_ns, g.answers_total)
    }

    /// Forget the round trips measured so far (e.g. after a warm-up).
    pub fn reset_latency(&self) {
        let mut g = self.inner.lock();
        g.round_trips_ns.clear();
        g.answers_total = 0;
    }

    pub fn counters(&self) -> Counters {
        let g = self.inner.lock();
        Counters {
            poses_sent: self.sent,
            wrenches_received: g.wrenches,
            states_received: g.states,
            errors_received: g.errors_total,
            undecodable: g.undecodable,
            rejoins: self.inner.rejoins.load(Ordering::Relaxed),
            last_seq: self.seq,
        }
    }

    /// Drop the presence token (the server releases the trainee) and close the session.
    pub fn close(&mut self) {
        self.token.take();
        self.publisher.take();
        self.subscribers.clear();
        if let Some(z) = self.zenoh.take() {
            let _ = z.close().wait();
        }
    }
}

impl Drop for Client {
    fn drop(&mut self) {
        self.close();
    }
}

fn latency_of(rt: &VecDeque<i64>, total: u64) -> Latency {
    if rt.is_empty() {
        return Latency::default();
    }
    let mut ms: Vec<f64> = rt.iter().map(|&ns| ns as f64 * 1e-6).collect();
    let last = *ms.last().unwrap();
    let mean = ms.iter().sum::<f64>() / ms.len() as f64;
    ms.sort_by(|a, b| a.total_cmp(b));
    let pct = |p: f64| ms[((p / 100.0) * (ms.len() - 1) as f64).round() as usize];
    Latency {
        count: total,
        last_ms: last,
        mean_ms: mean,
        p50_ms: pct(50.0),
        p90_ms: pct(90.0),
        p99_ms: pct(99.0),
        max_ms: *ms.last().unwrap(),
    }
}

fn on_wrench(inner: &Inner, bytes: &[u8]) {
    let arrival = now_ns();
    let mut g = inner.lock();
    match decode::<pb::WrenchOut>(bytes) {
        Some(w) if w.schema_version == SCHEMA_VERSION => {
            // only the first wrench answering a new pose of ours measures the round trip
            if w.answers_client_time_ns >= inner.created_ns && g.last_answered_seq != Some(w.answers_seq) {
                g.last_answered_seq = Some(w.answers_seq);
                if g.round_trips_ns.len() == LATENCY_HISTORY {
                    g.round_trips_ns.pop_front();
                }
                g.round_trips_ns.push_back(arrival - w.answers_client_time_ns);
                g.answers_total += 1;
            }
            g.latest_wrench = Some((w, Instant::now()));
            g.wrenches += 1;
        }
        _ => g.undecodable += 1,
    }
    drop(g);
    inner.changed.notify_all();
}

fn on_state(inner: &Inner, bytes: &[u8]) {
    let mut g = inner.lock();
    match decode::<pb::SessionState>(bytes) {
        Some(s) if s.schema_version == SCHEMA_VERSION => {
            g.latest_state = Some((s, Instant::now()));
            g.states += 1;
        }
        _ => g.undecodable += 1,
    }
    drop(g);
    inner.changed.notify_all();
}

fn on_error(inner: &Arc<Inner>, z: &Session, bytes: &[u8]) {
    let Some(err) = decode::<pb::Error>(bytes) else {
        inner.lock().undecodable += 1;
        return;
    };
    if !err.trainee.is_empty() && err.trainee != inner.trainee {
        return; // another trainee's problem
    }
    let stale = err.code == pb::ErrorCode::ErrorStaleSequence as i32;
    {
        let mut g = inner.lock();
        if g.errors.len() == ERROR_HISTORY {
            g.errors.pop_front();
        }
        g.errors.push_back(err);
        g.errors_total += 1;
    }
    inner.changed.notify_all();
    if stale && inner.auto_rejoin {
        spawn_rejoin(inner, z);
    }
}

/// SPEC §6: the server takes this trainee's poses as stale (a restarted server or client, or a
/// seq that jumped). An accepted Join resets the numbering; run it off Zenoh's thread, at most
/// once per REJOIN_INTERVAL.
fn spawn_rejoin(inner: &Arc<Inner>, z: &Session) {
    let now = now_ns();
    let last = inner.last_rejoin_ns.load(Ordering::Relaxed);
    if now - last < REJOIN_INTERVAL.as_nanos() as i64 || inner.rejoin_running.swap(true, Ordering::AcqRel) {
        return;
    }
    inner.last_rejoin_ns.store(now, Ordering::Relaxed);
    let (i, z) = (inner.clone(), z.clone());
    let _ = std::thread::Builder::new().name("cocarry-rejoin".into()).spawn(move || {
        if join_query(&i, &z, Duration::from_secs(2)).is_ok() {
            i.rejoins.fetch_add(1, Ordering::Relaxed);
        }
        i.rejoin_running.store(false, Ordering::Release);
    });
}

fn join_query(inner: &Inner, z: &Session, timeout: Duration) -> Result<pb::JoinReply> {
    let msg = pb::Join {
        schema_version: SCHEMA_VERSION,
        session: inner.session.clone(),
        trainee: inner.trainee.clone(),
        role: inner.role as i32,
        client_name: inner.client_name.clone(),
        wrench_rate_hz: f64::from_bits(inner.wrench_rate_bits.load(Ordering::Relaxed)),
    };
    let reply: pb::JoinReply =
        query(z, &keys::join(&inner.session, &inner.trainee), Some(msg.encode_to_vec()), timeout, &inner.session)?;
    if !reply.accepted {
        return Err(ClientError::Refused(format!(
            "the server refused trainee {:?} in session {:?}: {}",
            inner.trainee, inner.session, reply.reason
        )));
    }
    inner.lock().join_reply = Some(reply.clone());
    Ok(reply)
}

fn query<M: Message + Default>(
    z: &Session,
    key: &str,
    payload: Option<Vec<u8>>,
    timeout: Duration,
    session: &str,
) -> Result<M> {
    let mut get = z.get(key).timeout(timeout);
    if let Some(p) = payload {
        get = get.payload(p);
    }
    let replies = get.wait().map_err(|e| ClientError::Zenoh(format!("query {key}: {e}")))?;
    if let Ok(reply) = replies.recv() {
        return match reply.result() {
            Ok(sample) => decode::<M>(&sample.payload().to_bytes())
                .ok_or_else(|| ClientError::Protocol(format!("{key}: the server's reply does not decode"))),
            Err(e) => Err(ClientError::Protocol(format!(
                "{key}: server replied with an error: {}",
                String::from_utf8_lossy(&e.payload().to_bytes())
            ))),
        };
    }
    Err(ClientError::Timeout(format!(
        "no cocarry server answered {key} within {:.3} s: is `cocarry serve --session {session}` running and reachable?",
        timeout.as_secs_f64()
    )))
}
