//! The native client against a real `cocarry serve` on its own loopback port.
//!
//! The server is the project's (`.venv/bin/cocarry`, or `$COCARRY_BIN`): run `make setup` first.
//! A missing server binary is a failure, not a skip.
use std::net::TcpListener;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use cocarry::client::{Client, ClientError, HandPose, Options};
use cocarry::pb;
use prost::Message;
use zenoh::Wait;

struct Server {
    child: Child,
    endpoint: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        unsafe { libc_kill(self.child.id() as i32, 15) };
        let deadline = Instant::now() + Duration::from_secs(20);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
    }
}

extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}

fn cocarry_bin() -> String {
    std::env::var("COCARRY_BIN").unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/../../.venv/bin/cocarry").to_string())
}

fn serve(session: &str) -> Server {
    let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let bin = cocarry_bin();
    assert!(
        std::path::Path::new(&bin).exists(),
        "the cocarry server {bin} is not installed: run `make setup` in the repository (or set COCARRY_BIN)"
    );
    let child = Command::new(&bin)
        .args(["serve", "--listen", &endpoint, "--session", session, "--no-record"])
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("starting cocarry serve");
    let mut server = Server { child, endpoint };
    // ready once its @servers token is visible to a client
    let deadline = Instant::now() + Duration::from_secs(90);
    loop {
        assert!(server.child.try_wait().unwrap().is_none(), "cocarry serve exited early");
        let mut opts = Options::new(session, "probe");
        opts.connect = vec![server.endpoint.clone()];
        if let Ok(c) = Client::open(&opts) {
            if !c.discover(Duration::from_secs(1)).unwrap_or_default().is_empty() {
                break;
            }
        }
        assert!(Instant::now() < deadline, "cocarry serve did not come up within 90 s");
        std::thread::sleep(Duration::from_millis(200));
    }
    server
}

fn open(server: &Server, session: &str, trainee: &str) -> Client {
    let mut opts = Options::new(session, trainee);
    opts.connect = vec![server.endpoint.clone()];
    Client::open(&opts).unwrap_or_else(|e| panic!("open {trainee}: {e}"))
}

/// A number `key = value` of the session TOML: in `table` ("" = before the first table).
fn toml_number(toml: &str, table: &str, key: &str) -> f64 {
    let mut current = String::new();
    for raw in toml.lines() {
        let line = raw.trim();
        if line.starts_with('[') {
            current = line.to_string();
            continue;
        }
        if current != table {
            continue;
        }
        if let Some((k, v)) = line.split_once('=') {
            if k.trim() == key {
                return v.split('#').next().unwrap().trim().parse().unwrap_or_else(|e| panic!("{key} = {v}: {e}"));
            }
        }
    }
    panic!("{key} is not in {table:?} of the session config:\n{toml}")
}

fn still(x: f64) -> HandPose {
    HandPose { position: [x, 0.0, 1.0], orientation_wxyz: [1.0, 0.0, 0.0, 0.0], tracking_valid: true }
}

/// Publish at ~90 Hz until `done` or the deadline; returns whether `done` held.
fn run_until(clients: &mut [&mut Client], secs: f64, mut done: impl FnMut(&[&mut Client]) -> bool) -> bool {
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < secs {
        for c in clients.iter_mut() {
            c.publish_pose(&still(0.0), true).unwrap();
        }
        std::thread::sleep(Duration::from_millis(11));
        if done(clients) {
            return true;
        }
    }
    false
}

