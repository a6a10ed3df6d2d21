//! Latency of CDS Hooks calls with a full 24 h prefetch (run by `benches/cds-load.sh`): C
//! keep-alive connections send N patient-view calls, each with its own ES384 JWT and
//! hookInstance, so that no call is a replay. Tokens and bodies are made before the clock
//! starts; the client runs on one thread so that it takes as little of the machine as it can.
//!
//! Usage: cds_load BASE_URL KEY.pem KID ISS BODY.json [N] [C]

#[path = "common/latency.rs"]
mod latency;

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
    let run = latency::run(n, c, move |client, k| {
        let (token, body) = &work[k];
        client.post(&url).bearer_auth(token).header("content-type", "application/json").body(body.clone())
    });
    println!("CDS patient-view calls: {}", run.summary(n, c));
    if run.statuses.keys().any(|s| *s != 200) {
        std::process::exit(1);
    }
}
