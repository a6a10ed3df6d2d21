//! Latency of the pages (run by `benches/ui-load.sh`): C keep-alive connections send N GET
//! requests with one session cookie, cycling through the given paths. Every answer must be
//! 200. The client runs on one thread so that it takes as little of the machine as it can.
//!
//! Usage: ui_load BASE_URL COOKIE N C PATH...

#[path = "common/latency.rs"]
mod latency;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    if args.len() < 5 {
        eprintln!("usage: ui_load BASE_URL COOKIE N C PATH...");
        std::process::exit(2);
    }
    let (base, cookie) = (args[0].clone(), args[1].clone());
    let n: usize = args[2].parse().expect("N");
    let c: usize = args[3].parse().expect("C");
    let urls: Vec<String> = args[4..].iter().map(|p| format!("{base}{p}")).collect();
    let run = latency::run(n, c, move |client, k| client.get(&urls[k % urls.len()]).header("cookie", &cookie));
    println!("{} requests", run.summary(n, c));
    if run.statuses.keys().any(|s| *s != 200) {
        std::process::exit(1);
    }
}