#[test]
fn native_client_against_a_real_server() {
    let session = "nativetest";
    let server = serve(session);

    // discovery and a refused Join
    let stranger = open(&server, session, "nobody");
    assert_eq!(stranger.discover(Duration::from_secs(2)).unwrap().len(), 1);
    match stranger.join(Duration::from_secs(5)) {
        Err(ClientError::Refused(reason)) => assert!(reason.contains("trainee1"), "refusal names the trainees: {reason}"),
        other => panic!("a Join of an unknown trainee must be refused, got {other:?}"),
    }
    drop(stranger);

    // two trainees join and hold still; every pose is answered
    let mut t1 = open(&server, session, "trainee1");
    // trainee2 opens with a Zenoh JSON5 config given as text (a file path works the same way)
    let mut opts = Options::new(session, "trainee2");
    opts.zenoh_config = Some(format!(
        "{{ mode: \"client\", connect: {{ endpoints: [\"{}\"] }}, scouting: {{ multicast: {{ enabled: false }} }} }}",
        server.endpoint
    ));
    let mut t2 = Client::open(&opts).expect("open trainee2 from a JSON5 config");
    assert_eq!(t2.endpoints(), [server.endpoint.clone()]);
    // a config that is not JSON5, or names a router mode, is refused before connecting
    for bad in ["{ mode: ", "{ mode: \"router\" }"] {
        let mut o = Options::new(session, "trainee2");
        o.zenoh_config = Some(bad.to_string());
        assert!(matches!(Client::open(&o), Err(ClientError::InvalidArgument(_))), "{bad} must be refused");
    }
    let mut o = Options::new(session, "trainee2");
    o.zenoh_config = Some("/nonexistent/cocarry.json5".into());
    match Client::open(&o) {
        Err(ClientError::InvalidArgument(m)) => assert!(m.contains("/nonexistent/cocarry.json5"), "{m}"),
        other => panic!("a missing config file must be refused naming it, got {:?}", other.err()),
    }
    let reply = t1.join(Duration::from_secs(5)).expect("trainee1 joins");
    assert!(reply.config_toml.contains("trainee2"));
    t2.join(Duration::from_secs(5)).expect("trainee2 joins");
    let active = run_until(&mut [&mut t1, &mut t2], 20.0, |cs| {
        cs.iter().all(|c| c.latest_wrench().is_some_and(|(w, _)| w.status == pb::TraineeStatus::Active as i32))
    });
    assert!(active, "both trainees ACTIVE");
    let seq = t1.publish_pose(&still(0.0), true).unwrap();
    let w = t1.wait_for_wrench(seq, Duration::from_secs(5)).expect("an answer to the last pose");
    assert_eq!(w.frame, "proxy/trainee1");
    assert!(t1.latency().count > 0 && t1.latency().p50_ms > 0.0);
    let (state, _) = t1.latest_state().expect("a SessionState");
    assert_eq!(state.trainees.len(), 2);

    // a bad pose: refused locally (not sent), then the server's own code when sent unchecked
    while t1.take_error().is_some() {}
    let bad = HandPose { orientation_wxyz: [0.5, 0.0, 0.0, 0.0], ..still(0.0) };
    match t1.publish_pose(&bad, true) {
        Err(ClientError::InvalidArgument(m)) => assert!(m.contains("ERROR_NON_UNIT_QUATERNION"), "{m}"),
        other => panic!("the local check must refuse a non-unit quaternion, got {other:?}"),
    }
    t1.publish_pose(&bad, false).unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut code = None;
    while code.is_none() && Instant::now() < deadline {
        while let Some(e) = t1.take_error() {
            if e.code == pb::ErrorCode::ErrorNonUnitQuaternion as i32 {
                code = Some(e.code);
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(code, Some(2), "the server answers ERROR_NON_UNIT_QUATERNION on the error key");

    // a seq far ahead (another client, a replay) locks the trainee out with STALE_SEQUENCE;
    // the client re-joins by itself and its poses are answered again
    let rogue = pb::HandlePose {
        schema_version: 1,
        session: session.into(),
        trainee: "trainee1".into(),
        seq: t1.next_seq() + 1_000_000,
        client_time_ns: cocarry::client::now_ns(),
        pose: Some(pb::Pose {
            position: Some(pb::Vec3 { x: 0.0, y: 0.0, z: 1.0 }),
            orientation: Some(pb::Quaternion { w: 1.0, x: 0.0, y: 0.0, z: 0.0 }),
        }),
        tracking_valid: true,
    };
    t1.publish_raw(rogue.encode_to_vec()).unwrap();
    let recovered = run_until(&mut [&mut t1, &mut t2], 20.0, |cs| {
        let c = &cs[0];
        c.counters().rejoins >= 1
            && c.latest_wrench().is_some_and(|(w, _)| w.answers_seq > 0 && w.answers_seq < 1_000_000 && w.answers_seq + 5 >= c.next_seq())
    });
    assert!(recovered, "trainee1 re-joined after STALE_SEQUENCE and its poses are answered again: {:?}", t1.counters());

    // the negotiated wrench rate (Join.wrench_rate_hz): trainee2 joined asking nothing, so it was
    // granted the session's runtime.wrench_every_ticks
    let toml = t2.join_reply().expect("trainee2's JoinReply").config_toml;
    let dt = toml_number(&toml, "", "dt");
    let default_ticks = toml_number(&toml, "[runtime]", "wrench_every_ticks") as u32;
    let (hz, ticks) = t2.granted_wrench_rate().expect("an accepted Join grants a rate");
    assert_eq!(ticks, default_ticks, "a Join asking 0 Hz gets the session's default period");
    assert!((hz - 1.0 / (ticks as f64 * dt)).abs() < 1e-9, "{hz} Hz granted for {ticks} ticks of {dt} s");
    // a NaN, infinite or negative rate is refused by the client (never sent); nothing changes
    for bad in [f64::NAN, f64::INFINITY, -1.0] {
        match t2.set_wrench_rate_hz(bad) {
            Err(ClientError::InvalidArgument(m)) => assert!(m.contains(">= 0") && m.contains("finite"), "{m}"),
            other => panic!("a wrench rate of {bad} must be refused locally, got {other:?}"),
        }
        assert_eq!(t2.wrench_rate_hz(), 0.0);
    }
    let mut o = Options::new(session, "trainee2");
    o.wrench_rate_hz = f64::NAN;
    assert!(matches!(Client::open(&o), Err(ClientError::InvalidArgument(_))), "open refuses a NaN rate");
    // 5000 Hz (above 1 / dt): the server refuses the Join, naming the bound; the last grant stays
    t2.set_wrench_rate_hz(5000.0).unwrap();
    let fastest = format!("{}", 1.0 / dt);
    match t2.join(Duration::from_secs(5)) {
        Err(ClientError::Refused(reason)) => {
            assert!(reason.contains(&fastest) && reason.contains("Hz"), "the refusal names the bound {fastest} Hz: {reason}")
        }
        other => panic!("a Join asking 5000 Hz must be refused, got {other:?}"),
    }
    assert_eq!(t2.granted_wrench_rate().map(|g| g.1), Some(default_ticks));
    // 90 Hz: granted the nearest whole number of ticks
    let mut seen = Vec::new(); // (tick, answers_seq) of every WrenchOut of trainee2, in arrival order
    let log = Arc::new(Mutex::new(Vec::<(u64, u64)>::new()));
    let z = zenoh::open(cocarry::client::client_config(&[server.endpoint.clone()], None, None).unwrap()).wait().unwrap();
    let l = log.clone();
    let _sub = z
        .declare_subscriber(cocarry::client::keys::wrench(session, "trainee2"))
        .callback(move |sample| {
            if let Ok(w) = pb::WrenchOut::decode(&*sample.payload().to_bytes()) {
                l.lock().unwrap().push((w.tick, w.answers_seq));
            }
        })
        .wait()
        .unwrap();
    t2.set_wrench_rate_hz(90.0).unwrap();
    let reply = t2.join(Duration::from_secs(5)).expect("a Join asking 90 Hz is accepted");
    let want = (1.0 / (90.0 * dt)).round() as u32; // 11 at dt = 1 ms
    assert_eq!(reply.wrench_every_ticks, want, "{reply:?}");
    assert!((reply.wrench_rate_hz - 1.0 / (want as f64 * dt)).abs() < 1e-9, "{reply:?}");
    assert_eq!(t2.granted_wrench_rate(), Some((reply.wrench_rate_hz, want)));
    let first = t2.next_seq(); // every answer to this pose or a later one comes at the new rate
    // poses at ~30 Hz: several periodic WrenchOuts between two prompt answers
    let t0 = Instant::now();
    let mut enough = false;
    while !enough && t0.elapsed() < Duration::from_secs(20) {
        t1.publish_pose(&still(0.0), true).unwrap();
        t2.publish_pose(&still(0.0), true).unwrap();
        std::thread::sleep(Duration::from_millis(33));
        let g = log.lock().unwrap();
        let after: Vec<_> = g.iter().filter(|(_, a)| *a >= first).collect();
        enough = after.windows(2).filter(|p| p[1].1 == p[0].1).count() >= 30;
    }
    seen.extend(log.lock().unwrap().iter().filter(|(_, a)| *a >= first).cloned());
    // a WrenchOut answering the same seq as the one before it is periodic, not a prompt answer
    let periodic: Vec<u64> = seen.windows(2).filter(|p| p[1].1 == p[0].1).map(|p| p[1].0).collect();
    assert!(enough, "at least 30 periodic WrenchOuts at {want} ticks within 20 s: {} ({seen:?})", periodic.len());
    eprintln!("trainee2 at {want} ticks: {} WrenchOuts, {} periodic, first ticks {:?}", seen.len(), periodic.len(), &periodic[..periodic.len().min(12)]);
    let off: Vec<u64> = periodic.iter().cloned().filter(|t| t % want as u64 != 0).collect();
    assert!(off.is_empty(), "periodic WrenchOuts on ticks that are not multiples of {want}: {off:?} (of {})", periodic.len());
    // the automatic re-join (after a seq lock-out) asks for the same rate: still granted `want` ticks
    let rejoins = t2.counters().rejoins;
    let rogue = pb::HandlePose { trainee: "trainee2".into(), seq: t2.next_seq() + 1_000_000, client_time_ns: cocarry::client::now_ns(), ..rogue };
    t2.publish_raw(rogue.encode_to_vec()).unwrap();
    let rejoined = run_until(&mut [&mut t1, &mut t2], 20.0, |cs| {
        let c = &cs[1];
        c.counters().rejoins > rejoins && c.latest_wrench().is_some_and(|(w, _)| w.answers_seq < 1_000_000 && w.answers_seq + 5 >= c.next_seq())
    });
    assert!(rejoined, "trainee2 re-joined after STALE_SEQUENCE: {:?}", t2.counters());
    assert_eq!(t2.granted_wrench_rate().map(|g| g.1), Some(want), "the re-join asked for {} Hz again", t2.wrench_rate_hz());
}
