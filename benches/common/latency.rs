//! The load loop the HTTP latency benchmarks share: C keep-alive connections on one thread take
//! requests 0..N in turn; every answer is timed and its status and size kept.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// What a run measured.
pub struct Run {
    /// Latencies, sorted.
    pub latencies: Vec<Duration>,
    /// Answers per status.
    pub statuses: std::collections::BTreeMap<u16, usize>,
    /// Mean body size (bytes).
    pub bytes: usize,
    /// Wall time of the whole run.
    pub elapsed: Duration,
}

impl Run {
    /// The `p` quantile (ms).
    pub fn quantile_ms(&self, p: f64) -> f64 {
        let k = ((p * self.latencies.len() as f64) as usize).min(self.latencies.len().saturating_sub(1));
        self.latencies.get(k).map_or(0.0, |d| d.as_secs_f64() * 1e3)
    }

    /// One line: rate, p50, p99, max and the statuses.
    pub fn summary(&self, n: usize, c: usize) -> String {
        format!(
            "{n} over {c} connections in {:.2} s: {:.0}/s, {} bytes each; latency p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms; statuses {:?}",
            self.elapsed.as_secs_f64(),
            n as f64 / self.elapsed.as_secs_f64(),
            self.bytes,
            self.quantile_ms(0.50),
            self.quantile_ms(0.99),
            self.latencies.last().map_or(0.0, |d| d.as_secs_f64() * 1e3),
            self.statuses
        )
    }
}

/// Sends requests 0..n over c connections; `request(client, k)` builds the k-th.
pub fn run<F>(n: usize, c: usize, request: F) -> Run
where
    F: Fn(&reqwest::Client, usize) -> reqwest::RequestBuilder + Send + Sync + 'static,
{
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
    rt.block_on(async move {
        let request = Arc::new(request);
        let next = Arc::new(AtomicUsize::new(0));
        let start = Instant::now();
        let tasks: Vec<_> = (0..c)
            .map(|_| {
                let (next, request) = (next.clone(), request.clone());
                tokio::spawn(async move {
                    let client = reqwest::Client::builder().pool_max_idle_per_host(1).build().expect("client");
                    let mut out = Vec::new();
                    loop {
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        if k >= n {
                            break;
                        }
                        let t0 = Instant::now();
                        let resp = request(&client, k).send().await.expect("request");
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
        let mut latencies: Vec<Duration> = all.iter().map(|x| x.0).collect();
        latencies.sort();
        let mut statuses = std::collections::BTreeMap::new();
        for (_, s, _) in &all {
            *statuses.entry(*s).or_insert(0usize) += 1;
        }
        let bytes = all.iter().map(|x| x.2).sum::<usize>() / all.len().max(1);
        Run { latencies, statuses, bytes, elapsed }
    })
}
