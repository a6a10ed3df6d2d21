//! Latency of the pages (run by `benches/ui-load.sh`): C keep-alive connections send N GET
//! requests with one session cookie, cycling through the given paths. Every answer must be
//! 200. The client runs on one thread so that it takes as little of the machine as it can.
//!
//! Usage: ui_load BASE_URL COOKIE N C PATH...

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    if args.len() < 5 {
        eprintln!("usage: ui_load BASE_URL COOKIE N C PATH...");
        std::process::exit(2);
    }
    let (base, cookie) = (args[0].clone(), args[1].clone());
    let n: usize = args[2].parse().expect("N");
    let c: usize = args[3].parse().expect("C");
    let paths: Arc<Vec<String>> = Arc::new(args[4..].iter().map(|p| format!("{base}{p}")).collect());
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
    let (latencies, statuses, bytes, elapsed) = rt.block_on(async move {
        let next = Arc::new(AtomicUsize::new(0));
        let start = Instant::now();
        let tasks: Vec<_> = (0..c)
            .map(|_| {
                let (next, paths, cookie) = (next.clone(), paths.clone(), cookie.clone());
                tokio::spawn(async move {
                    let client = reqwest::Client::builder().pool_max_idle_per_host(1).build().expect("client");
                    let mut out = Vec::new();
                    loop {
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        if k >= n {
                            break;
                        }
                        let t0 = Instant::now();
                        let resp = client
                            .get(&paths[k % paths.len()])
                            .header("cookie", &cookie)
                            .send()
                            .await
                            .expect("request");
                        let status = resp.status().as_u16();
                        let len = resp.bytes().await.map_or(0, |b| b.len());
                        out.push((t0.elapsed(), status, len));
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
        for (_, s, _) in &all {
            *statuses.entry(*s).or_insert(0usize) += 1;
        }
        let bytes = all.iter().map(|x| x.2).sum::<usize>() / all.len().max(1);
        (lat, statuses, bytes, elapsed)
    });
    let pct = |p: f64| latencies[((p * latencies.len() as f64) as usize).min(latencies.len() - 1)].as_secs_f64() * 1e3;
    println!(
        "{n} requests over {c} connections in {:.2} s: {:.0}/s, {bytes} bytes each; latency p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms; statuses {statuses:?}",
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
