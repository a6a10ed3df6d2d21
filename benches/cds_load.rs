//! Latency of CDS Hooks calls with a full 24 h prefetch (run by `benches/cds-load.sh`): C
//! keep-alive connections send N patient-view calls, each with its own ES384 JWT and
//! hookInstance, so that no call is a replay. Tokens and bodies are made before the clock
//! starts; the client runs on one thread so that it takes as little of the machine as it can.
//!
//! Usage: cds_load BASE_URL KEY.pem KID ISS BODY.json [N] [C]

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use jsonwebtoken::{Algorithm, EncodingKey, Header};
use serde_json::json;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    if args.len() < 5 {
        eprintln!("usage: cds_load BASE_URL KEY.pem KID ISS BODY.json [N] [C]");
        std::process::exit(2);
    }
    let (base, key, kid, iss, body_file) = (&args[0], &args[1], &args[2], &args[3], &args[4]);
    let n: usize = args.get(5).and_then(|s| s.parse().ok()).unwrap_or(2000);
    let c: usize = args.get(6).and_then(|s| s.parse().ok()).unwrap_or(8);
    let path = "/cds-services/icu-insulin-advice";
    let url = format!("{base}{path}");
    let enc = EncodingKey::from_ec_pem(&std::fs::read(key).expect("key file")).expect("an EC P-384 PEM key");
    let template: serde_json::Value =
        serde_json::from_slice(&std::fs::read(body_file).expect("body file")).expect("JSON");
    let now = time::OffsetDateTime::now_utc().unix_timestamp();
    let work: Vec<(String, Vec<u8>)> = (0..n)
        .map(|_| {
            let mut header = Header::new(Algorithm::ES384);
            header.kid = Some(kid.clone());
            let claims = json!({ "iss": iss, "aud": url, "iat": now, "exp": now + 600, "jti": uuid::Uuid::new_v4().to_string() });
            let token = jsonwebtoken::encode(&header, &claims, &enc).expect("signing");
            let mut body = template.clone();
            body["hookInstance"] = json!(uuid::Uuid::new_v4().to_string());
            (token, serde_json::to_vec(&body).expect("body"))
        })
        .collect();
    eprintln!("{n} tokens and bodies ready ({} bytes each)", work[0].1.len());
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
    let (latencies, statuses, elapsed) = rt.block_on(async move {
        let work = Arc::new(work);
        let next = Arc::new(AtomicUsize::new(0));
        let start = Instant::now();
        let tasks: Vec<_> = (0..c)
            .map(|_| {
                let (work, next, url) = (work.clone(), next.clone(), url.clone());
                tokio::spawn(async move {
                    let client = reqwest::Client::builder().pool_max_idle_per_host(1).build().expect("client");
                    let mut out = Vec::new();
                    loop {
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        let Some((token, body)) = work.get(k) else { break };
                        let t0 = Instant::now();
                        let resp = client
                            .post(&url)
                            .bearer_auth(token)
                            .header("content-type", "application/json")
                            .body(body.clone())
                            .send()
                            .await
                            .expect("request");
                        let status = resp.status().as_u16();
                        let _ = resp.bytes().await;
                        out.push((t0.elapsed(), status));
                    }
                    out
                })
            })
            .collect();
        let mut all = Vec::new();
        for t in tasks {
            all.extend(t.await.expect("task"));
        }
        let elapsed = start.elapsed();
        let mut lat: Vec<Duration> = all.iter().map(|x| x.0).collect();
        lat.sort();
        let mut statuses = std::collections::BTreeMap::new();
        for (_, s) in &all {
            *statuses.entry(*s).or_insert(0usize) += 1;
        }
        (lat, statuses, elapsed)
    });
    let pct = |p: f64| latencies[((p * latencies.len() as f64) as usize).min(latencies.len() - 1)].as_secs_f64() * 1e3;
    println!(
        "CDS patient-view calls: {n} over {c} connections in {:.2} s: {:.0} calls/s; latency p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms; statuses {statuses:?}",
        elapsed.as_secs_f64(),
        n as f64 / elapsed.as_secs_f64(),
        pct(0.50),
        pct(0.99),
        latencies.last().map_or(0.0, |d| d.as_secs_f64() * 1e3)
    );
    if statuses.keys().any(|s| *s != 200) {
        std::process::exit(1);
    }
}
