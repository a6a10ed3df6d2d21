//! `serve --tls-cert --tls-key`: HTTPS with rustls, tested with a certificate made in the test
//! (rcgen); plain HTTP stays the default; over TLS the pages send Strict-Transport-Security.

use crate::common::app::temp_dir;
use crate::common::server;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_service_serves_https_with_the_given_certificate_and_http_without_one() {
    let dir = temp_dir("tls");
    let made = rcgen::generate_simple_self_signed(vec!["127.0.0.1".to_string(), "localhost".to_string()]).unwrap();
    let (cert, key) = (dir.0.join("cert.pem"), dir.0.join("key.pem"));
    std::fs::write(&cert, made.cert.pem()).unwrap();
    std::fs::write(&key, made.signing_key.serialize_pem()).unwrap();
    let srv =
        server::start_with(&dir.0, 1, &["--tls-cert", cert.to_str().unwrap(), "--tls-key", key.to_str().unwrap()]);
    assert!(srv.base.starts_with("https://127.0.0.1:"), "{}", srv.base);

    let trusting = reqwest::Client::builder()
        .add_root_certificate(reqwest::Certificate::from_pem(made.cert.pem().as_bytes()).unwrap())
        .build()
        .unwrap();
    let r = trusting.get(format!("{}/healthz", srv.base)).send().await.unwrap();
    assert_eq!(r.status(), reqwest::StatusCode::OK);
    let r =
        trusting.get(format!("{}/v1/audit/verify", srv.base)).bearer_auth(&srv.keys["auditor"]).send().await.unwrap();
    assert_eq!(r.status(), reqwest::StatusCode::OK, "the API works over TLS");
    let page = trusting.get(format!("{}/ui/login", srv.base)).send().await.unwrap();
    assert_eq!(page.headers()["strict-transport-security"], "max-age=31536000");

    // A client that does not trust the certificate is refused by its TLS check.
    assert!(reqwest::Client::new().get(format!("{}/healthz", srv.base)).send().await.is_err());
    // Plain HTTP on the TLS port gets no answer from the service.
    let plain = srv.base.replace("https://", "http://");
    let answer = reqwest::Client::new().get(format!("{plain}/healthz")).send().await;
    assert!(answer.is_err() || !answer.unwrap().status().is_success());

    // Without the flags: plain HTTP, and no HSTS.
    let dir2 = temp_dir("tls-off");
    let srv2 = server::start(&dir2.0, 1);
    assert!(srv2.base.starts_with("http://"), "{}", srv2.base);
    let page = reqwest::Client::new().get(format!("{}/ui/login", srv2.base)).send().await.unwrap();
    assert!(page.headers().get("strict-transport-security").is_none());
}

#[test]
fn a_missing_key_file_stops_the_start_with_its_name() {
    let dir = temp_dir("tls-bad");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_glycemic-cds"))
        .args(["serve", "--bind", "127.0.0.1:0", "--database"])
        .arg(format!("sqlite://{}", dir.0.join("audit.db").display()))
        .args(["--tls-cert", "/nonexistent/cert.pem", "--tls-key", "/nonexistent/key.pem"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/cert.pem"), "{err}");
}
