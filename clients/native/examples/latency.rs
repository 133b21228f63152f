//! Pose -> wrench round trip through the native client: N trainees publish at a VR rate and each
//! measures, on its own clock, the time from sending a pose to the first WrenchOut answering it.
//!
//!     cargo run --release --example latency -- --connect tcp/127.0.0.1:7447 --session demo \
//!         --trainees trainee1,trainee2 --seconds 5 --rate 90 [--wrench-rate-hz 90] [--no-state] [--json]
//!     ... --zenoh-config site/clients/lab.trainee1.json5 --session lab --trainees trainee1   (secured router)
//!
//! --wrench-rate-hz asks every trainee's Join for that many periodic WrenchOuts per second (0, the
//! default: the session's runtime.wrench_every_ticks); the rate granted is printed per trainee, with
//! the WrenchOuts received per second over the measured window (periodic ones and prompt answers).
//! --no-state: the trainees do not subscribe to the SessionState (the server then builds none).
//! With --json it prints exactly one JSON object on stdout.
use std::time::{Duration, Instant};

use cocarry::client::{now_ns, Client, HandPose, Options};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let get = |name: &str, default: &str| -> String {
        args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned().unwrap_or_else(|| default.to_string())
    };
    let json = args.iter().any(|a| a == "--json");
    let no_state = args.iter().any(|a| a == "--no-state");
    let connect = get("--connect", "");
    let zenoh_config = get("--zenoh-config", "");
    let session = get("--session", "demo");
    let names: Vec<String> = get("--trainees", "trainee1,trainee2").split(',').map(String::from).collect();
    let seconds: f64 = get("--seconds", "5").parse().unwrap_or(5.0);
    let rate: f64 = get("--rate", "90").parse().unwrap_or(90.0);
    let warmup: f64 = get("--warmup", "1").parse().unwrap_or(1.0);
    let wrench_rate_arg = get("--wrench-rate-hz", "0");
    let wrench_rate_hz: f64 = match wrench_rate_arg.parse() {
        Ok(v) => v,
        Err(_) => {
            eprintln!("--wrench-rate-hz {wrench_rate_arg:?} is not a number: give WrenchOuts per second (0 = the session's default)");
            std::process::exit(2);
        }
    };

    let mut clients = Vec::new();
    for name in &names {
        let mut opts = Options::new(&session, name);
        if !connect.is_empty() {
            opts.connect = vec![connect.clone()];
        }
        if !zenoh_config.is_empty() {
            opts.zenoh_config = Some(zenoh_config.clone());
        }
        opts.client_name = "cocarry-native-latency".into();
        opts.wrench_rate_hz = wrench_rate_hz;
        opts.subscribe_state = !no_state;
        match Client::open(&opts).and_then(|c| c.join(Duration::from_secs(5)).map(|_| c)) {
            Ok(c) => clients.push(c),
            Err(e) => {
                eprintln!("{name}: {e}");
                std::process::exit(1);
            }
        }
    }
    let period = Duration::from_secs_f64(1.0 / rate);
    let t0 = Instant::now();
    let mut next = t0;
    let mut warm = false;
    let mut warm_at = t0;
    let mut wrenches_at_warm = vec![0u64; clients.len()];
    while t0.elapsed().as_secs_f64() < warmup + seconds {
        if !warm && t0.elapsed().as_secs_f64() >= warmup {
            clients.iter().for_each(|c| c.reset_latency());
            wrenches_at_warm = clients.iter().map(|c| c.counters().wrenches_received).collect();
            warm_at = Instant::now();
            warm = true;
        }
        let t = t0.elapsed().as_secs_f64();
        for (i, c) in clients.iter_mut().enumerate() {
            // a slow 1 cm sway, well inside every limit
            let x = 0.01 * (2.0 * std::f64::consts::PI * 0.5 * t + i as f64).sin();
            let pose = HandPose { position: [x, 0.0, 1.0], orientation_wxyz: [1.0, 0.0, 0.0, 0.0], tracking_valid: true };
            if let Err(e) = c.publish_pose(&pose, true) {
                eprintln!("{}: {e}", c.trainee_name());
                std::process::exit(1);
            }
        }
        next += period;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
    }
    let measured_s = warm_at.elapsed().as_secs_f64(); // (the window of the WrenchOuts per second)
    let wrenches_at_end: Vec<u64> = clients.iter().map(|c| c.counters().wrenches_received).collect();
    std::thread::sleep(Duration::from_millis(100)); // the last answers
    let _ = now_ns();
    let mut per = Vec::new();
    let mut all_p50 = Vec::new();
    for (i, c) in clients.iter().enumerate() {
        let l = c.latency();
        let k = c.counters();
        let (granted_hz, granted_ticks) = c.granted_wrench_rate().map_or((None, None), |(hz, t)| (Some(hz), Some(t)));
        all_p50.push(l.p50_ms);
        per.push(serde_json::json!({
            "trainee": c.trainee_name(), "answered": l.count, "sent": k.poses_sent,
            "p50_ms": l.p50_ms, "p90_ms": l.p90_ms, "p99_ms": l.p99_ms, "max_ms": l.max_ms, "mean_ms": l.mean_ms,
            "wrenches": k.wrenches_received, "errors": k.errors_received, "rejoins": k.rejoins,
            "wrench_rate_hz": granted_hz, "wrench_every_ticks": granted_ticks,
            "wrenches_per_s": if warm && measured_s > 0.0 { Some((wrenches_at_end[i] - wrenches_at_warm[i]) as f64 / measured_s) } else { None },
        }));
    }
    let out = serde_json::json!({
        "client": "native", "session": session, "trainees": names.len(), "rate_hz": rate, "seconds": seconds,
        "wrench_rate_hz_asked": wrench_rate_hz,
        "per_trainee": per,
        "p50_ms_worst": all_p50.iter().cloned().fold(0.0, f64::max),
    });
    if json {
        println!("{out}");
    } else {
        println!("pose -> wrench round trip through the native client, {} trainees at {rate} Hz for {seconds} s:", names.len());
        for p in out["per_trainee"].as_array().unwrap() {
            let granted = match (p["wrench_rate_hz"].as_f64(), p["wrench_every_ticks"].as_u64()) {
                (Some(hz), Some(t)) => format!(
                    "  wrenches every {t} ticks ({hz:.1} Hz){}",
                    p["wrenches_per_s"].as_f64().map_or(String::new(), |r| format!(", {r:.0}/s received"))
                ),
                _ => String::new(),
            };
            println!(
                "  {:<10} answered {:>5}/{:<5} p50 {:.3} ms  p90 {:.3} ms  p99 {:.3} ms  max {:.3} ms{granted}",
                p["trainee"].as_str().unwrap(), p["answered"], p["sent"],
                p["p50_ms"].as_f64().unwrap(), p["p90_ms"].as_f64().unwrap(), p["p99_ms"].as_f64().unwrap(), p["max_ms"].as_f64().unwrap()
            );
        }
    }
}
